"""The full control cycle on the space platform at 8000 particles, as a rate (issue 11 item 4).

One fine cycle is what the robot runs at 50 Hz (DESIGN.md's data flow): the BCBF
``certify`` of the held input, the Euler-Maruyama propagation of every particle (and of the
true state in simulation), the measurement update at its rate (``meas_period / dt`` cycles)
and the BCLF information-gathering decision amortised over its period (``ig_period / dt``
cycles).  It is measured on the real code path, ``simulate(space, "ours")`` over a short
horizon, so nothing is left out; the record also gives each part's median per call and its
amortised share.

The comparison in the same run is the same cycle with the problem's declared fast paths hidden
(``fused_step``, ``barrier_with_trace``, ``barrier_all``), i.e. the generic numpy paths a
problem without compiled kernels gets: ``ratio_generic_vs_fast``.  ``cpu_median_s`` is the
process CPU time per cycle (the machine is shared: the wall time grows with the other jobs),
``in_loop_cpu_s`` the main thread's CPU time per cycle in each part *inside* the episodes
(``rest``: the loop, the records, the goal test, the true state's step), and
``load_average_1min`` the load when the run started.

Measured on the shared 2-core machine, 2026-12-15 (README speed table): at commit cd28f9b the
cycle took 1.98 ms (506 Hz) at load ~0.7.  The compiled summaries, the unrolled space barrier,
the one-pass resampling and the compiled parts of the BCLF inference (issue 11; episodes
bit-identical, `tools/compare_episodes.py`) were measured against that commit alternately in
one session at load 6-8 (no quiet window): CPU per cycle 2.72-2.98 ms before, 2.11-2.39 ms
after.  What remains per cycle is listed in ``in_loop_cpu_s`` and in the README.

    beliefcert bench --only control_cycle
"""
from __future__ import annotations

import os
import time

import numpy as np

from beliefcert import ParticleBelief, make, simulate
from beliefcert.bench import measure
from beliefcert.control import registry
from beliefcert.control.reference import reference_input

FAST_PATHS = ("fused_step", "barrier_with_trace", "barrier_all")
N = 8000
HORIZON = 1.0           #: simulated seconds per timed episode (50 fine cycles)


class GenericPaths:
    """The same problem with its optional compiled fast paths hidden (generic numpy paths)."""

    def __init__(self, problem):
        self._p = problem

    def __getattr__(self, name):
        if name in FAST_PATHS:
            raise AttributeError(name)
        return getattr(self._p, name)


def _cycle_rate(problem, repeat: int) -> tuple[float, int, float]:
    """(wall seconds per cycle, cycles per episode, CPU seconds per cycle), medians."""
    stack = registry.make("ours", problem)
    steps = round(problem.horizon / problem.dt)

    def episode():
        simulate(problem, stack, seed=0, n_particles=N)

    rec = measure(episode, repeat=repeat, warmup=1, max_time=30.0)
    return rec["median_s"] / steps, steps, rec["cpu_median_s"] / steps


def _parts(problem) -> dict:
    """Median of each part of the cycle on a belief of N particles, and the amortisation."""
    rng = np.random.default_rng(0)
    b = ParticleBelief.initial(problem, rng, N)
    x = problem.initial_state(rng)
    z = problem.measure(x[None], rng)[0]
    stack = registry.make("ours", problem)
    u = reference_input(problem, b.mean)
    k_meas = round(problem.meas_period / problem.dt)
    k_ig = round(problem.ig_period / problem.dt)
    out = {
        "propagate_s": measure(lambda: b.propagate(u), repeat=50)["median_s"],
        "update_s": measure(lambda: b.update(z), repeat=50)["median_s"],
        "certify_s": measure(lambda: stack.filter.certify(b, u), repeat=50)["median_s"],
        "ig_act_s": measure(lambda: stack.ig.act(b, u, 0.0), repeat=10)["median_s"],
        "meas_every_cycles": k_meas, "ig_every_cycles": k_ig,
    }
    out["sum_of_parts_s"] = (out["propagate_s"] + out["certify_s"] + out["update_s"] / k_meas
                             + out["ig_act_s"] / k_ig)
    return out


def control_cycle_space_N8000() -> dict:
    """Closed-loop cycles per second of `ours` on the space platform with 8000 particles."""
    problem = make("space", horizon=HORIZON)
    load = os.getloadavg()[0]
    per_cycle, steps, cpu = _cycle_rate(problem, repeat=7)
    generic, _, generic_cpu = _cycle_rate(GenericPaths(problem), repeat=3)
    rec = {"name": "control_cycle_space_N8000", "median_s": per_cycle,
           "value": 1.0 / per_cycle, "unit": "Hz", "goal_value": 1000.0, "N": N,
           "cycles_per_episode": steps, "cpu_median_s": cpu, "cpu_value": 1.0 / cpu,
           "generic_median_s": generic, "generic_cpu_median_s": generic_cpu,
           "generic_value": 1.0 / generic, "ratio_generic_vs_fast": generic / per_cycle,
           "load_average_1min": load}
    rec.update(_parts(problem))
    rec["in_loop_cpu_s"] = _in_loop_parts(problem)
    return rec


def _in_loop_parts(problem, episodes: int = 5) -> dict:
    """CPU time of the main thread per cycle in each part, measured inside real episodes (the
    parts above run on a fixed belief with warm caches; inside the loop they share the caches
    with each other), and ``rest``: the loop itself, the records, the goal test."""
    stack = registry.make("ours", problem)
    steps = round(problem.horizon / problem.dt)
    spent: dict = {}

    def timed(fn, label):
        def call(*a, **k):
            t0 = time.thread_time()
            try:
                return fn(*a, **k)
            finally:
                spent[label] = spent.get(label, 0.0) + time.thread_time() - t0
        return call

    saved = (ParticleBelief.propagate, ParticleBelief.update)
    stack.filter.certify = timed(stack.filter.certify, "certify")
    stack.ig.act = timed(stack.ig.act, "ig_act")
    ParticleBelief.propagate = timed(saved[0], "propagate")
    ParticleBelief.update = timed(saved[1], "update")
    try:
        simulate(problem, stack, seed=0, n_particles=N)          # warm-up
        spent.clear()
        t0 = time.thread_time()
        for _ in range(episodes):
            simulate(problem, stack, seed=0, n_particles=N)
        total = time.thread_time() - t0
    finally:
        ParticleBelief.propagate, ParticleBelief.update = saved
    out = {k: v / (episodes * steps) for k, v in spent.items()}
    out["total"] = total / (episodes * steps)
    out["rest"] = out["total"] - sum(v for k, v in out.items() if k != "total")
    return out


BENCHMARKS = {"control_cycle_space_N8000": control_cycle_space_N8000}

if __name__ == "__main__":
    import json

    print(json.dumps(control_cycle_space_N8000(), indent=1))
