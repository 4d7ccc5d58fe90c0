# Two commands do all the set-up (README): `make run` and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: run test test-all clean

# pip byte-compiles the installed packages one file at a time; compileall spreads that over every core.
# `make run` installs what the main job needs; the test targets add the test extra (Flower, Box2D, pytest).
$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q --no-compile -e .
	$(BIN)/python -m compileall -q -j 0 $(VENV)/lib > /dev/null
	touch $@

$(BIN)/.installed-test: $(BIN)/.installed
	$(BIN)/python -m pip install -q --no-compile -e '.[test]'
	$(BIN)/python -m compileall -q -j 0 $(VENV)/lib > /dev/null
	touch $@

run: $(BIN)/.installed
	$(BIN)/fdrl run $(ARGS)

# test: the fast tier (what CI runs), its 20 slowest tests listed at every run; test-all adds the tests
# marked slow (pyproject.toml's markers)
test: $(BIN)/.installed-test
	$(BIN)/python -m pytest -n 2 --dist worksteal -m "not slow" --durations 20 $(ARGS)

test-all: $(BIN)/.installed-test
	$(BIN)/python -m pytest -n 2 --dist worksteal $(ARGS)

clean:
	rm -rf $(VENV) runs .pytest_cache
