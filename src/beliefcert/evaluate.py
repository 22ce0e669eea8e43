"""Monte Carlo evaluation of a controller on an environment (Table comparison_detailed etc.).

Episode seeds come from ``SeedSequence(seed).spawn(episodes)`` (one 32-bit integer per child,
reported per episode so that ``beliefcert simulate --seed S`` replays any episode).  Episodes
are independent, so the results are identical for any number of worker processes: workers
only change *where* an episode runs, never its seed.
"""
from __future__ import annotations

import math
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from .errors import InvalidParameterError
from .sim import EpisodeMetrics, simulate


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """The per-episode seeds of an evaluation (deterministic in ``seed``)."""
    children = np.random.SeedSequence(int(seed)).spawn(int(episodes))
    return [int(c.generate_state(1, dtype=np.uint32)[0]) for c in children]


@dataclass(frozen=True)
class EvaluationResult:
    env: str
    controller: str
    episodes: int
    seed: int
    options: dict
    env_overrides: dict
    per_episode: list            #: list[EpisodeMetrics]

    def _rate(self, key: str) -> float:
        return float(np.mean([getattr(e, key) for e in self.per_episode])) if self.per_episode else math.nan

    @property
    def reach(self) -> float:
        return self._rate("reached")

    @property
    def avoid(self) -> float:
        return self._rate("avoided")

    @property
    def success(self) -> float:
        return self._rate("success")

    @property
    def reach_first(self) -> float:
        """Diagnostic: fraction whose true state entered S_g before ever entering S_a (at any
        time; the paper's reach/success score the state at the end of the episode)."""
        return self._rate("entered_goal")

    def path_lengths(self, successful_only: bool = True) -> np.ndarray:
        return np.array([e.path_length for e in self.per_episode if e.success or not successful_only])

    def to_json(self) -> dict:
        pl = self.path_lengths(successful_only=True)
        return {
            "env": self.env, "controller": self.controller, "episodes": self.episodes,
            "seed": self.seed, "options": self.options, "env_overrides": self.env_overrides,
            "reach": self.reach, "avoid": self.avoid, "success": self.success,
            "reach_first": self.reach_first,
            "path_length_mean": float(pl.mean()) if pl.size else None,
            "path_length_std": float(pl.std()) if pl.size else None,
            "n_infeasible": int(sum(e.n_infeasible for e in self.per_episode)),
            "n_recoveries": int(sum(e.n_recoveries for e in self.per_episode)),
            "per_episode": [{k: v for k, v in e.to_dict().items() if k != "wall_time"}
                            for e in self.per_episode],
        }


# ------------------------------------------------------------------ worker side
_WORKER: dict = {}


def _init_worker(env: str, env_overrides: dict, controller: str, options: dict,
                 n_particles: int | None) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from . import problems
    from .control import registry

    problem = problems.make(env, **env_overrides)
    _WORKER.update(problem=problem, controller=controller, options=options,
                   n_particles=n_particles,
                   stack=registry.make(controller, problem, **options))


def _run_episode(seed: int) -> EpisodeMetrics:
    w = _WORKER
    return simulate(w["problem"], w["stack"], seed=seed, n_particles=w["n_particles"]).metrics


def _start_method() -> str:
    """'fork' unless torch is already loaded in this process, else 'spawn'.

    fork needs no ``if __name__ == "__main__":`` guard in user scripts and starts fast; but a
    process whose torch (OpenMP) thread pool is running must not fork, so then spawn is used
    (and a script calling `evaluate` with workers > 1 needs the main guard)."""
    import sys

    if "torch" in sys.modules or "fork" not in mp.get_all_start_methods():
        return "spawn"
    return "fork"


def evaluate(env: str, controller: str = "ref", *, episodes: int = 100, seed: int = 0,
             workers: int = 1, n_particles: int | None = None, options: dict | None = None,
             env_overrides: dict | None = None, progress: bool = False) -> EvaluationResult:
    """Run ``episodes`` episodes; returns an `EvaluationResult` (same for any ``workers``)."""
    if int(episodes) < 1:
        raise InvalidParameterError(f"episodes must be >= 1, got {episodes}")
    if int(workers) < 1:
        raise InvalidParameterError(f"workers must be >= 1, got {workers}")
    from . import problems
    from .control import registry

    env_overrides = dict(env_overrides or {})
    problems.make(env, **env_overrides)                       # validate early, in the parent
    opts = registry.resolve_options(controller, **(options or {}))
    seeds = episode_seeds(seed, episodes)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=len(seeds), desc=f"{env}/{controller}", unit="ep")
    results: list[EpisodeMetrics] = []
    init_args = (env, env_overrides, controller, opts, n_particles)
    if workers == 1:
        _init_worker(*init_args)
        for s in seeds:
            results.append(_run_episode(s))
            if bar is not None:
                bar.update(1)
    else:
        ctx = mp.get_context(_start_method())
        with ProcessPoolExecutor(max_workers=int(workers), mp_context=ctx,
                                 initializer=_init_worker, initargs=init_args) as ex:
            for m in ex.map(_run_episode, seeds, chunksize=max(1, len(seeds) // (8 * workers))):
                results.append(m)
                if bar is not None:
                    bar.update(1)
    if bar is not None:
        bar.close()
    return EvaluationResult(env=env, controller=controller, episodes=len(seeds), seed=int(seed),
                            options=opts, env_overrides=env_overrides, per_episode=results)
