"""Resource guards: refuse, before the work, runs that cannot fit in this machine's memory,
and keep the number of worker processes sensible.

A particle filter's memory grows linearly in the particle count N, an evaluation's results
linearly in the episode count K.  ``--particles 1000000000`` or ``--episodes 10**12`` would
otherwise grow until the operating system kills the process (or the machine swaps to a halt);
here they are refused at once, with the memory needed and the memory available.

How the estimates were measured
-------------------------------
*Particles.*  The peak of ``tracemalloc`` during `beliefcert.sim.simulate` (horizon 0.5 s,
after a warm-up run) at N = 5,000 and N = 40,000, per extra particle, divided by ``n x 8``
bytes (one float per state coordinate) -- the number of N x n float arrays alive at once:

=========== ====== =========== ============ ========
environment n      ref         ref+bcbf     ours
=========== ====== =========== ============ ========
toy1d       1      6.0         10.0         --
lightdark   1      5.9         10.0         10.0
antenna     2      4.4         34.0         34.0
bumper      2      4.5         8.5          8.5
space       4      3.0         105.7        5.0
=========== ====== =========== ============ ========

Without a safety filter the belief holds at most ~6 particle-sized arrays at once (the
particles, the Euler-Maruyama drift, noise and new state, the barrier values and history
state, the resampling indices); the estimate uses `STATE_ARRAYS` = 8.  The BCBF adds, per
particle, gradient, Hessian and diffusion terms of its constraint rows, which grow like n^2:
543 B/particle on Antenna (n = 2) and 3,383 B/particle on the space platform (n = 4); the
estimate adds `FILTER_ARRAYS` = 32 arrays of N x n x n floats (1,024 B/particle on Antenna,
4,096 B/particle on the space platform).  Both are upper bounds of what was measured, so a
run that is refused would not have fitted; the guard is meant to stop impossible requests,
not to budget memory to the last megabyte.

*Episodes.*  One `EpisodeMetrics` takes 372 B, its JSON dictionary 475 B, its share of the
``json.dumps(..., indent=1)`` text 310 B; the peak while writing 100,000 of them was 3.1 kB
per episode.  `RESULT_BYTES` = 4,096.

*Workers.*  A worker process (Python, numpy, the problem and the controller) is counted
`WORKER_BYTES` = 200 MB on top of its particles.

Available memory is ``MemAvailable`` of ``/proc/meminfo`` (what the kernel can give without
swapping), lowered to the cgroup limit (``memory.max - memory.current``) when the process runs
in a memory-limited container; elsewhere ``os.sysconf("SC_AVPHYS_PAGES")``.  When neither is
readable the guards do not refuse anything.
"""
from __future__ import annotations

import math
import os
import warnings
from pathlib import Path

from .errors import InvalidParameterError

#: particle-sized (N x n float64) arrays alive at once in the belief and the simulator
STATE_ARRAYS = 8
#: extra N x n x n float64 arrays alive at once in the BCBF safety filter
FILTER_ARRAYS = 32
#: bytes per episode kept by an evaluation (its `EpisodeMetrics` and its JSON record)
RESULT_BYTES = 4096
#: bytes of one worker process besides its particles (interpreter, numpy, controller)
WORKER_BYTES = 200 * 2**20
#: bytes per record of a `Trajectory` (time series at the measurement rate), besides snapshots
RECORD_BYTES = 2048
#: bytes per sampled belief of ``analyze two-particle`` (peak RSS grew by 2.2 kB per sample
#: at 400,000 samples: the network's activations and the closed-loop arrays)
TWO_PARTICLE_SAMPLE_BYTES = 4096
#: workers per usable core above which `worker_count` caps the request
WORKERS_PER_CORE = 4


class WorkerCountWarning(UserWarning):
    """More workers were asked for than this machine can use; the count was capped."""


# ------------------------------------------------------------------ what the machine has
def available_memory() -> int | None:
    """Bytes this process can still allocate without swapping, or None if unknown."""
    avail = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
                break
    except (OSError, ValueError, IndexError):
        avail = None
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            avail = None
    limit = _cgroup_room()
    if limit is not None:
        avail = limit if avail is None else min(avail, limit)
    return avail


def _cgroup_room() -> int | None:
    """memory.max - memory.current of this process's cgroup (v2), or None (no limit)."""
    try:
        rel = ""
        for line in Path("/proc/self/cgroup").read_text().splitlines():
            if line.startswith("0::"):
                rel = line[3:].strip().lstrip("/")
        base = Path("/sys/fs/cgroup") / rel
        raw = (base / "memory.max").read_text().strip()
        if raw == "max":
            return None
        return max(0, int(raw) - int((base / "memory.current").read_text().strip()))
    except (OSError, ValueError):
        return None


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity; os.cpu_count() elsewhere)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


# ------------------------------------------------------------------ estimates
def particle_bytes(n_particles: int, n: int, *, filtered: bool = True) -> int:
    """Estimated peak bytes of a belief of ``n_particles`` particles in R^n during an episode
    (``filtered``: behind the BCBF safety filter).  See the module docstring for the factors."""
    per = 8 * n * STATE_ARRAYS + (8 * n * n * FILTER_ARRAYS if filtered else 0)
    return int(n_particles) * per


def episode_bytes(problem, n_particles: int | None = None, *, filtered: bool = True,
                  record_particles: int = 0) -> int:
    """Estimated peak bytes of one `simulate` episode: the particles, the fine-rate true path
    ``(horizon/dt + 1) x n`` floats, the records at the measurement rate and their particle
    snapshots (``min(record_particles, N) x n`` floats each)."""
    N = int(problem.n_particles if n_particles is None else n_particles)
    n = int(problem.n)
    steps = _steps(problem.horizon, problem.dt)
    records = _steps(problem.horizon, problem.meas_period) + 1
    snap = min(int(record_particles), N) * n * 8 if record_particles else 0
    return (particle_bytes(N, n, filtered=filtered) + (steps + 1) * n * 8
            + records * (RECORD_BYTES + snap))


def _steps(horizon, step) -> int:
    try:
        k = float(horizon) / float(step)
    except (TypeError, ValueError, ZeroDivisionError):
        return 0
    return int(k) if math.isfinite(k) and k > 0 else 0


def _gb(b: float) -> str:
    if b >= 1e14:
        return f"{b / 1e9:.3g} GB"
    return f"{b / 1e9:.2f} GB" if b >= 1e8 else f"{b / 1e6:.1f} MB"


def ig_decisions(problem) -> int:
    """The most IG decisions one episode can hold (``ceil(horizon / ig_period)``, at least 1):
    what the analyses that keep a record per decision budget their memory by."""
    return max(1, math.ceil(float(problem.horizon) / float(problem.ig_period)))


def require_memory(needed: int, what: str, *, hint: str = "",
                   available: int | None = None) -> None:
    """Raise `InvalidParameterError` if ``needed`` bytes exceed the memory available.

    ``available`` defaults to `available_memory()`; nothing is refused when it is unknown.
    """
    avail = available_memory() if available is None else available
    if avail is None or needed <= avail:
        return
    raise InvalidParameterError(
        f"{what} needs about {_gb(needed)} of memory, but only {_gb(avail)} is available"
        + (f"; {hint}" if hint else ""))


def check_episode(problem, n_particles: int | None = None, *, filtered: bool = True,
                  record_particles: int = 0, available: int | None = None) -> int:
    """Refuse an episode whose estimated memory (`episode_bytes`) exceeds what is available;
    returns the estimate."""
    N = int(problem.n_particles if n_particles is None else n_particles)
    need = episode_bytes(problem, N, filtered=filtered, record_particles=record_particles)
    require_memory(need, f"an episode of {problem.name} with {N:,} particles"
                   + (f" ({record_particles:,} recorded per measurement)" if record_particles else ""),
                   hint="use fewer particles (--particles), a shorter horizon or fewer recorded particles",
                   available=available)
    return need


def check_evaluation(problem, episodes: int, workers: int, n_particles: int | None = None, *,
                     filtered: bool = False, in_process: bool | None = None,
                     available: int | None = None) -> int:
    """Refuse an evaluation whose results (``episodes x RESULT_BYTES``) plus its running
    episodes (``workers`` at once, each `episode_bytes` plus `WORKER_BYTES` unless
    ``in_process``, default ``workers == 1``) exceed the memory available; returns the estimate.

    The parent does not build the controller, so by default the particles are counted without
    the safety filter (a lower bound); each episode checks its exact stack in `simulate`."""
    results = int(episodes) * RESULT_BYTES
    per = episode_bytes(problem, n_particles, filtered=filtered)
    in_process = workers == 1 if in_process is None else in_process
    running = int(workers) * (per + (0 if in_process else WORKER_BYTES))
    N = int(problem.n_particles if n_particles is None else n_particles)
    require_memory(results + running,
                   f"an evaluation of {int(episodes):,} episodes ({_gb(results)} of results) with "
                   f"{int(workers)} worker(s) of {N:,} particles",
                   hint="use fewer episodes, workers or particles", available=available)
    return results + running


def worker_count(workers: int, episodes: int, *, cores: int | None = None) -> int:
    """The number of worker processes actually started: ``min(workers, episodes,
    WORKERS_PER_CORE x cores)``.

    More workers than episodes would only idle, so that cap is silent; more than
    `WORKERS_PER_CORE` per usable core only adds memory and start-up time (each worker is a
    process with its own copy of the problem and controller), so that cap is announced with a
    `WorkerCountWarning`.  Results do not depend on the count."""
    cores = usable_cores() if cores is None else int(cores)
    cap = WORKERS_PER_CORE * cores
    asked = int(workers)
    used = max(1, min(asked, cap, int(episodes)))
    if asked > cap:
        warnings.warn(f"workers={asked} capped at {used} (at most {WORKERS_PER_CORE} per core on "
                      f"{cores} usable core(s), and no more than the {int(episodes)} episode(s))",
                      WorkerCountWarning, stacklevel=3)
    return used
