# Every target does its own set-up: a virtual environment in $(VENV) and the installs it needs.
PYTHON ?= python3
VENV ?= .venv
# A CPU build of PyTorch by default; pick another build with e.g. `make TORCH_SPEC=torch test`.
TORCH_SPEC ?= torch==2.13.0
EXTRAS ?= data,policy,placo,dev
PYTEST_ARGS ?=
# A second environment for the tests marked `vision` (torchvision's ResNet-18 encoder).
# torchvision's compiled operators must come from the build of the torch beside them, and
# PyPI's torchvision links the CUDA torch: beside the CPU torch above it does not import. So
# this environment takes a CUDA pair (it runs on the CPU; 5.5 GB, about a minute from disk).
VISION_VENV ?= .venv-vision
VISION_TORCH_SPEC ?= torch==2.14.1 torchvision==0.29.1
VISION_EXTRAS ?= policy,vision,dev

BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
VISION_BIN := $(VISION_VENV)/bin
VISION_STAMP := $(VISION_VENV)/.installed
DOCS_STAMP := $(VENV)/.docs-installed

.PHONY: venv venv-vision test test-fast test-vision lint format docs demo expert-demo bench \
	bench-rank clean

$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -q -e ".[$(EXTRAS)]"
	touch $(STAMP)

$(VISION_STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VISION_VENV)
	$(VISION_BIN)/python -m pip install -q --upgrade pip
	$(VISION_BIN)/python -m pip install -q $(VISION_TORCH_SPEC)
	$(VISION_BIN)/python -m pip install -q -e ".[$(VISION_EXTRAS)]"
	touch $(VISION_STAMP)

venv: $(STAMP)

venv-vision: $(VISION_STAMP)

## The whole test suite, slow tests included (what CI runs): everything but the tests marked
## `vision` in .venv, then those in .venv-vision (where a missing torchvision fails them).
test: $(STAMP) $(VISION_STAMP)
	$(BIN)/python -m pytest -n 2 -m "not vision" $(PYTEST_ARGS)
	DRIFT_REQUIRE_VISION=1 $(VISION_BIN)/python -m pytest -n 2 -m vision $(PYTEST_ARGS)

## Only the tests marked `vision`, in .venv-vision.
test-vision: $(VISION_STAMP)
	DRIFT_REQUIRE_VISION=1 $(VISION_BIN)/python -m pytest -n 2 -m vision $(PYTEST_ARGS)

## Everything but the slow tests.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -n 2 -m "not slow" $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

$(DOCS_STAMP): $(STAMP)
	$(BIN)/python -m pip install -q -e ".[docs]"
	touch $(DOCS_STAMP)

## The docs site (docs/, mkdocs.yml, the API reference from the docstrings) into build/site;
## --strict: any warning (a broken link, a docstring mkdocstrings cannot place) fails it.
docs: $(DOCS_STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

## The main job, short: DRIFT-DAgger on pick and place, the demo preset (about 6 minutes on one
## free core of a 2-core AMD EPYC; longer on a busy machine), its figures, and two videos of
## the final policy, the final evaluation's successes first.
demo: $(STAMP)
	$(BIN)/python examples/dagger.py --algo drift-dagger --preset demo --threads 1 --out runs \
		--video-choice successes-first

## A headless rollout of the scripted expert, written to an mp4.
expert-demo: $(STAMP)
	$(BIN)/python examples/demo.py

bench: $(STAMP)
	$(BIN)/python benchmarks/env_speed.py

## The DAgger training step, rank-modulated against plain, at the cpu and cpu-large presets'
## U-Nets (minutes on one CPU core; docs/performance.md).
bench-rank: $(STAMP)
	$(BIN)/python benchmarks/policy_step.py --preset unet-32 unet-128

clean:
	rm -rf $(VENV) $(VISION_VENV) build dist .pytest_cache
