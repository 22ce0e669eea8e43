"""Seed sweeps: train several BCLF seeds in parallel and pick one by closed-loop success.

``train_sweep(env, seeds, ...)`` (CLI: ``beliefcert train --seeds 0-3``) trains every seed
with `beliefcert.learning.train.train` into its own run folder and candidate checkpoint
(``<out stem>-s<seed>.pt`` beside ``out``; run folders ``runs/train-<env>-s<seed>``, or
``<work_root>/s<seed>``), in parallel:

* ``local``: one process per seed, at most as many as there are usable cores (spawned, one
  torch thread each; they ignore SIGINT: on Ctrl-C the parent stops them and each run keeps
  its last periodic resume state, so ``--resume`` continues it);
* ``ray``: one Ray task per seed (``num_cpus=1``; on a multi-node cluster the output paths
  must be on a file system every node shares).

Then every candidate is evaluated with ``controller`` (default ``ours``) on the evaluation
seeds the caller names (``select_seeds``, ``select_episodes`` episodes each, through
`beliefcert.evaluate.evaluate` on the same executor), and the candidate with the highest
mean success wins (ties: the higher mean reach, then the lower training seed).  The chosen
checkpoint is copied atomically to ``out`` with a ``meta["selection"]`` record (the
selection seeds, episodes, controller and scores), and a JSON report of every candidate's
scores is written to ``<out stem>-selection.json``.  The selection seeds should differ from
the seeds a table is evaluated on (the tables use seed 0): selecting on the test seeds
would bias the reported success upwards.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from ..errors import InvalidParameterError

#: the most seeds one sweep may train
MAX_SEEDS = 256


def parse_seeds(text, what: str = "--seeds") -> list[int]:
    """``"0-3"`` -> [0, 1, 2, 3]; ``"0,2,5"``; mixed ``"0-2,7"``; a list of ints as is.
    Each seed is validated; duplicates and empty parts are refused."""
    from .. import validate as V

    if isinstance(text, (list, tuple)):
        seeds = [V.seed(s, what) for s in text]
    else:
        if not isinstance(text, str) or not text.strip():
            raise InvalidParameterError(f"{what} must look like 0-3 or 0,2,5, got {text!r}")
        seeds = []
        for part in text.split(","):
            part = part.strip()
            m = re.fullmatch(r"(\d+)\s*-\s*(\d+)", part)
            if m:
                a, b = V.seed(m.group(1), what), V.seed(m.group(2), what)
                if b < a:
                    raise InvalidParameterError(f"{what}: range {part!r} is empty (end < start)")
                if b - a + 1 > MAX_SEEDS:
                    raise InvalidParameterError(f"{what}: range {part!r} has more than {MAX_SEEDS} seeds")
                seeds.extend(V.seed(s, what) for s in range(a, b + 1))
            elif re.fullmatch(r"\d+", part):
                seeds.append(V.seed(part, what))
            else:
                raise InvalidParameterError(f"{what} must look like 0-3 or 0,2,5 (non-negative "
                                            f"integers), got the part {part!r} in {text!r}")
    if not seeds:
        raise InvalidParameterError(f"{what}: no seeds given")
    if len(seeds) > MAX_SEEDS:
        raise InvalidParameterError(f"{what}: {len(seeds)} seeds, at most {MAX_SEEDS}")
    dup = sorted({s for s in seeds if seeds.count(s) > 1})
    if dup:
        raise InvalidParameterError(f"{what}: seed(s) {dup} given twice")
    return seeds


@dataclass(frozen=True)
class SweepResult:
    path: str                 #: the chosen checkpoint (a copy of the winning candidate)
    chosen_seed: int
    report_path: str
    report: dict


def candidate_path(out: Path, seed: int) -> Path:
    return out.with_name(f"{out.stem}-s{int(seed)}{out.suffix}")


def report_path(out: Path) -> Path:
    return out.with_name(f"{out.stem}-selection.json")


def _ignore_sigint() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _train_one(job: dict) -> dict:
    """One seed's training run (in a worker process or a Ray task); returns a plain dict."""
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ.setdefault(k, "1")
    from .train import train

    r = train(job["env"], steps=job["steps"], seed=job["seed"], out=job["out"],
              resume=job["resume"], work_dir=job["work_dir"], progress=False,
              env_overrides=job["env_overrides"], **job["overrides"])
    return {"seed": r.seed, "path": r.path, "steps": r.steps, "wall_time_s": r.wall_time_s}


def _train_local(jobs: list[dict], say) -> list[dict]:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    from ..evaluate import _sigint_deferred, _stop_pool
    from ..resources import usable_cores

    procs = max(1, min(len(jobs), usable_cores()))
    if procs == 1:
        out = []
        for job in jobs:
            out.append(_train_one(job))
            say(f"[sweep] seed {job['seed']} trained -> {out[-1]['path']}")
        return out
    ex = ProcessPoolExecutor(max_workers=procs, mp_context=mp.get_context("spawn"),
                             initializer=_ignore_sigint)
    pending: set = set()
    done_by_seed: dict[int, dict] = {}
    try:
        with _sigint_deferred():
            futs = {ex.submit(_train_one, job): job for job in jobs}
        pending = set(futs)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                r = f.result()
                done_by_seed[r["seed"]] = r
                say(f"[sweep] seed {r['seed']} trained -> {r['path']} ({r['wall_time_s']:.0f} s)")
    except BrokenProcessPool:
        _stop_pool(ex, pending)
        from ..errors import BeliefCertError
        raise BeliefCertError("a training process ended abruptly (killed, or out of memory); "
                              "rerun with --resume to continue each seed from its last saved "
                              "state") from None
    except BaseException:
        _stop_pool(ex, pending)
        raise
    ex.shutdown(wait=True)
    return [done_by_seed[j["seed"]] for j in jobs]


def _train_ray(jobs: list[dict], ex, say) -> list[dict]:
    ray = ex.ray
    remote = ray.remote(num_cpus=1, max_retries=0)(_train_one)
    refs = {remote.remote(job): job for job in jobs}
    pending = list(refs)
    done_by_seed: dict[int, dict] = {}
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for r in ray.get(done):
                done_by_seed[r["seed"]] = r
                say(f"[sweep] seed {r['seed']} trained -> {r['path']} ({r['wall_time_s']:.0f} s)")
    except BaseException:
        for ref in pending:
            try:
                ray.cancel(ref, force=True)
            except Exception:
                pass
        raise
    return [done_by_seed[j["seed"]] for j in jobs]


class _one_torch_thread:
    """Selection episodes run here with one torch thread, as in a pool worker (a torch loaded
    earlier would otherwise use every core per forward pass, much slower on a busy machine);
    the caller's setting is restored afterwards."""

    def __enter__(self):
        import sys

        self.torch = sys.modules.get("torch")
        if self.torch is not None:
            self.old = self.torch.get_num_threads()
            self.torch.set_num_threads(1)
        return self

    def __exit__(self, *exc):
        if self.torch is not None:
            self.torch.set_num_threads(self.old)


def _copy_with_selection(src: Path, dst: Path, selection: dict) -> None:
    """Copy a checkpoint atomically, recording ``selection`` in its metadata."""
    import torch

    from ..io import atomic_path
    from .checkpoint import _plain, load_checkpoint

    load_checkpoint(src)                            # validated before it is copied
    obj = torch.load(src, map_location="cpu", weights_only=True)
    obj["meta"]["selection"] = _plain(selection)
    with atomic_path(dst) as tmp:
        with open(tmp, "wb") as fh:
            torch.save(obj, fh)
            fh.flush()
            os.fsync(fh.fileno())


def _score(r: dict, env, controller, select_seeds, select_episodes, eval_workers,
           env_overrides, executor, say) -> dict:
    """Closed-loop scores of one candidate on every selection seed."""
    from ..evaluate import evaluate

    per_seed = []
    for s in select_seeds:
        res = evaluate(env, controller, episodes=select_episodes, seed=s, workers=eval_workers,
                       options={"model": r["path"]}, env_overrides=env_overrides,
                       executor=executor)
        per_seed.append({"seed": s, "reach": res.reach, "avoid": res.avoid,
                         "success": res.success})
    n = len(per_seed)
    cand = {"seed": r["seed"], "path": r["path"], "steps": r["steps"],
            "wall_time_s": r["wall_time_s"], "evaluations": per_seed,
            "success": sum(p["success"] for p in per_seed) / n,
            "reach": sum(p["reach"] for p in per_seed) / n,
            "avoid": sum(p["avoid"] for p in per_seed) / n}
    say(f"[sweep] seed {r['seed']}: success {cand['success']:.3f} reach {cand['reach']:.3f} "
        f"on selection seeds {list(select_seeds)}")
    return cand


def train_sweep(env: str, seeds, *, steps: int | None = None, out=None,
                select_seeds=(1000,), select_episodes: int = 20, controller: str = "ours",
                executor: str = "local", address: str | None = None, resume: bool = False,
                work_root=None, eval_workers: int = 1, progress: bool = True, log=None,
                env_overrides: dict | None = None, **overrides) -> SweepResult:
    """Train ``seeds`` in parallel, select one by closed-loop success, copy it to ``out``.

    Everything is checked before any training: the seeds (`parse_seeds`), the selection seeds
    and episode count, the controller name (it must take a ``model`` option), the executor,
    and every output path (candidates, the report, ``out``)."""
    from .. import validate as V
    from ..control import registry
    from ..executors import check_executor, make_executor
    from ..io import atomic_write_json, check_output_dir, check_output_path
    from .checkpoint import default_model_dir
    from .train import default_work_dir

    if not isinstance(env, str) or env == "two-particle":
        raise InvalidParameterError(f"a seed sweep selects by closed-loop success on an "
                                    f"environment; got env {env!r}")
    seeds = parse_seeds(seeds)
    select_seeds = parse_seeds(select_seeds, "select seeds")
    select_episodes = V.count("select episodes", select_episodes)
    eval_workers = V.count("eval workers", eval_workers)
    if steps is not None:
        steps = V.count("steps", steps)
    executor, address = check_executor(executor, address)
    if "model" not in registry.spec(controller).options:
        raise InvalidParameterError(f"controller {controller!r} uses no BCLF checkpoint; choose "
                                    f"one with a 'model' option (e.g. ours, ref+bclf)")
    out = Path(out) if out is not None else default_model_dir() / f"{env}.pt"
    check_output_path(out, what="checkpoint", suffixes=(".pt", ".pth"))
    rep = report_path(out)
    check_output_path(rep, what="selection report")
    jobs = []
    for s in seeds:
        cand = candidate_path(out, s)
        check_output_path(cand, what="candidate checkpoint", suffixes=(".pt", ".pth"))
        work = Path(work_root) / f"s{s}" if work_root is not None else default_work_dir(env, s)
        check_output_dir(work, what="work folder")
        jobs.append({"env": env, "steps": steps, "seed": s, "out": str(cand), "resume": bool(resume),
                     "work_dir": str(work), "env_overrides": dict(env_overrides or {}),
                     "overrides": dict(overrides)})
    say = (log or (lambda s: print(s, flush=True))) if progress else (lambda s: None)
    from ..evaluate import make_problem
    make_problem(env, env_overrides)            # a bad override fails here, not in a worker

    ex = make_executor(executor, address) if executor == "ray" else None
    try:
        say(f"[sweep] training {env} seeds {seeds} on the {executor} executor")
        trained = _train_ray(jobs, ex, say) if ex is not None else _train_local(jobs, say)

        with _one_torch_thread():
            candidates = [_score(r, env, controller, select_seeds, select_episodes,
                                 eval_workers, env_overrides, ex or "local", say)
                          for r in trained]
    finally:
        if ex is not None:
            ex.close()
    best = max(candidates, key=lambda c: (c["success"], c["reach"], -c["seed"]))
    selection = {"controller": controller, "select_seeds": select_seeds,
                 "select_episodes": select_episodes, "chosen_seed": best["seed"],
                 "success": best["success"], "reach": best["reach"],
                 "rule": "highest mean success over the selection seeds; ties: higher reach, "
                         "then lower training seed"}
    _copy_with_selection(Path(best["path"]), out, dict(selection, candidates=[
        {"seed": c["seed"], "success": c["success"]} for c in candidates]))
    report = {"env": env, "seeds": seeds, "steps": steps, "executor": executor,
              "env_overrides": dict(env_overrides or {}), **selection,
              "chosen_path": best["path"], "out": str(out), "candidates": candidates}
    atomic_write_json(rep, report, indent=1)
    say(f"[sweep] chose seed {best['seed']} (success {best['success']:.3f}) -> {out}; report {rep}")
    return SweepResult(path=str(out), chosen_seed=int(best["seed"]), report_path=str(rep),
                       report=report)
