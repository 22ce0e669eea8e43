PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench clean mutate mutate-results mutate-sample

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first and pinned: an unpinned torch would pull a multi-GB CUDA build
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,ray]'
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
	$(MAKE) --no-print-directory mutate-results

# Sampled score over all configured modules (docs/mutation.md, "Sampled score"): list every
# mutant (mutmut's generation step only), draw SAMPLE_N with SAMPLE_SEED (in draw order), run
# the first SAMPLE_TAKE of them, print the per-module table with 95 % Wilson intervals.
# From an interactive shell only: a background job of a non-interactive shell starts with
# SIGINT ignored, which the Ctrl-C tests then see as a run that cannot be interrupted.
SAMPLE_N ?= 300
SAMPLE_SEED ?= 20261215
SAMPLE_TAKE ?= $(SAMPLE_N)
SAMPLE_FILE := results/mutation/sample_$(SAMPLE_SEED).txt
mutate-sample: $(VENV)/.mutate
	mkdir -p mutants/src
	$(BIN)/python tools/mutation_sample.py generate
	test -f $(SAMPLE_FILE) || $(BIN)/python tools/mutation_sample.py sample --n $(SAMPLE_N) --seed $(SAMPLE_SEED)
	$(MUTATE_ENV) $(BIN)/mutmut run --max-children $(MUTATE_JOBS) $$(head -n $(SAMPLE_TAKE) $(SAMPLE_FILE))
	$(BIN)/python tools/mutation_sample.py score --seed $(SAMPLE_SEED) --take $(SAMPLE_TAKE)

# Per-module table from mutants/**/*.meta.  Survivors listed in docs/mutation.md as
# "- `<mutant name>` (equivalent): reason" or "(import-time)" are counted in those columns;
# the score is (killed + timeout) / (all tested mutants minus equivalent and import-time).
mutate-results:
	@$(BIN)/python -c "$$MUTATE_TABLE"

define MUTATE_TABLE
import json, pathlib, re, collections
from mutmut.stats import status_by_exit_code as S
doc = pathlib.Path("docs/mutation.md")
judged = dict((n, k) for n, k in re.findall(r"^- \x60([^\x60]+)\x60 \((equivalent|import-time)\):", doc.read_text() if doc.exists() else "", re.M))
rows, tot = {}, collections.Counter()
for meta in sorted(pathlib.Path("mutants/src").rglob("*.py.meta")):
    mod = str(meta.relative_to("mutants/src"))[:-8].replace("/", ".")
    c = collections.Counter()
    for name, code in json.loads(meta.read_text())["exit_code_by_key"].items():
        st = S[code]
        c[judged.get(name, st) if st == "survived" else st] += 1
        c["mutants"] += 1
    if c["mutants"]:
        rows[mod] = c
        tot.update(c)
cols = ["mutants", "killed", "survived", "equivalent", "import-time", "timeout", "no tests", "not checked"]
print("| module | " + " | ".join(cols) + " | score |")
print("|---" * (len(cols) + 2) + "|")
for mod, c in list(rows.items()) + [("**total**", tot)]:
    done = c["killed"] + c["timeout"] + c["survived"] + c["no tests"]
    score = f"{100 * (c['killed'] + c['timeout']) / done:.1f} %" if done else "-"
    print(f"| {mod} | " + " | ".join(str(c[k]) for k in cols) + f" | {score} |")
endef
export MUTATE_TABLE

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info
