# dvac: the two commands that work on a fresh clone are `make bench` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
PRESET ?= quick
RUN_DIR ?= runs/$(PRESET)

.PHONY: setup test lint unit bench demo overhead clean

setup: $(STAMP)  ## create .venv and install dvac with the bench and dev extras (idempotent)

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[bench,dev]"
	touch $(STAMP)

lint: setup
	$(BIN)/ruff check src tests benchmarks

unit: setup
	$(BIN)/python -m pytest -q

test: lint unit  ## setup, lint, then the whole test suite

demo: setup  ## the core library on an analytic flow: prints DVAC decisions
	$(BIN)/python benchmarks/demo_analytic.py

bench: setup  ## the main job: the embedded MetaWorld benchmark (preset $(PRESET), resumable)
	$(BIN)/dvac bench --preset $(PRESET) --run-dir $(RUN_DIR)

overhead: setup
	$(BIN)/python benchmarks/overhead.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
