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
	$(BIN)/ruff check common services tests deploy

# The pure cores (no Zenoh, no I/O) are type-checked; the thin service modules are linted only.
PURE := common $(wildcard services/driver/s300.py services/driver/beams.py services/driver/recordings.py \
  services/sim/effects.py services/sim/generate.py \
  services/sim/scenario.py services/sim/world.py services/sim/raycast.py services/sim/simulator.py \
  services/sim/recording_world.py services/sim/augment.py \
  services/background/attenuation.py services/background/deskew.py services/background/surfaces.py services/background/scan_filters.py services/background/registration.py services/background/pipeline.py services/background/static_memory.py \
  services/classifier/clustering.py services/classifier/features.py services/classifier/fuzzy_art.py \
  services/classifier/voting.py services/classifier/model.py services/classifier/pipeline.py services/classifier/motion.py \
  services/tracker/models.py services/tracker/measurement.py services/tracker/imm.py services/tracker/chi_square.py services/tracker/jpda.py services/tracker/management.py \
  services/tracker/metrics.py services/tracker/pipeline.py services/eval/scoring.py services/eval/chain.py)

typecheck: $(STAMP)
	$(BIN)/mypy $(PURE)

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
