"""Where episodes run: the in-process / process-pool ``local`` executor and the ``ray`` one.

An executor runs a set of episode *indices* of one evaluation (`EvalSpec`) and hands each
finished episode to a callback as ``(index, EpisodeMetrics)``.  Episode ``i`` is always
simulated with seed ``episode_seed(spec.seed, i)`` on a problem and controller stack built
from the same names and resolved options, so the per-episode results do not depend on the
executor, the number of workers or the order in which episodes finish.  The problem is a
registered name or a problem object (`beliefcert.evaluate.make_problem`).

* ``local`` (`LocalExecutor`): ``workers == 1`` runs in this process; otherwise a process
  pool (`beliefcert.evaluate._run_pool`, unchanged from before: lazily computed seeds,
  chunks, at most 2 x workers chunks queued, SIGINT handled by the parent alone).
* ``ray`` (`RayExecutor`): each episode is one Ray task pinned to one CPU (``num_cpus=1``,
  with OMP/MKL/OpenBLAS/numba threads set to 1 in the workers and torch to 1 thread, so
  tasks never oversubscribe the cores).  The evaluation's spec (names, resolved options,
  overrides, seed) is shipped once with ``ray.put``; each Ray worker process keeps the
  problem and controller stack it built in a small per-process cache keyed by the spec's
  token, so a stack is built once per worker process and evaluation, not once per episode.
  ``ray.init(address=...)`` joins a cluster when an address is given; otherwise an already
  initialised Ray is used, or a local instance is started (and shut down by `close`).  At
  most 2 x (cluster CPUs) tasks are in flight.  On an interrupt (or any error) the pending
  tasks are cancelled before the exception propagates.

Ray is optional (``pip install 'beliefcert[ray]'``) and imported only when the ``ray``
executor is asked for; without it `make_executor` raises `InvalidParameterError`.

Checkpoint files named in controller options (``model=...``) are read by the workers from
the same path: on a multi-node cluster that path must exist on every node (a shared file
system, or the same checkout everywhere).
"""
from __future__ import annotations

import collections
import contextlib
import os
import uuid
from dataclasses import dataclass, field
from typing import Callable, Iterable

from .errors import InvalidParameterError

EXECUTORS = ("local", "ray")

#: thread settings of a Ray worker: one task = one CPU (numba, BLAS, OpenMP, torch)
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                     "NUMBA_NUM_THREADS": "1"}


@dataclass(frozen=True)
class EvalSpec:
    """What every episode of one evaluation shares (plain, picklable data; ``env`` is a name
    or a picklable problem object, built in each worker by `beliefcert.evaluate.make_problem`)."""

    env: object                   #: a registered name or a problem object (pickled to workers)
    env_overrides: dict
    controller: str
    options: dict                 #: resolved controller options
    n_particles: int | None
    seed: int                     #: the evaluation's base seed
    token: str = field(default_factory=lambda: uuid.uuid4().hex)

    def init_args(self) -> tuple:
        return (self.env, self.env_overrides, self.controller, self.options, self.n_particles,
                self.seed)


Collect = Callable[[list], None]          #: receives [(index, EpisodeMetrics), ...]


class Executor:
    """Runs episode indices of an `EvalSpec`; a context manager (``close`` at exit)."""

    name = "?"

    def run(self, spec: EvalSpec, indices: list[int], workers: int, collect: Collect) -> None:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LocalExecutor(Executor):
    """This process (``workers == 1``) or a pool of ``workers`` processes."""

    name = "local"

    def run(self, spec: EvalSpec, indices: list[int], workers: int, collect: Collect,
            in_process: bool | None = None) -> None:
        from .evaluate import _init_worker, _run_episode, _run_pool, episode_seed

        in_process = (workers == 1) if in_process is None else in_process
        if not indices:
            return
        if in_process:
            _init_worker(*spec.init_args())
            for i in indices:
                collect([(i, _run_episode(episode_seed(spec.seed, i)))])
        else:
            _run_pool(workers, indices, spec.init_args(), collect)


# ------------------------------------------------------------------ ray
def import_ray():
    """``import ray``, or `InvalidParameterError` saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise InvalidParameterError(
            f"the 'ray' executor needs Ray, which is not installed ({exc}); install it with "
            f"pip install 'beliefcert[ray]' (or pip install 'ray>=2.9'), or use --executor local"
        ) from None
    return ray


def ray_dumps():
    """Ray's serializer for the objects it ships (cloudpickle), or `pickle.dumps` without Ray."""
    try:
        from ray import cloudpickle
        return cloudpickle.dumps
    except ImportError:
        import pickle
        return pickle.dumps


_RAY_CACHE: "collections.OrderedDict[str, tuple]" = collections.OrderedDict()


def _ray_worker_state(spec: EvalSpec):
    """The (problem, stack) of ``spec`` in this Ray worker process, built on first use."""
    state = _RAY_CACHE.get(spec.token)
    if state is None:
        for k, v in SINGLE_THREAD_ENV.items():
            os.environ.setdefault(k, v)
        import sys
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(1)
        from .control import registry
        from .evaluate import make_problem

        problem = make_problem(spec.env, spec.env_overrides)
        state = (problem, registry.make(spec.controller, problem, **spec.options))
        _RAY_CACHE[spec.token] = state
        while len(_RAY_CACHE) > 2:               # a worker serves one evaluation at a time
            _RAY_CACHE.popitem(last=False)
        if "torch" in sys.modules:               # a BCLF controller may just have loaded it
            sys.modules["torch"].set_num_threads(1)
    return state


def _ray_episode(spec: EvalSpec, index: int):
    """Episode ``index`` of ``spec`` (runs inside a Ray task)."""
    from .evaluate import episode_seed
    from .sim import simulate

    problem, stack = _ray_worker_state(spec)
    metrics = simulate(problem, stack, seed=episode_seed(spec.seed, index),
                       n_particles=spec.n_particles).metrics
    return index, metrics


class RayExecutor(Executor):
    """Episodes as Ray tasks (one CPU each) on a local instance or a cluster."""

    name = "ray"

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None):
        self.ray = import_ray()
        self.address = address
        self.started = False
        self.interrupted = False    #: a run ended by Ctrl-C (close() then shuts Ray down quietly)
        if address:
            _check_reachable(address)
        if address and self.ray.is_initialized():
            current = self.ray.get_runtime_context().gcs_address
            if address.strip() not in (current, "auto"):
                raise InvalidParameterError(
                    f"Ray is already connected to {current!r} in this process, not {address!r}; "
                    f"use the ray executor without an address, or call ray.shutdown() first")
        if not self.ray.is_initialized():
            import logging
            kw = dict(include_dashboard=False, logging_level=logging.WARNING,
                      log_to_driver=False, configure_logging=True,
                      runtime_env={"env_vars": dict(SINGLE_THREAD_ENV, **_pythonpath())})
            if address:
                kw["address"] = address
            elif num_cpus is not None:
                kw["num_cpus"] = int(num_cpus)
            try:
                self.ray.init(**kw)
            except (ConnectionError, ValueError, RuntimeError) as exc:
                raise InvalidParameterError(
                    f"cannot start or join Ray{f' at {address!r}' if address else ''}: {exc}") from None
            self.started = True
        self._remote = self.ray.remote(num_cpus=1, max_retries=1)(_ray_episode)

    def capacity(self) -> int:
        try:
            return max(1, int(self.ray.cluster_resources().get("CPU", 1)))
        except Exception:                                   # pragma: no cover
            return 1

    def run(self, spec: EvalSpec, indices: list[int], workers: int, collect: Collect) -> None:
        ray = self.ray
        if not indices:
            return
        spec_ref = ray.put(spec)                 # shipped once, shared by every task
        todo = iter(indices)
        limit = 2 * self.capacity()
        pending: list = []

        def submit_next() -> bool:
            i = next(todo, None)
            if i is None:
                return False
            pending.append(self._remote.remote(spec_ref, i))
            return True

        try:
            for _ in range(limit):
                if not submit_next():
                    break
            while pending:
                done, rest = ray.wait(pending, num_returns=1, timeout=None)
                pending[:] = rest
                batch = ray.get(done)
                for _ in done:
                    submit_next()
                collect(list(batch))
        except BaseException as exc:
            self.interrupted = self.interrupted or isinstance(exc, KeyboardInterrupt)
            # A Ray this run started is shut down by close(), which ends its workers; cancelling
            # there as well raced with tasks completing and crashed the driver inside Ray
            # ("Tried to complete task that was not pending", seen with force=True under
            # load).  On a cluster we joined, queued tasks are cancelled without killing the
            # workers; a task already running finishes and its result is dropped.
            if not self.started:
                for ref in pending:
                    try:
                        ray.cancel(ref, force=False)
                    except Exception:
                        pass
            raise

    def close(self) -> None:
        import sys

        # (a Ctrl-C outside run() shows as the exception being handled: close() runs in the
        # caller's finally while it propagates)
        interrupted = self.interrupted or isinstance(sys.exc_info()[1], KeyboardInterrupt)
        if self.started and self.ray.is_initialized():
            # Ctrl-C: the user gets one line ("interrupted", the CLI's), not the core worker's
            # C++ log of the tasks shutdown cuts off ("task_manager.cc: Failed to push error to
            # driver ...", seen in 1 of 4 runs of the Ctrl-C test)
            with _stderr_silenced() if interrupted else contextlib.nullcontext():
                self.ray.shutdown()
        self.started = False


@contextlib.contextmanager
def _stderr_silenced():
    """File descriptor 2 (where Ray's C++ logging writes) goes to /dev/null and is restored
    afterwards; Python's ``sys.stderr`` is flushed on both sides."""
    import sys

    sys.stderr.flush()
    saved, null = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)


def _check_reachable(address: str, timeout: float = 10.0) -> None:
    """Fail fast on a ``HOST:PORT`` (or ``ray://HOST:PORT``) nobody listens on: ``ray.init``
    itself retries for minutes before giving up."""
    import re
    import socket

    m = re.fullmatch(r"(?:ray://)?\[?([^\]\s]+?)\]?:(\d{1,5})", address.strip())
    if m is None:
        return                         # "auto", "local", ...: left to Ray
    host, port = m.group(1), int(m.group(2))
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as exc:
        raise InvalidParameterError(
            f"cannot reach a Ray cluster at {address!r} ({exc.strerror or exc}); start its head "
            f"node with `ray start --head --port {port}` or check the address") from None


def _pythonpath() -> dict:
    """Ray workers import this package as the driver does (a checkout on PYTHONPATH)."""
    pp = os.environ.get("PYTHONPATH")
    return {"PYTHONPATH": pp} if pp else {}


def check_executor(name, address=None) -> tuple[str, str | None]:
    """Validate an executor name and address (before any work)."""
    if not isinstance(name, str) or name not in EXECUTORS:
        raise InvalidParameterError(f"executor must be one of {', '.join(EXECUTORS)}, got {name!r}")
    if address is not None:
        if name != "ray":
            raise InvalidParameterError(f"an address ({address!r}) needs the ray executor, not {name!r}")
        if not isinstance(address, str) or not address.strip():
            raise InvalidParameterError(f"address must be a Ray address such as HEAD:6379 or "
                                        f"'auto', got {address!r}")
    return name, address


def make_executor(name: str = "local", address: str | None = None, *,
                  num_cpus: int | None = None) -> Executor:
    """The named executor (``local`` or ``ray``); Ray is imported only here, on demand."""
    name, address = check_executor(name, address)
    if name == "local":
        return LocalExecutor()
    return RayExecutor(address, num_cpus=num_cpus)


def resolve(executor, address=None, *, num_cpus=None) -> tuple[Executor, bool]:
    """``(executor, owned)``: an `Executor` passed in is used as is (not closed by the
    callee); a name builds one that the callee must close."""
    if isinstance(executor, Executor):
        if address is not None:
            raise InvalidParameterError("address applies to an executor name, not an Executor object")
        return executor, False
    return make_executor(executor, address, num_cpus=num_cpus), True


def run_indices(ex: Executor, spec: EvalSpec, indices: Iterable[int], workers: int,
                collect: Collect, in_process: bool | None = None) -> None:
    indices = list(indices)
    if isinstance(ex, LocalExecutor):
        ex.run(spec, indices, workers, collect, in_process=in_process)
    else:
        ex.run(spec, indices, workers, collect)
