# wormd: two commands do all the set-up on a fresh machine with Python 3.11.
#   make demo   walk the simulated robot and print what it did
#   make test   lint (ruff), the layers (import-linter), type-check (mypy) and test (pytest)

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: test demo lint layers typecheck pytest bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

layers: $(STAMP)
	$(BIN)/lint-imports

typecheck: $(STAMP)
	$(BIN)/mypy

pytest: $(STAMP)
	$(BIN)/pytest -q

test: lint layers typecheck pytest

demo: $(STAMP)
	$(BIN)/python -m controller.tools.demo

bench: $(STAMP)
	$(BIN)/python bench/bus.py
	$(BIN)/python bench/sim.py
	$(BIN)/python bench/loop.py

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache .hypothesis
