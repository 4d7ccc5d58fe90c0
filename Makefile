# Two commands do all the set-up (README): `make run` and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: run test clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $@

run: $(BIN)/.installed
	$(BIN)/fdrl run $(ARGS)

test: $(BIN)/.installed
	$(BIN)/python -m pytest -n 2 $(ARGS)

clean:
	rm -rf $(VENV) runs .pytest_cache
