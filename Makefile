# Every target does its own set-up: a virtual environment in $(VENV) and the installs it needs.
PYTHON ?= python3
VENV ?= .venv
# A CPU build of PyTorch by default; pick another build with e.g. `make TORCH_SPEC=torch test`.
TORCH_SPEC ?= torch==2.13.0
EXTRAS ?= data,policy,placo,dev
PYTEST_ARGS ?=

BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv test test-fast lint format demo expert-demo bench bench-rank clean

$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -q -e ".[$(EXTRAS)]"
	touch $(STAMP)

venv: $(STAMP)

## The whole test suite, slow tests included (what CI runs).
test: $(STAMP)
	$(BIN)/python -m pytest -n 2 $(PYTEST_ARGS)

## Everything but the slow tests.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -n 2 -m "not slow" $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

## The main job, short: DRIFT-DAgger on pick and place (a few minutes on a CPU), metrics table.
demo: $(STAMP)
	$(BIN)/python examples/dagger.py --algo drift-dagger --preset demo --threads 1 --out runs

## A headless rollout of the scripted expert, written to an mp4.
expert-demo: $(STAMP)
	$(BIN)/python examples/demo.py

bench: $(STAMP)
	$(BIN)/python benchmarks/env_speed.py

## Rank-modulated training step against the plain one (a few minutes on 2 CPU cores).
bench-rank: $(STAMP)
	$(BIN)/python benchmarks/rank_step.py --preset cpu

clean:
	rm -rf $(VENV) build dist .pytest_cache
