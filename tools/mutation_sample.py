"""Sampled mutation score (issue 12, item 8): list every mutant, draw a seeded sample, score it.

A full mutmut run over the configured modules (``[tool.mutmut] only_mutate``) is about 10,000
mutants, which at 2 to 15 mutants a minute on a shared 2-core machine takes days.  The score
is therefore estimated from a seeded uniform random sample of the mutants (docs/mutation.md,
"Sampled score"):

    python tools/mutation_sample.py generate            # mutmut's own generation step only
    python tools/mutation_sample.py sample --n 300 --seed 20261215
    mutmut run --max-children 1 $(cat results/mutation/sample_20261215.txt)
    python tools/mutation_sample.py score --seed 20261215

``make mutate-sample`` runs the four steps.  ``generate`` calls mutmut's generation functions
(the ones ``mutmut run`` calls first) without collecting test statistics or running a mutant,
and writes every mutant name to ``results/mutation/all_mutants.txt`` and the per-module totals
to ``results/mutation/all_mutants.json``.  ``sample`` draws ``n`` names without replacement with
``numpy.random.default_rng(seed).choice`` from the sorted list (a uniform sample, so the
per-module shares follow the module sizes).  ``score`` reads mutmut's results
(``mutants/**/*.py.meta``), counts the survivors listed in docs/mutation.md as
``- `name` (equivalent): ...`` as equivalent, and prints the kill rate with a 95 % Wilson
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


def judged() -> dict[str, str]:
    text = DOC.read_text() if DOC.exists() else ""
    return dict(re.findall(r"^- `([^`]+)` \((equivalent|import-time)\):", text, re.M))


def results() -> dict[str, str]:
    from mutmut.stats import status_by_exit_code  # noqa: PLC0415

    out = {}
    for meta in (ROOT / "mutants" / "src").rglob("*.py.meta"):
        for name, code in json.loads(meta.read_text())["exit_code_by_key"].items():
            out[name] = status_by_exit_code[code]
    return out


KILLED = ("killed", "timeout", "segfault")


def score(seed: int, extra_killed: pathlib.Path | None = None) -> None:
    chosen = (OUTDIR / f"sample_{seed}.txt").read_text().split()
    status, eq = results(), judged()
    # survivors killed by tests written after the run, each confirmed by a rerun of the mutant
    later = set(extra_killed.read_text().split()) if extra_killed and extra_killed.exists() else set()
    rows: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for name in chosen:
        st = status.get(name, "not checked")
        if st == "survived" and name in eq:
            st = eq[name]
        if st in ("survived", "no tests") and name in later:
            st = "killed later"
        rows[module_of(name)][st] += 1
    cols = ["killed", "timeout", "segfault", "survived", "no tests", "equivalent", "import-time",
            "not checked", "killed later"]
    total: collections.Counter = collections.Counter()
    print(f"sample {seed}: {len(chosen)} mutants")
    print("| module | sampled | " + " | ".join(cols) + " | score (run) | 95 % Wilson | score (now) | 95 % Wilson |")
    print("|---" * (len(cols) + 6) + "|")
    for mod in sorted(rows) + ["**total**"]:
        c = rows[mod] if mod != "**total**" else total
        if mod != "**total**":
            total.update(c)
        k_run = sum(c[s] for s in KILLED)
        n_run = k_run + c["survived"] + c["no tests"] + c["killed later"]
        k_now = k_run + c["killed later"]

        def fmt(k: int, n: int) -> tuple[str, str]:
            if not n:
                return "-", "-"
            lo, hi = wilson(k, n)
            return f"{k}/{n} = {100 * k / n:.1f} %", f"[{100 * lo:.1f}, {100 * hi:.1f}] %"

        run_s, run_i = fmt(k_run, n_run)
        now_s, now_i = fmt(k_now, n_run)
        print(f"| {mod} | {sum(c.values())} | " + " | ".join(str(c[s]) for s in cols)
              + f" | {run_s} | {run_i} | {now_s} | {now_i} |")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("generate")
    s = sub.add_parser("sample")
    s.add_argument("--n", type=int, default=300)
    s.add_argument("--seed", type=int, default=20261215)
    r = sub.add_parser("score")
    r.add_argument("--seed", type=int, default=20261215)
    r.add_argument("--killed-later", type=pathlib.Path, default=OUTDIR / "killed_later.txt")
    a = ap.parse_args(argv)
    if a.cmd == "generate":
        generate()
    elif a.cmd == "sample":
        sample(a.n, a.seed)
    else:
        score(a.seed, a.killed_later)


if __name__ == "__main__":
    sys.exit(main())
