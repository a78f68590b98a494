# Two commands on a fresh machine: `make demo` (set up, then the end-to-end demo) and `make test`.
PY ?= python3
VENV ?= .venv
BIN = $(VENV)/bin

$(BIN)/vascsim: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[all,test]"
	touch $@

setup: $(BIN)/vascsim

demo: setup
	$(BIN)/vascsim demo --out out/demo

test: setup
	$(BIN)/python -m pytest -q tests

.PHONY: setup demo test
