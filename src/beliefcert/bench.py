"""Benchmark harness behind ``beliefcert bench`` (benchmarks, not timed tests).

Benchmarks live in ``benchmarks/bench_<topic>.py`` at the repository root.  Each module
exposes ``BENCHMARKS: dict[str, Callable[[], dict]]``; a function returns one record
``{"name": ..., "median_s": ..., **details}`` (use `measure` for the timing).  Records that
compare with an obvious alternative carry the alternative's time in the same run and a
``ratio`` (machines are noisy; ratios travel better than seconds).
"""
from __future__ import annotations

import importlib.util
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Callable

from .errors import UnknownNameError


def measure(fn: Callable[[], object], *, repeat: int = 50, warmup: int = 3,
            max_time: float = 10.0) -> dict:
    """Median / min / mean wall time of ``fn()`` over ``repeat`` calls after ``warmup`` calls,
    and the median CPU time of the process per call (``cpu_median_s``, all threads: on a
    shared machine the wall time grows with the other jobs, the CPU time much less).

    Stops early after ``max_time`` seconds (at least 5 timed calls).
    """
    for _ in range(warmup):
        fn()
    times: list[float] = []
    cpu: list[float] = []
    t_end = time.perf_counter() + max_time
    for i in range(repeat):
        c0 = time.process_time()
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if i >= 4 and time.perf_counter() > t_end:
            break
    return {"median_s": statistics.median(times), "min_s": min(times),
            "mean_s": statistics.fmean(times), "repeats": len(times),
            "cpu_median_s": statistics.median(cpu)}


def benchmark_dir() -> Path:
    """The repository's ``benchmarks/`` folder (next to ``src/``), or ./benchmarks."""
    here = Path(__file__).resolve().parents[2] / "benchmarks"
    return here if here.is_dir() else Path.cwd() / "benchmarks"


def discover(directory: Path | None = None) -> dict[str, Callable[[], dict]]:
    """All registered benchmark functions, by record name."""
    directory = directory or benchmark_dir()
    found: dict[str, Callable[[], dict]] = {}
    for path in sorted(directory.glob("bench_*.py")):
        spec = importlib.util.spec_from_file_location(f"_beliefcert_bench_{path.stem}", path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
        found.update(getattr(mod, "BENCHMARKS", {}))
    return found


def run(only: list[str] | None = None, json_path: str | None = None, *,
        echo: Callable[[str], None] = print) -> list[dict]:
    """Run the selected benchmarks (all by default); optionally write the records as JSON."""
    found = discover()
    names = list(found)
    if only:
        unknown = [n for n in only if not any(k == n or k.startswith(n) for k in names)]
        if unknown:
            raise UnknownNameError("benchmark", unknown[0], names)
        names = [k for k in names if any(k == n or k.startswith(n) for n in only)]
    records = []
    for name in names:
        echo(f"running {name} ...")
        rec = found[name]()
        rec.setdefault("name", name)
        records.append(rec)
        extra = {k: v for k, v in rec.items() if k not in ("name", "median_s")}
        echo(f"  {rec['name']}: median {rec['median_s'] * 1e3:.3f} ms  {json.dumps(extra, default=str)}")
    if json_path:
        from .io import atomic_write_text

        atomic_write_text(json_path, json.dumps(records, indent=2, default=str))
    return records
