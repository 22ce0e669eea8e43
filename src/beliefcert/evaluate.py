"""Monte Carlo evaluation of a controller on an environment (Table comparison_detailed etc.).

Episode seeds come from ``SeedSequence(seed).spawn(episodes)`` (one 32-bit integer per child,
reported per episode so that ``beliefcert simulate --seed S`` replays any episode).  Episodes
are independent, so the results are identical for any number of worker processes: workers
only change *where* an episode runs, never its seed.

Episode i's seed is computed on its own, as ``SeedSequence(seed, spawn_key=(i,))`` (the i-th
child of ``SeedSequence(seed).spawn(K)``, bit for bit), so an evaluation streams through its
episodes without a K-sized list of seeds; at most ``2 x workers`` chunks are in flight.

Where episodes run is an executor (`beliefcert.executors`): ``local`` (this process, or the
process pool below) or ``ray`` (one Ray task per episode, locally or on a cluster); episode i
always has seed ``episode_seed(seed, i)``, so the per-episode results are the same on every
executor.  ``stream=FILE.jsonl`` appends each finished episode to a JSON-lines file and
resumes from it (`beliefcert.stream`).

Guards (`beliefcert.resources`): the seed, counts and argument types are checked first; an
evaluation whose results or running episodes cannot fit in memory is refused before any
episode runs; the number of worker processes is capped at ``min(episodes, 4 x cores)`` (a
`WorkerCountWarning` when the core cap applies).

Interrupts: workers ignore SIGINT (the parent alone decides); on ``KeyboardInterrupt`` the
parent cancels the pending chunks, terminates and joins the workers and re-raises, so Ctrl-C
leaves no process behind and prints no worker tracebacks.
"""
from __future__ import annotations

import collections
import contextlib
import math
import multiprocessing as mp
import os
import signal
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from . import resources, validate
from .errors import BeliefCertError, InvalidParameterError
from .io import nonfinite_as_text
from .sim import EpisodeMetrics, simulate


def episode_seed(seed: int, index: int) -> int:
    """The seed of episode ``index`` of an evaluation with base ``seed``.

    ``SeedSequence(seed, spawn_key=(index,))`` is exactly the ``index``-th child of
    ``SeedSequence(seed).spawn(K)`` for any K > index, so this equals
    ``episode_seeds(seed, K)[index]`` without building the other K - 1 seeds."""
    s = validate.seed(seed)
    i = validate.integer("episode index", index, lo=0)
    child = np.random.SeedSequence(s, spawn_key=(i,))
    return int(child.generate_state(1, dtype=np.uint32)[0])


def iter_episode_seeds(seed: int, episodes: int, start: int = 0) -> Iterator[int]:
    """The seeds of episodes ``start .. episodes - 1``, one at a time (no list of K seeds)."""
    s = validate.seed(seed)
    k = validate.count("episodes", episodes, lo=0)
    for i in range(int(start), k):
        yield int(np.random.SeedSequence(s, spawn_key=(i,)).generate_state(1, dtype=np.uint32)[0])


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """The per-episode seeds of an evaluation (deterministic in ``seed``), as a list."""
    return list(iter_episode_seeds(seed, episodes))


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
            "seed": self.seed, "options": nonfinite_as_text(self.options),
            "env_overrides": nonfinite_as_text(self.env_overrides),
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


def _init_worker(env, env_overrides: dict, controller: str, options: dict,
                 n_particles: int | None, seed: int = 0, in_worker: bool = False) -> None:
    """Build the problem and controller once per process (``seed``: the evaluation's base
    seed; ``env``: a name or a problem object, which reaches a pool's workers once, pickled
    in the initializer's arguments).  In a worker process SIGINT is ignored: an interrupt is the parent's to handle."""
    if in_worker:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if hasattr(signal, "pthread_sigmask"):   # started with SIGINT blocked: see _sigint_deferred
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from .control import registry

    problem = make_problem(env, env_overrides)
    _WORKER.update(problem=problem, controller=controller, options=options,
                   n_particles=n_particles, seed=seed,
                   stack=registry.make(controller, problem, **options))


def _run_episode(seed: int) -> EpisodeMetrics:
    w = _WORKER
    return simulate(w["problem"], w["stack"], seed=seed, n_particles=w["n_particles"]).metrics


def _run_indices(indices: list[int]) -> list[tuple[int, EpisodeMetrics]]:
    """Episodes ``indices`` of the evaluation as ``(index, metrics)`` (seeds computed here)."""
    base = _WORKER["seed"]
    return [(i, _run_episode(episode_seed(base, i))) for i in indices]


def _start_method() -> str:
    """'fork' unless torch is already loaded in this process, else 'spawn'.

    fork needs no ``if __name__ == "__main__":`` guard in user scripts and starts fast; but a
    process whose torch (OpenMP) thread pool is running must not fork, so then spawn is used
    (and a script calling `evaluate` with workers > 1 needs the main guard)."""
    import sys

    if "torch" in sys.modules or "fork" not in mp.get_all_start_methods():
        return "spawn"
    return "fork"


@contextlib.contextmanager
def _sigint_deferred() -> Iterator[None]:
    """Block SIGINT in this thread while worker processes are started.

    A blocked signal stays pending instead of being lost: the workers start with SIGINT
    blocked (the mask survives fork and exec), so a Ctrl-C that reaches the whole process
    group while they boot cannot interrupt them before their initializer ignores SIGINT; the
    parent receives it as soon as it unblocks, as a ``KeyboardInterrupt`` here.  (Threads
    started meanwhile, such as the executor's manager thread, keep SIGINT blocked, so it is
    always the main thread that handles it.)  A no-op where ``pthread_sigmask`` is missing."""
    mask = getattr(signal, "pthread_sigmask", None)
    if mask is None:
        yield
        return
    mask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        mask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _stop_pool(ex: ProcessPoolExecutor, pending) -> None:
    """Cancel pending chunks, terminate the workers and wait for them (on an interrupt)."""
    for fut in pending:
        fut.cancel()
    procs = list((getattr(ex, "_processes", None) or {}).values())
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    ex.shutdown(wait=True, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(timeout=5)
            if p.is_alive():
                p.kill()
                p.join(timeout=5)


def _run_pool(workers: int, indices, init_args: tuple, collect) -> None:
    """Run the episodes ``indices`` (a list, or a count n for 0 .. n-1) in ``workers``
    processes, handing each chunk's ``(index, metrics)`` pairs to ``collect`` in the order of
    ``indices``; at most 2 x workers chunks are queued at a time."""
    if isinstance(indices, int):
        indices = range(indices)
    indices = list(indices)
    ctx = mp.get_context(_start_method())
    chunk = max(1, min(len(indices) // (8 * workers), 256))
    starts = iter(range(0, len(indices), chunk))
    pending: collections.deque = collections.deque()
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                             initargs=init_args + (True,))

    def submit_next() -> bool:
        start = next(starts, None)
        if start is None:
            return False
        pending.append(ex.submit(_run_indices, indices[start:start + chunk]))
        return True

    try:
        with _sigint_deferred():                  # workers are started here
            for _ in range(2 * workers):
                if not submit_next():
                    break
        while pending:
            results = pending.popleft().result()
            submit_next()
            collect(results)
    except BaseException:
        _stop_pool(ex, pending)
        raise
    ex.shutdown(wait=True)


def _as_dict(name: str, value) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise InvalidParameterError(f"{name} must be a dict of name -> value, got {value!r}")
    return dict(value)


def is_problem_name(env) -> bool:
    """True for a registered-name reference (a string), False for a problem object."""
    return isinstance(env, str)


def problem_name(env) -> str:
    """The name an entry point reports for ``env`` (a name, or a problem object's ``name``)."""
    if isinstance(env, str):
        return env
    return str(getattr(env, "name", type(env).__name__))


def problem_class(problem) -> str:
    """``module:qualname`` of a problem object's class (recorded for objects, not names)."""
    cls = type(problem)
    return f"{cls.__module__}:{cls.__qualname__}"


def check_problem_object(env) -> None:
    """Refuse what is neither a name nor an object of the `ReachAvoidProblem` protocol, and
    an object whose ``name`` is not a plain name (`beliefcert.problem.check_name`: it becomes
    part of file paths, models/<name>.pt and runs/train-<name>-s<seed>)."""
    from .problem import ReachAvoidProblem, check_name, missing_members

    if isinstance(env, str):
        return
    if env is None or isinstance(env, (bytes, int, float, dict, list, tuple)) \
            or not isinstance(env, ReachAvoidProblem):
        missing = missing_members(env)
        raise InvalidParameterError(
            f"env must be an environment name (a string; see `beliefcert list`) or a problem "
            f"object (beliefcert.problem.ReachAvoidProblem), got {env!r}"
            + (f" (missing: {', '.join(missing)})" if missing else ""))
    check_name(env.name)


def make_problem(env, overrides: dict | None = None):
    """The problem of an entry point, from a registered name or a problem object.

    A name: ``problems.make(env, **overrides)``.  A problem object (any `ReachAvoidProblem`,
    e.g. ``bc.make("antenna", horizon=5)`` or a user's own dataclass): used as is, or, with
    overrides, ``with_overrides(env, **overrides)`` (a dataclass problem only; anything else is
    refused).  Every failure is an `InvalidParameterError` (``name`` itself is refused by
    `problems.make`: the environment is chosen by ``env``)."""
    from dataclasses import is_dataclass

    from . import problems
    from .problem import with_overrides

    check_problem_object(env)
    overrides = _as_dict("env_overrides", overrides)
    try:
        if isinstance(env, str):
            return problems.make(env, **overrides)
        if not overrides:
            return env
        if not is_dataclass(env):
            raise InvalidParameterError(
                f"env_overrides {sorted(overrides)} need a dataclass problem; "
                f"{problem_name(env)!r} ({problem_class(env)}) is not one: build the problem "
                f"with the parameters you want instead")
        return with_overrides(env, **overrides)
    except BeliefCertError:
        raise
    except (ValueError, OverflowError) as exc:    # a value no field conversion accepts
        raise InvalidParameterError(
            f"{problem_name(env)}: invalid parameter value in {overrides}: {exc}") from None


def check_picklable(problem, where: str, dumps=None) -> None:
    """A problem object shipped to worker processes must pickle (``dumps``: `pickle.dumps`
    unless given, e.g. Ray's cloudpickle); else `InvalidParameterError` naming it and the fix
    (a class defined at module level, not inside a function)."""
    import pickle

    try:
        (dumps or pickle.dumps)(problem)
    except Exception as exc:
        raise InvalidParameterError(
            f"{problem_name(problem)!r} ({problem_class(problem)}) cannot be sent to {where}: "
            f"it does not pickle ({type(exc).__name__}: {exc}); define its class at module "
            f"level (not inside a function) with picklable fields, or run with workers=1"
        ) from None


def stream_config(env, controller: str, opts: dict, env_overrides: dict, seed: int,
                  episodes: int, n_particles: int | None) -> dict:
    """What a stream header records and a resumed stream must match: the names, the resolved
    options, the overrides, seed, episodes, particles and the `fingerprint` (problem
    parameters, checkpoint sha256 for BCLF controllers, package version).

    ``env`` is a name or a problem object; for an object the header's ``env`` is its name and
    the fingerprint also records its class (``module:qualname``), so a stream written for
    another problem class or other parameters is refused.  For a name nothing else is added
    (headers of name-based streams are unchanged)."""
    import json
    from types import SimpleNamespace

    from .experiments.runner import fingerprint

    fp = fingerprint(SimpleNamespace(env=env, env_overrides=env_overrides, controller=controller,
                                     options=opts))
    return json.loads(json.dumps(nonfinite_as_text(
        {"env": problem_name(env), "controller": controller, "options": opts, "env_overrides": env_overrides,
         "seed": seed, "episodes": episodes, "n_particles": n_particles, "fingerprint": fp}),
        default=str))


def evaluate(env, controller: str = "ref", *, episodes: int = 100, seed: int = 0,
             workers: int = 1, n_particles: int | None = None, options: dict | None = None,
             env_overrides: dict | None = None, progress: bool = False,
             executor="local", address: str | None = None, stream=None,
             restart_stream: bool = False) -> EvaluationResult:
    """Run ``episodes`` episodes; returns an `EvaluationResult` (same for any ``workers`` and
    any ``executor``).

    ``env``: a registered name (``"antenna"``) or a problem object (any `ReachAvoidProblem`:
    ``bc.make("antenna", horizon=5)``, a user's own dataclass).  An object runs as is on every
    executor; a process pool receives it once per worker (pickled in the initializer's
    arguments, for fork and spawn alike), so with ``workers > 1`` it must pickle: a class
    defined at module level (with spawn, importable by the workers; a script's ``__main__``
    is).  ``env_overrides`` with an object apply `with_overrides` (dataclass problems only).
    ``EvaluationResult.env`` is the problem's name.

    ``executor``: ``"local"`` (this process when ``workers == 1``, else a process pool),
    ``"ray"`` (episodes as Ray tasks; ``address`` joins a running cluster, else a local Ray
    instance of ``workers`` CPUs (all usable cores when ``workers == 1``) is started and shut
    down afterwards), or a `beliefcert.executors.Executor` object (kept open, for many
    evaluations on one Ray instance).  See `beliefcert.executors`.

    ``stream``: a JSON-lines file that receives one line per finished episode as it arrives
    (`beliefcert.stream`); if it already holds episodes of the same configuration they are
    reused and only the others run, so an interrupted evaluation resumes.  A stream of another
    configuration (or a damaged one) raises `InvalidParameterError` unless ``restart_stream``
    is true (then it is moved aside to ``<file>.old-<n>`` and a new one started).

    Raises `InvalidParameterError` for a bad seed (not an integer in [0, 2**63 - 1]), bad
    counts (episodes, workers >= 1; n_particles >= 1 or None), non-string names, an unknown
    executor or Ray missing, and for an evaluation that cannot fit in memory
    (`beliefcert.resources.check_evaluation`).  Local workers are capped at
    ``min(episodes, 4 x cores)``.
    """
    from . import executors as X

    check_problem_object(env)
    if not isinstance(controller, str):
        raise InvalidParameterError(
            f"controller must be a controller name (a string; see `beliefcert list`), got {controller!r}")
    episodes = validate.count("episodes", episodes)
    workers = validate.count("workers", workers)
    seed = validate.seed(seed)
    if n_particles is not None:
        n_particles = validate.count("n_particles", n_particles)
    if not isinstance(executor, X.Executor):
        X.check_executor(executor, address)
    if stream is not None:
        from .io import check_output_path

        if not isinstance(stream, (str, os.PathLike)) or str(stream) == "":
            raise InvalidParameterError(f"stream must be a file path, got {stream!r}")
        check_output_path(stream, what="stream file")
    from .control import registry

    env_overrides = _as_dict("env_overrides", env_overrides)
    problem = make_problem(env, env_overrides)                # validate early, in the parent
    opts = registry.resolve_options(controller, **_as_dict("options", options))
    is_local = isinstance(executor, X.LocalExecutor) or executor == "local"
    in_process = workers == 1 and is_local  # as asked: a pool even when capped to one worker,
    if is_local:                            # so torch never loads in the caller
        workers = resources.worker_count(workers, episodes)
    if not isinstance(env, str) and is_local and not in_process:
        check_picklable(problem, "worker processes")
    elif not isinstance(env, str) and not is_local:
        check_picklable(problem, "Ray workers", X.ray_dumps())
    name = problem_name(env)
    resources.check_evaluation(problem, episodes, workers if is_local else 1, n_particles,
                               in_process=in_process)
    spec = X.EvalSpec(env=env, env_overrides=env_overrides, controller=controller, options=opts,
                      n_particles=n_particles, seed=seed)
    results: dict[int, EpisodeMetrics] = {}
    st = None
    bar = None
    ex, owned = None, False
    try:
        if stream is not None:
            from .stream import EpisodeStream

            st = EpisodeStream(stream, stream_config(env, controller, opts, env_overrides, seed,
                                                     episodes, n_particles),
                               restart=bool(restart_stream))
            results.update(st.resumed)
            if st.resumed and progress:
                import sys
                print(f"resuming {stream}: {len(st.resumed)} of {episodes} episodes done",
                      file=sys.stderr, flush=True)
        todo = [i for i in range(episodes) if i not in results]
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=episodes, initial=episodes - len(todo), desc=f"{name}/{controller}",
                       unit="ep")

        def collect(chunk: list) -> None:
            if st is not None:
                st.write(chunk)
            for i, m in chunk:
                results[i] = m
            if bar is not None:
                bar.update(len(chunk))

        if todo:
            if is_local and not isinstance(executor, X.Executor):
                ex, owned = X.LocalExecutor(), True
            else:
                num_cpus = min(workers, resources.usable_cores()) if workers > 1 else None
                ex, owned = X.resolve(executor, address, num_cpus=num_cpus)
            X.run_indices(ex, spec, todo, workers, collect, in_process=in_process if is_local else None)
    finally:
        if bar is not None:
            bar.close()
        if st is not None:
            st.close()
        if owned:
            ex.close()
    return EvaluationResult(env=name, controller=controller, episodes=episodes, seed=seed,
                            options=opts, env_overrides=env_overrides,
                            per_episode=[results[i] for i in range(episodes)])
