# Two commands do all the set-up (README): `make run` and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: run test test-all clean

# pip byte-compiles the installed packages one file at a time; compileall spreads that over every core
$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q --no-compile -e '.[test]'
	$(BIN)/python -m compileall -q -j 0 $(VENV)/lib > /dev/null
	touch $@

run: $(BIN)/.installed
	$(BIN)/fdrl run $(ARGS)

# test: the fast tier (what CI runs); test-all adds the tests marked slow (pyproject.toml's markers)
test: $(BIN)/.installed
	$(BIN)/python -m pytest -n 2 --dist worksteal -m "not slow" $(ARGS)

test-all: $(BIN)/.installed
	$(BIN)/python -m pytest -n 2 --dist worksteal $(ARGS)

clean:
	rm -rf $(VENV) runs .pytest_cache
