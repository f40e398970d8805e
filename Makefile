# dqnrobot — set-up, tests and the paper's experiments.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TORCH := torch==2.13.0

.PHONY: install test lint format bench reproduce reproduce-beyond reproduce-quick studies

install: $(STAMP)

# Reinstalls only when the project's metadata changes; torch is pinned first so that
# pip never resolves a CUDA build of several GB for the "torch" requirement.
$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet $(TORCH)
	$(BIN)/pip install --quiet -e '.[dev,ray]'
	touch $(STAMP)

# Two workers (pytest-xdist), one per core of the 2-core machines the project is tested on; each
# test module is one unit of work, the slow ones handed out first (tests/conftest.py).
# TEST_WORKERS=0 runs the suite in this one process.
TEST_WORKERS ?= 2
test: install
	$(BIN)/pytest -n $(TEST_WORKERS)

# ruff (style, imports, complexity: pyproject.toml's [tool.ruff]), then mypy over dqnrobot/
# ([tool.mypy]; its cache is .mypy_cache/, so a second run checks only what changed).
lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

format: install
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

METHODS := method-a method-b method-c method-d
RUN := $(BIN)/dqnrobot

# The whole paper: 4 methods x 5 seeds at the paper's protocol, Experiment 2, figures, report,
# into results/paper/ in its published form (results/README.md). Resumable: run it again after an
# interruption; finished runs (committed ones included) are skipped.
PAPER := results/paper
reproduce: install
	$(RUN) run $(METHODS) --seeds 5 --out $(PAPER)
	for m in $(METHODS); do $(RUN) evaluate $$m --track figure8 --results $(PAPER) || exit 1; done
	$(RUN) evaluate method-d --track concave --results $(PAPER)
	$(RUN) publish $(PAPER)
	$(RUN) plot --results $(PAPER)
	$(RUN) report --results $(PAPER)

# Beyond the paper (issue 28): method-f (Profit Sharing only early) and method-g (reuse judged on
# the probe) at the paper's protocol, into results/paper/ beside (a)-(d); the report compares
# them with (b)-(d) ("Beyond the paper" sections). Resumable like `reproduce`.
BEYOND := method-f method-g
reproduce-beyond: install
	$(RUN) run $(BEYOND) --seeds 5 --out $(PAPER)
	$(RUN) publish $(PAPER)
	$(RUN) plot --results $(PAPER)
	$(RUN) report --results $(PAPER)

# The same pipeline on experiments/quick.toml (the paper's first 4 tests), into results/quick/.
# SEEDS=N trains seeds 0..N-1; without it, as many as fit 30 minutes on this CPU's engine
# (dqnrobot/experiment/quick_seeds.py: 5 where the bf16 engine runs, 1 elsewhere; README).
SEEDS ?=
reproduce-quick: install
	seeds="$(SEEDS)"; [ -n "$$seeds" ] || seeds=$$($(BIN)/python -m dqnrobot.experiment.quick_seeds) \
	  && $(RUN) run $(METHODS) --seeds $$seeds --protocol quick --out results/quick
	for m in $(METHODS); do $(RUN) evaluate $$m --track figure8 --results results/quick || exit 1; done
	$(RUN) evaluate method-d --track concave --results results/quick
	$(RUN) plot --results results/quick
	$(RUN) report --results results/quick

# Issue 14's studies (sensitivity, camera, restart), one seed of every cell first; resumable.
studies: install
	scripts/studies.sh

bench: install
	$(RUN) bench env
	$(RUN) bench train
