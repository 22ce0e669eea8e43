"""Foundation benchmarks: particle-filter step on the space platform, Lightdark evaluation.

Run with ``beliefcert bench --only pf_step evaluate_lightdark``.
"""
from __future__ import annotations

import os
import time

import numba
import numpy as np

from beliefcert import ParticleBelief, evaluate, make, resampling
from beliefcert.bench import measure
from beliefcert.normals import standard_normal


def _space_belief(N: int, track_history: bool):
    p = make("space")
    rng = np.random.default_rng(0)
    b = ParticleBelief.initial(p, rng, N, track_history=track_history)
    z = p.measure(p.initial_state(rng)[None], rng)[0]
    return p, b, z


def pf_step_space_N8000() -> dict:
    """One fine propagation step + one measurement update with resampling, N = 8000.

    Measured with the history state on (what the BCBF needs) and off.  Beside it, in the same
    run: the parts (the 8000 x 2 standard normals alone, the compiled barrier value of the
    history state, the update alone) and two alternatives: the barrier value through the
    kernel that loops over the avoid boxes (what ran before the unrolled two-box kernel; the
    same numbers) and resampling with numpy searchsorted instead of the compiled kernel.
    Issue 11's goal is 0.35 ms.  The random stream must not change, so the normals are
    numpy's numbers drawn by `beliefcert.normals` (``normals_s``; numpy's own call beside it:
    ``normals_numpy_s``, ``normals_ratio_numpy_vs_ours``), and the history state's barrier
    value runs on all numba threads from `space.H_PARALLEL_MIN` particles (``barrier_value_s``;
    one thread beside it: ``barrier_value_serial_s``, ``barrier_value_ratio_serial_vs_threads``;
    the same numbers)."""
    from beliefcert.problems import space as space_mod

    p, b, z = _space_belief(8000, True)
    u = np.array([0.1, -0.05])

    def step():
        b.propagate(u)
        b.update(z)

    rec = measure(step, repeat=300, warmup=20)
    _, b2, _ = _space_belief(8000, False)

    def step_nohist():
        b2.propagate(u)
        b2.update(z)

    nohist = measure(step_nohist, repeat=300, warmup=20)
    rec["median_s_without_history"] = nohist["median_s"]
    rec["cpu_median_s_without_history"] = nohist["cpu_median_s"]
    rng0 = np.random.default_rng(3)
    rec["normals_s"] = measure(lambda: standard_normal(rng0, (8000, 2)), repeat=300)["median_s"]
    rec["normals_numpy_s"] = measure(lambda: rng0.standard_normal((8000, 2)), repeat=300)["median_s"]
    rec["normals_ratio_numpy_vs_ours"] = rec["normals_numpy_s"] / rec["normals_s"]
    X = b.X.copy()
    H = np.empty(8000)
    boxes, k, tau = p._boxes, float(p.blend), float(p.lookahead)
    rec["barrier_value_s"] = measure(lambda: p.barrier(X), repeat=300)["median_s"]
    rec["barrier_value_serial_s"] = measure(
        lambda: space_mod._h_serial(X, boxes, k, tau, H), repeat=300)["median_s"]
    rec["barrier_value_ratio_serial_vs_threads"] = rec["barrier_value_serial_s"] / rec["barrier_value_s"]
    rec["numba_threads"] = numba.get_num_threads()
    rec["barrier_value_box_loop_s"] = measure(
        lambda: space_mod._barrier_h_kernel(X, boxes, k, tau, H), repeat=300)["median_s"]
    rec["barrier_value_ratio_loop_vs_unrolled"] = rec["barrier_value_box_loop_s"] / rec["barrier_value_s"]
    b3 = b.copy(rng=np.random.default_rng(4))
    rec["update_s"] = measure(lambda: b3.update(z), repeat=300)["median_s"]
    w = np.random.default_rng(1).random(8000)
    rng = np.random.default_rng(2)

    def numpy_systematic():
        c = np.cumsum(w)
        c /= c[-1]
        return np.searchsorted(c, (rng.random() + np.arange(8000)) / 8000)

    ours = measure(lambda: resampling.systematic(w, rng), repeat=500, warmup=20)["median_s"]
    alt = measure(numpy_systematic, repeat=500, warmup=20)["median_s"]
    rec.update(name="pf_step_space_N8000", N=8000, goal_s=0.35e-3,
               resample_median_s=ours, resample_numpy_searchsorted_s=alt,
               resample_ratio_numpy_vs_ours=alt / ours, load_average_1min=os.getloadavg()[0])
    return rec


def _evaluate_100(env: str, controller: str) -> tuple:
    """(result, seconds) of 100 episodes on 2 workers, and 20 episodes on 1 worker scaled to
    100 (the comparison in the same run)."""
    t0 = time.perf_counter()
    res = evaluate(env, controller, episodes=100, seed=0, workers=2)
    t2 = time.perf_counter() - t0
    t0 = time.perf_counter()
    evaluate(env, controller, episodes=20, seed=0, workers=1)
    return res, t2, (time.perf_counter() - t0) * 5


def evaluate_lightdark_ref_100() -> dict:
    """100 episodes of `ref` on Lightdark with 2 workers (and 1 worker for the ratio)."""
    res, t2, t1 = _evaluate_100("lightdark", "ref")
    return {"name": "evaluate_lightdark_ref_100", "median_s": t2, "repeats": 1, "goal_s": 30.0,
            "workers": 2, "estimated_1_worker_s": t1, "reach": res.reach, "avoid": res.avoid}


def evaluate_antenna_ours_100() -> dict:
    """100 episodes of `ours` on Antenna with 2 workers (issue 11's table: goal 20 s), beside
    20 episodes on 1 worker scaled to 100 (the ratio shows what the pool buys)."""
    res, t2, t1 = _evaluate_100("antenna", "ours")
    return {"name": "evaluate_antenna_ours_100", "median_s": t2, "repeats": 1, "goal_s": 20.0,
            "workers": 2, "estimated_1_worker_s": t1, "ratio_1_vs_2_workers": t1 / t2,
            "success": res.success, "avoid": res.avoid}


def evaluate_lightdark_ref_100_ray() -> dict:
    """The same 100 episodes on the Ray executor (a local instance of 2 CPUs), as a ratio to
    the 2-worker process pool timed in the same run.  ``median_s`` excludes starting Ray
    (``ray_start_s``); the per-episode results must equal the pool's."""
    try:
        import ray
    except ImportError:
        return {"name": "evaluate_lightdark_ref_100_ray", "median_s": float("nan"),
                "skipped": "ray is not installed (pip install 'beliefcert[ray]')"}
    from beliefcert.executors import make_executor

    t0 = time.perf_counter()
    pool = evaluate("lightdark", "ref", episodes=100, seed=0, workers=2)
    t_pool = time.perf_counter() - t0
    was_running = ray.is_initialized()
    t0 = time.perf_counter()
    ex = make_executor("ray", num_cpus=2)
    t_start = time.perf_counter() - t0
    try:
        t0 = time.perf_counter()
        res = evaluate("lightdark", "ref", episodes=100, seed=0, executor=ex)
        t_ray = time.perf_counter() - t0
    finally:
        if not was_running:
            ex.close()
    same = res.to_json()["per_episode"] == pool.to_json()["per_episode"]
    return {"name": "evaluate_lightdark_ref_100_ray", "median_s": t_ray, "repeats": 1,
            "cpus": 2, "ray_start_s": t_start, "pool_2_workers_s": t_pool,
            "ratio_ray_vs_pool": t_ray / t_pool, "same_per_episode_results": same,
            "ray_version": ray.__version__}


BENCHMARKS = {
    "pf_step_space_N8000": pf_step_space_N8000,
    "evaluate_lightdark_ref_100": evaluate_lightdark_ref_100,
    "evaluate_antenna_ours_100": evaluate_antenna_ours_100,
    "evaluate_lightdark_ref_100_ray": evaluate_lightdark_ref_100_ray,
}
