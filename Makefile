# Every target does its own set-up: a virtual environment in $(VENV) and the installs it needs.
PYTHON ?= python3
VENV ?= .venv
# A CPU build of PyTorch by default; pick another build with e.g. `make TORCH_SPEC=torch test`.
TORCH_SPEC ?= torch==2.13.0
EXTRAS ?= data,policy,placo,qlora,dev
PYTEST_ARGS ?=
# A second environment for the tests marked `vision` (torchvision's ResNet-18 encoder).
# torchvision's compiled operators must come from the build of the torch beside them, and
# PyPI's torchvision links the CUDA torch: beside the CPU torch above it does not import. So
# this environment takes a CUDA pair (it runs on the CPU; 5.5 GB, about a minute from disk).
VISION_VENV ?= .venv-vision
VISION_TORCH_SPEC ?= torch==2.14.1 torchvision==0.29.1
VISION_EXTRAS ?= policy,vision,dev
# A third for the tests marked `lerobot`: LeRobot 0.6 needs Python >= 3.12 and torch < 2.12
# (PyPI's 2.11 pair, a CUDA build, runs on the CPU). Built where a Python 3.12 is found
# (under pyenv, or on PATH: the first that runs); elsewhere `make test` says so and runs
# without them.
LEROBOT_PYTHON ?= $(shell for p in $$HOME/.pyenv/versions/3.12*/bin/python3.12 $$(command -v python3.12); do "$$p" -c "import sys; assert sys.version_info[:2] == (3, 12)" 2>/dev/null && { echo "$$p"; break; }; done)
LEROBOT_VENV ?= .venv-lerobot
LEROBOT_TORCH_SPEC ?= torch==2.11.0 torchvision==0.26.0
LEROBOT_EXTRAS ?= data,policy,lerobot,dev
# A fourth for robosuite's Lift and Can (the tests marked `robosuite`): robosuite 1.5.2 needs
# MuJoCo 3.3 (it fails with MuJoCo 4 at the first reset) and pins mink==0.0.5 (numpy < 2), so
# it is installed with --no-deps beside the pinned set of what it imports, and drift-mvs too
# (drift_envs' scenes need MuJoCo 4: they are not built there; drift_envs.data is used).
ROBOSUITE_PYTHON ?= $(PYTHON)
ROBOSUITE_VENV ?= .venv-robosuite
ROBOSUITE_SPEC ?= robosuite==1.5.2
ROBOSUITE_REQUIREMENTS := integrations/robosuite_drift/requirements.txt

BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
VISION_BIN := $(VISION_VENV)/bin
VISION_STAMP := $(VISION_VENV)/.installed
LEROBOT_BIN := $(LEROBOT_VENV)/bin
LEROBOT_STAMP := $(LEROBOT_VENV)/.installed
ROBOSUITE_BIN := $(ROBOSUITE_VENV)/bin
ROBOSUITE_STAMP := $(ROBOSUITE_VENV)/.installed
DOCS_STAMP := $(VENV)/.docs-installed

.PHONY: venv venv-vision venv-lerobot venv-robosuite test test-fast test-vision test-lerobot \
	test-robosuite lint format docs demo expert-demo bench bench-rank clean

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

$(LEROBOT_STAMP): pyproject.toml Makefile integrations/lerobot_env_drift_mvs/pyproject.toml
	@test -n "$(LEROBOT_PYTHON)" || { echo "LeRobot needs Python 3.12: none found (set LEROBOT_PYTHON=...)"; exit 1; }
	$(LEROBOT_PYTHON) -m venv $(LEROBOT_VENV)
	$(LEROBOT_BIN)/python -m pip install -q --upgrade pip
	$(LEROBOT_BIN)/python -m pip install -q $(LEROBOT_TORCH_SPEC)
	$(LEROBOT_BIN)/python -m pip install -q -e ".[$(LEROBOT_EXTRAS)]" -e integrations/lerobot_env_drift_mvs
	touch $(LEROBOT_STAMP)

# The last line steps each task once: numba compiles robosuite's transforms on first use and
# caches them in the environment (about 10 s, paid here instead of by the first test).
$(ROBOSUITE_STAMP): pyproject.toml Makefile $(ROBOSUITE_REQUIREMENTS) \
		integrations/robosuite_drift/pyproject.toml
	$(ROBOSUITE_PYTHON) -m venv $(ROBOSUITE_VENV)
	$(ROBOSUITE_BIN)/python -m pip install -q --upgrade pip
	$(ROBOSUITE_BIN)/python -m pip install -q "$(TORCH_SPEC)" -r $(ROBOSUITE_REQUIREMENTS)
	$(ROBOSUITE_BIN)/python -m pip install -q --no-deps "$(ROBOSUITE_SPEC)" -e . \
		-e integrations/robosuite_drift
	$(ROBOSUITE_BIN)/python -c "import gymnasium as gym, robosuite_drift; \
		envs = [gym.make(i) for i in robosuite_drift.TASKS.values()]; \
		[(e.reset(seed=0), e.step(e.action_space.sample())) for e in envs]"
	touch $(ROBOSUITE_STAMP)

venv: $(STAMP)

venv-vision: $(VISION_STAMP)

venv-lerobot: $(LEROBOT_STAMP)

venv-robosuite: $(ROBOSUITE_STAMP)

## The whole test suite, slow tests included (what CI runs): everything but the tests marked
## `vision`, `lerobot` and `robosuite` in .venv, then those in .venv-vision (where a missing
## torchvision fails them), .venv-robosuite (building it and its tests: about 3 minutes on a
## free 2-core machine) and .venv-lerobot where a Python 3.12 is found.
test: $(STAMP) $(VISION_STAMP)
	DRIFT_REQUIRE_QLORA=1 $(BIN)/python -m pytest -n 2 -m "not vision and not lerobot and not robosuite" $(PYTEST_ARGS)
	DRIFT_REQUIRE_VISION=1 $(VISION_BIN)/python -m pytest -n 2 -m vision $(PYTEST_ARGS)
	$(MAKE) --no-print-directory test-robosuite
	@if [ -n "$(LEROBOT_PYTHON)" ]; then $(MAKE) --no-print-directory test-lerobot; \
	else echo "No Python 3.12 found: the LeRobot tests did not run (install Python 3.12, then make test-lerobot)"; fi

## Only the tests marked `vision`, in .venv-vision.
test-vision: $(VISION_STAMP)
	DRIFT_REQUIRE_VISION=1 $(VISION_BIN)/python -m pytest -n 2 -m vision $(PYTEST_ARGS)

## Only the tests marked `lerobot` (and the LeRobot page's code), in .venv-lerobot.
test-lerobot: $(LEROBOT_STAMP)
	DRIFT_REQUIRE_LEROBOT=1 $(LEROBOT_BIN)/python -m pytest -n 2 -m lerobot $(PYTEST_ARGS)
	DRIFT_REQUIRE_LEROBOT=1 $(LEROBOT_BIN)/python -m pytest -n 2 tests/test_docs.py -k lerobot.md $(PYTEST_ARGS)

## Only the tests marked `robosuite` (and the robosuite page's code), in .venv-robosuite (the
## other test folders need MuJoCo 4 and mink, which it does not have).
test-robosuite: $(ROBOSUITE_STAMP)
	DRIFT_REQUIRE_ROBOSUITE=1 $(ROBOSUITE_BIN)/python -m pytest -n 2 -m robosuite tests/robosuite \
		$(PYTEST_ARGS)
	DRIFT_REQUIRE_ROBOSUITE=1 $(ROBOSUITE_BIN)/python -m pytest -n 2 tests/test_docs.py \
		-k robosuite.md $(PYTEST_ARGS)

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
	rm -rf $(VENV) $(VISION_VENV) $(ROBOSUITE_VENV) build dist .pytest_cache
