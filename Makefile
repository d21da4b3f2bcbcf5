# dvac: the two commands that work on a fresh clone are `make bench` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
PRESET ?= quick
RUN_DIR ?= runs/$(PRESET)

.PHONY: setup test lint unit bench demo overhead clean test-lerobot

setup: $(STAMP)  ## create .venv and install dvac with the bench, dev and ray extras (idempotent)

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[bench,dev,ray]"
	touch $(STAMP)

lint: setup
	$(BIN)/ruff check src tests benchmarks

# One xdist worker per core plus one: several tests mostly wait (subprocesses, Ray start-up, kill-and-resume),
# and the extra worker runs CPU-bound files meanwhile (2 cores: 448 s with 3 workers quiet; 490 s with 2 beside
# a light load, so the comparison is rough).
TEST_WORKERS ?= $(shell $(PYTHON) -c 'import os; print(len(os.sched_getaffinity(0)) + 1 if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1) + 1)')

unit: setup
	$(BIN)/python -m pytest -q --durations=15 -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder

test: lint unit  ## setup, lint, then the whole test suite

demo: setup  ## the core library on an analytic flow: prints DVAC decisions
	$(BIN)/python benchmarks/demo_analytic.py

bench: setup  ## the main job: the embedded MetaWorld benchmark (preset $(PRESET), resumable)
	$(BIN)/dvac bench --preset $(PRESET) --run-dir $(RUN_DIR)

overhead: setup
	$(BIN)/python benchmarks/overhead.py

# The real-LeRobot check (not part of `make test`: several GB). LeRobot 0.6.1 needs Python >= 3.12 and
# torch < 2.12, so it gets its own venv; dvac and the LeRobot plugin (plugins/lerobot_policy_dvac, its own
# distribution) are installed there with normal dependency resolution. The dataset extra is what
# `lerobot.scripts.lerobot_eval` (rollout, eval_policy) imports; the async extra (grpcio) is what the async
# policy server and robot client import.
LEROBOT_VENV   := .venv-lerobot
LEROBOT_STAMP  := $(LEROBOT_VENV)/.installed-stamp
LEROBOT_PLUGIN := plugins/lerobot_policy_dvac

$(LEROBOT_STAMP): pyproject.toml $(LEROBOT_PLUGIN)/pyproject.toml Makefile
	test -x $(LEROBOT_VENV)/bin/python || PYENV_VERSION=3.12.1 python3.12 -m venv $(LEROBOT_VENV)
	$(LEROBOT_VENV)/bin/python -m pip install -q "lerobot[pi,smolvla,diffusion,dataset,async]==0.6.1" pytest
	$(LEROBOT_VENV)/bin/python -m pip install -q -e .
	$(LEROBOT_VENV)/bin/python -m pip install -q -e $(LEROBOT_PLUGIN)
	$(LEROBOT_VENV)/bin/python -m pip check
	touch $(LEROBOT_STAMP)

test-lerobot: $(LEROBOT_STAMP)  ## tiny real pi0 / pi0.5 / SmolVLA / DiffusionPolicy under DVAC, lerobot-eval, RTC, async server, offline (CPU)
	HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 OMP_NUM_THREADS=1 $(LEROBOT_VENV)/bin/python -m pytest -q \
		tests/integrations/test_lerobot_real.py tests/integrations/test_lerobot_plugin.py \
		tests/integrations/test_lerobot_async.py tests/integrations/test_lerobot.py tests/integrations/test_docs.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
