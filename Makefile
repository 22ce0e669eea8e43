PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench clean mutate mutate-results

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first and pinned: an unpinned torch would pull a multi-GB CUDA build
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(BIN)/beliefcert demo

test: setup
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/beliefcert bench --json results/bench.json

# Mutation testing (docs/mutation.md); not part of `make test`. Selects mutants with
# MUTANTS='beliefcert.sim.*' (mutmut 3 name globs), one worker by default (MUTATE_JOBS=2 for two).
# PYTHONPATH points at the mutated copy so that subprocesses started by tests import it too;
# mutants/src must exist before Python starts, or the import system caches the missing folder
# as "no finder" and the tests silently import the unmutated editable install instead.
MUTANTS ?=
MUTATE_JOBS ?= 1
MUTATE_ENV := MPLBACKEND=Agg OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1 \
	PYTHONPATH=$(CURDIR)/mutants/src
$(VENV)/.mutate: $(STAMP)
	$(BIN)/pip install -q -e '.[dev,mutate]'
	touch $@

mutate: $(VENV)/.mutate
	mkdir -p mutants/src
	$(MUTATE_ENV) $(BIN)/mutmut run --max-children $(MUTATE_JOBS) $(MUTANTS)
	$(BIN)/mutmut export-cicd-stats
	$(BIN)/mutmut results

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info
