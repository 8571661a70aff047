# The two commands: `make demo` runs the embedded default, `make test` runs the tests.
# Each creates .venv if it is missing and installs the project into it.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
ARGS ?=

.PHONY: demo test lint typecheck bench fuzz soak clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/artrack demo $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check common services tests

typecheck: $(STAMP)
	$(BIN)/mypy common services/driver/s300.py services/background/attenuation.py \
	  services/classifier/fuzzy_art.py services/classifier/features.py services/tracker/imm.py \
	  services/tracker/jpda.py

test: lint typecheck
	$(BIN)/python -m pytest -q $(ARGS)

bench: $(STAMP)
	$(BIN)/artrack bench $(ARGS)

fuzz: $(STAMP)
	$(BIN)/pip install --quiet atheris
	$(BIN)/python tests/fault/fuzz_atheris.py -atheris_runs=200000

soak: $(STAMP)
	$(BIN)/python -m pytest -q -m slow tests/fault $(ARGS)

clean:
	rm -rf $(VENV) build *.egg-info
