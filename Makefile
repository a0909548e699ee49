# Set-up and everyday commands. `make demo` and `make test` work on a fresh machine: each
# creates .venv when it is missing and installs torch first (the local CPU wheel), then the
# package with its dev tools.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# The ApolloScape folder: $S2T_APOLLOSCAPE_DIR, else the shared copy beside the repository.
S2T_APOLLOSCAPE_DIR ?= $(abspath ../shared/data/apolloscape)
export S2T_APOLLOSCAPE_DIR
# torch's OpenMP threads spin-wait by default, which slows everything on a busy machine.
OMP_WAIT_POLICY ?= PASSIVE
export OMP_WAIT_POLICY
PREDICTOR ?= cv
# The demo runs on simulated highway-env traffic (no data needed); SOURCE=apolloscape scores the
# 8 held-out ApolloScape sequences instead.
SOURCE ?= highway
ifeq ($(SOURCE),apolloscape)
# Learned predictors score them with the weights that never saw them.
DEMO_ARGS ?= --predictor $(PREDICTOR) --split validation $(if $(filter s2tnet grip,$(PREDICTOR)),--checkpoint heldout)
else
DEMO_ARGS ?= --predictor $(PREDICTOR) --source highway --scenario highway-fast-v0 --episodes 3 --seed 0
endif
BENCH_PREDICTORS ?= cv grip s2tnet
SOURCES := s2t_gym tests benchmarks

.PHONY: demo test test-all lint format type bench install

demo: $(VENV)/.installed
	$(BIN)/s2t-gym evaluate $(DEMO_ARGS)

test: $(VENV)/.installed
	$(BIN)/python -m pytest

test-all: $(VENV)/.installed
	$(BIN)/python -m pytest -m ''

lint: $(VENV)/.installed
	$(BIN)/ruff check $(SOURCES)
	$(BIN)/ruff format --check $(SOURCES)

format: $(VENV)/.installed
	$(BIN)/ruff format $(SOURCES)
	$(BIN)/ruff check --fix $(SOURCES)

type: $(VENV)/.installed
	$(BIN)/mypy s2t_gym

bench: $(VENV)/.installed
	$(BIN)/python benchmarks/accuracy.py --predictors $(BENCH_PREDICTORS) \
		--checkpoint $(foreach p,$(filter s2tnet grip,$(BENCH_PREDICTORS)),$(p)=heldout)
	$(BIN)/python benchmarks/data_speed.py --repeats 9

install: $(VENV)/.installed

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

# Reinstalled when pyproject.toml changes; the stamp is written only after both installs pass.
$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install torch==2.13.0
	$(BIN)/python -m pip install -e '.[dev]'
	touch $@
