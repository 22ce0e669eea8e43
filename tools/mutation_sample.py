"""Sampled mutation score (issue 12, item 8): list every mutant, draw a seeded sample, score it.

A full mutmut run over the configured modules (``[tool.mutmut] only_mutate``) is about 10,000
mutants, which at 2 to 15 mutants a minute on a shared 2-core machine takes days.  The score
is therefore estimated from a seeded uniform random sample of the mutants (docs/mutation.md,
"Sampled score"):

    python tools/mutation_sample.py generate            # mutmut's own generation step only
    python tools/mutation_sample.py sample --n 300 --seed 20261215
    mutmut run --max-children 1 $(head -n 150 results/mutation/sample_20261215.txt)
    python tools/mutation_sample.py score --seed 20261215 --take 150
    python tools/mutation_sample.py hand <mutant> tests/test_x.py   # one mutant, by hand

``make mutate-sample`` runs the first four steps.  The sample file is in draw order, so its
first K names are a uniform sample of K (``--take``).  ``generate`` calls mutmut's generation functions
(the ones ``mutmut run`` calls first) without collecting test statistics or running a mutant,
and writes every mutant name to ``results/mutation/all_mutants.txt`` and the per-module totals
to ``results/mutation/all_mutants.json``.  ``sample`` draws ``n`` names without replacement with
``numpy.random.default_rng(seed).choice`` from the sorted list (a uniform sample, so the
per-module shares follow the module sizes).  ``score`` reads mutmut's results
(``mutants/**/*.py.meta``), counts the survivors listed in docs/mutation.md's section
"Sampled score" as ``- `name` (equivalent): ...`` as equivalent, and prints the kill rate with a 95 % Wilson
interval per module and overall.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUTDIR = ROOT / "results" / "mutation"
DOC = ROOT / "docs" / "mutation.md"


def module_of(name: str) -> str:
    """``beliefcert.sim.x_simulate__mutmut_3`` -> ``beliefcert.sim``."""
    return name.partition("__mutmut_")[0].rpartition(".")[0]


def generate() -> None:
    """Run mutmut's generation step (copy ``src`` to ``mutants/``, write every mutant)."""
    os.chdir(ROOT)
    from mutmut.__main__ import (  # noqa: PLC0415 (optional dependency: the `mutate` extra)
        copy_also_copy_files,
        copy_src_dir,
        create_mutants,
        setup_source_paths,
    )
    from mutmut.mutation.data import SourceFileMutationData  # noqa: PLC0415
    from mutmut.mutation.trampoline import set_mutant_under_test  # noqa: PLC0415

    set_mutant_under_test("mutant_generation")
    os.makedirs("mutants", exist_ok=True)
    copy_src_dir()
    copy_also_copy_files()
    setup_source_paths()
    stats = create_mutants(1)
    names = []
    for meta in sorted((ROOT / "mutants" / "src").rglob("*.py.meta")):
        source = meta.relative_to(ROOT / "mutants")
        data = SourceFileMutationData(path=pathlib.Path(str(source)[: -len(".meta")]))
        data.load()
        names.extend(data.exit_code_by_key)
    names.sort()
    per_module = collections.Counter(module_of(n) for n in names)
    OUTDIR.mkdir(parents=True, exist_ok=True)
    (OUTDIR / "all_mutants.txt").write_text("".join(n + "\n" for n in names))
    (OUTDIR / "all_mutants.json").write_text(
        json.dumps({"total": len(names), "per_module": dict(sorted(per_module.items()))}, indent=1) + "\n"
    )
    print(f"{len(names)} mutants in {len(per_module)} modules ({stats.mutated} files mutated)")


def sample(n: int, seed: int) -> pathlib.Path:
    import numpy as np  # noqa: PLC0415

    names = (OUTDIR / "all_mutants.txt").read_text().split()
    if not 1 <= n <= len(names):
        raise SystemExit(f"--n must be in [1, {len(names)}], got {n}")
    idx = np.random.default_rng(seed).choice(len(names), size=n, replace=False)
    chosen = [names[i] for i in idx]  # in draw order: any prefix is itself a uniform sample
    path = OUTDIR / f"sample_{seed}.txt"
    path.write_text("".join(c + "\n" for c in chosen))
    print(f"wrote {path.relative_to(ROOT)}: {n} of {len(names)} mutants, seed {seed}")
    return path


def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion k / n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


SECTION = "## Sampled score"


def judged() -> dict[str, str]:
    """Survivors judged in docs/mutation.md's section "Sampled score" (only there: mutant numbers
    change when a function changes, so the older lists elsewhere in that file name the mutants
    of the code of their time)."""
    text = DOC.read_text() if DOC.exists() else ""
    start = text.find("\n" + SECTION)
    if start < 0:
        return {}
    end = text.find("\n## ", start + 1)
    part = text[start:] if end < 0 else text[start:end]
    return dict(re.findall(r"^- `([^`]+)` \((equivalent|killed by hand|killed by new test)\):",
                           part, re.M))


def results() -> dict[str, str]:
    from mutmut.stats import status_by_exit_code  # noqa: PLC0415

    out = {}
    for meta in (ROOT / "mutants" / "src").rglob("*.py.meta"):
        for name, code in json.loads(meta.read_text())["exit_code_by_key"].items():
            out[name] = status_by_exit_code[code]
    return out


KILLED = ("killed", "timeout", "segfault")
VERDICTS = ("equivalent", "killed by hand", "killed by new test")
COLS = ["killed", "timeout", "segfault", "survived", "no tests", "not checked", *VERDICTS, "left"]


def _ratio(k: int, n: int) -> str:
    if not n:
        return "- | -"
    lo, hi = wilson(k, n)
    return f"{k}/{n} = {100 * k / n:.1f} % | [{100 * lo:.1f}, {100 * hi:.1f}] %"


def score(seed: int, take: int | None = None, source: pathlib.Path | None = None,
          save: pathlib.Path | None = None) -> None:
    """Print the per-module table of the first ``take`` mutants of the sample (all: None).

    ``source``: statuses saved by an earlier ``--save`` (default: mutmut's current results in
    ``mutants/``).  Columns: *tool*, mutmut's verdicts as they are, (killed + timeout +
    segfault) / all checked; *judged*, the survivors judged equivalent in docs/mutation.md left
    out and those whose mutant, applied by hand (`hand`) to code mutmut cannot activate (it
    runs at import: field declarations, registrations), fails the suite counted as killed;
    *with new tests*, also counting the survivors killed by a test written for them (each
    confirmed with `hand`)."""
    chosen = (OUTDIR / f"sample_{seed}.txt").read_text().split()[:take]
    status = json.loads(source.read_text()) if source else results()
    verdict = judged()
    if save:
        save.write_text(json.dumps({n: status.get(n, "not checked") for n in chosen}, indent=0) + "\n")
    rows: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    left = []
    for name in chosen:
        st = status.get(name, "not checked")
        c = rows[module_of(name)]
        c[st] += 1
        if st in ("survived", "no tests"):
            v = verdict.get(name, "left")
            c[v] += 1
            if v == "left":
                left.append(name)
        elif st == "not checked" and verdict.get(name) == "killed by hand":
            c["killed by hand"] += 1                  # not reached by the run, applied by hand
    total: collections.Counter = collections.Counter()
    print(f"sample {seed}: the first {len(chosen)} mutants"
          + (f" (statuses from {source})" if source else ""))
    print("| module | sampled | " + " | ".join(COLS)
          + " | tool | 95 % Wilson | judged | 95 % Wilson | with new tests | 95 % Wilson |")
    print("|---" * (len(COLS) + 8) + "|")
    for mod in sorted(rows) + ["**total**"]:
        c = rows[mod] if mod != "**total**" else total
        if mod != "**total**":
            total.update(c)
        k = sum(c[s] for s in KILLED)
        hand_k, new_k = c["killed by hand"], c["killed by new test"]
        rest = c["left"]
        print(f"| {mod} | {sum(c[s] for s in COLS[:6])} | " + " | ".join(str(c[s]) for s in COLS)
              + f" | {_ratio(k, k + c['survived'] + c['no tests'])}"
              + f" | {_ratio(k + hand_k, k + hand_k + new_k + rest)}"
              + f" | {_ratio(k + hand_k + new_k, k + hand_k + new_k + rest)} |")
    if left:
        print("\nsurvivors not judged in docs/mutation.md:")
        print("\n".join(left))


def hand(name: str, pytest_args: list[str]) -> int:
    """Run ``pytest_args`` against a copy of ``src`` with mutant ``name`` written into it.

    For the mutants mutmut cannot activate (code that runs at import: field declarations, the
    registry's ``register`` calls) and to confirm a kill by hand: the mutated function replaces
    the original in a temporary copy of the package (mutmut's own `apply` logic, which edits
    ``src`` in place, redirected), and the tests import that copy (``PYTHONPATH``)."""
    import shutil  # noqa: PLC0415
    import subprocess  # noqa: PLC0415
    import tempfile  # noqa: PLC0415

    os.chdir(ROOT)
    import libcst as cst  # noqa: PLC0415
    from mutmut.mutation import diff_apply as D  # noqa: PLC0415
    from mutmut.utils.format_utils import orig_function_and_class_names_from_key  # noqa: PLC0415

    path = D.find_mutant(name).path
    fname = orig_function_and_class_names_from_key(name)[0].rpartition(".")[-1]
    orig = D.read_orig_module(path)
    fn = D.find_top_level_function_or_method(orig, fname)
    idx = D.read_functions_from_index(name, path)
    mut = idx[1] if idx is not None else D.read_mutant_function(D.read_mutants_module(path), name)
    code = orig.deep_replace(fn, mut.with_changes(name=cst.Name(fname))).code
    with tempfile.TemporaryDirectory(prefix="mutant-") as tmp:
        shutil.copytree(ROOT / "src", pathlib.Path(tmp) / "src")
        (pathlib.Path(tmp) / path).write_text(code)
        env = dict(os.environ, PYTHONPATH=str(pathlib.Path(tmp) / "src"), MPLBACKEND="Agg")
        env.pop("MUTANT_UNDER_TEST", None)
        rc = subprocess.call([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider",
                              *pytest_args], env=env, cwd=ROOT)
    print(f"{name}: pytest exit {rc} ({'killed' if rc == 1 else 'survived' if rc == 0 else 'error'})")
    return rc


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("generate")
    s = sub.add_parser("sample")
    s.add_argument("--n", type=int, default=300)
    s.add_argument("--seed", type=int, default=20261215)
    r = sub.add_parser("score")
    r.add_argument("--seed", type=int, default=20261215)
    r.add_argument("--take", type=int, default=None, help="score the first TAKE mutants of the sample")
    r.add_argument("--from", dest="source", type=pathlib.Path, default=None,
                   help="statuses saved by an earlier --save (default: mutants/)")
    r.add_argument("--save", type=pathlib.Path, default=None, help="write the sample's statuses here")
    h = sub.add_parser("hand", help="run tests against a copy of src with one mutant applied")
    h.add_argument("name")
    h.add_argument("pytest_args", nargs=argparse.REMAINDER)
    a = ap.parse_args(argv)
    if a.cmd == "generate":
        generate()
    elif a.cmd == "sample":
        sample(a.n, a.seed)
    elif a.cmd == "hand":
        return hand(a.name, a.pytest_args)
    else:
        score(a.seed, a.take, a.source, a.save)


if __name__ == "__main__":
    sys.exit(main())
