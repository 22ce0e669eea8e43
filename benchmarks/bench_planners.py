"""Throughput of the constrained MCTS baselines (`beliefcert bench planners`).

``*_queries_per_s``: one planning call at the paper's Lightdark budget (1e4 queries /
iterations, max depth 10, planning dt = 0.1) from the uniform initial belief with the paper's
outer filter size (1000 particles); queries_per_s = queries / median call time.
``*_episode_s``: whole closed-loop Lightdark episodes (10 s, simulator included) at the
paper's budget for dt = 0.1 and dt = 1, with the time a 100-episode evaluation would take on
one core.
``*_generic_queries_per_s``: the same planning call on the generic generative model
(`beliefcert.planners.generic`, built from the problem's contract, ``kernel="generic"``) beside
the compiled kernel the problem declares, both at the same smaller budget (the generic path is
too slow for the paper's 1e4 queries in a benchmark): ``ratio`` = compiled / generic
queries per second.  ``*_generic_toy1d_queries_per_s``: a problem with no compiled kernel.
"""
from __future__ import annotations

import statistics
import time

import numpy as np

from beliefcert import make, simulate
from beliefcert.bench import measure
from beliefcert.planners import (SearchConfig, generative_model, plan_cpft_dpw, plan_cpomcpow,
                                 planner_settings)

_PLAN = {"cpomcpow": (plan_cpomcpow, "true-cost"), "cpft-dpw": (plan_cpft_dpw, "heuristic")}


def _queries_per_s(name: str, env: str = "lightdark", dt: float = 0.1, *,
                   kernel: str = "auto", queries: int | None = None, repeat: int = 20,
                   max_time: float = 8.0) -> dict:
    problem = make(env)
    paper = planner_settings(problem)          # the problem's declared (paper) settings
    model = generative_model(problem, dt, kernel=kernel)
    plan, _ = _PLAN[name]
    leaf = paper.leaf.get(name, "zero")
    cfg = SearchConfig(queries=queries or paper.queries, depth=paper.depth, leaf=leaf)
    X = problem.sample_initial(paper.n_particles or problem.n_particles, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    last = {}

    def call():
        last["info"] = plan(model, X, rng, cfg)

    rec = measure(call, repeat=repeat, warmup=1 if model.generic else 2, max_time=max_time)
    info = last["info"]
    rec.update(queries=cfg.queries, depth=info.depth, dt=dt, n_nodes=info.n_nodes, env=env,
               leaf=leaf, kernel="generic" if model.generic else "compiled",
               queries_per_s=cfg.queries / rec["median_s"])
    return rec


#: the budget of the generic-vs-compiled comparison (queries per planning call)
GENERIC_QUERIES = 200


def _generic_vs_compiled(name: str, env: str) -> dict:
    """Generic model and compiled kernel of ``env`` at the same budget; ratio = compiled / generic."""
    gen = _queries_per_s(name, env, kernel="generic", queries=GENERIC_QUERIES, repeat=5,
                         max_time=20.0)
    fast = _queries_per_s(name, env, kernel="compiled", queries=GENERIC_QUERIES)
    gen.update(compiled_queries_per_s=fast["queries_per_s"],
               compiled_median_s=fast["median_s"],
               ratio=fast["queries_per_s"] / gen["queries_per_s"])
    return gen


def _episode(name: str, seeds=(0, 1, 2)) -> dict:
    problem = make("lightdark")
    rec = {}
    for dt in (0.1, 1.0):
        times = []
        for s in seeds:
            t0 = time.perf_counter()
            simulate(problem, name, seed=s, controller_options={"dt": dt})
            times.append(time.perf_counter() - t0)
        key = "dt0.1" if dt == 0.1 else "dt1"
        rec[f"{key}_median_s"] = statistics.median(times)
        rec[f"{key}_100_episodes_min"] = 100 * statistics.fmean(times) / 60
    rec["median_s"] = rec["dt0.1_median_s"]
    rec["episodes_per_dt"] = len(seeds)
    return rec


BENCHMARKS = {
    "cpomcpow_lightdark_queries_per_s": lambda: _queries_per_s("cpomcpow"),
    "cpftdpw_lightdark_queries_per_s": lambda: _queries_per_s("cpft-dpw"),
    "cpomcpow_lightdark_dt1_queries_per_s": lambda: _queries_per_s("cpomcpow", dt=1.0),
    "cpftdpw_lightdark_dt1_queries_per_s": lambda: _queries_per_s("cpft-dpw", dt=1.0),
    "cpomcpow_antenna_queries_per_s": lambda: _queries_per_s("cpomcpow", "antenna"),
    "cpftdpw_antenna_queries_per_s": lambda: _queries_per_s("cpft-dpw", "antenna"),
    "cpomcpow_lightdark_generic_queries_per_s": lambda: _generic_vs_compiled("cpomcpow", "lightdark"),
    "cpftdpw_lightdark_generic_queries_per_s": lambda: _generic_vs_compiled("cpft-dpw", "lightdark"),
    "cpomcpow_antenna_generic_queries_per_s": lambda: _generic_vs_compiled("cpomcpow", "antenna"),
    "cpftdpw_antenna_generic_queries_per_s": lambda: _generic_vs_compiled("cpft-dpw", "antenna"),
    "cpomcpow_generic_toy1d_queries_per_s": lambda: _queries_per_s(
        "cpomcpow", "toy1d", queries=GENERIC_QUERIES, repeat=5, max_time=20.0),
    "cpftdpw_generic_toy1d_queries_per_s": lambda: _queries_per_s(
        "cpft-dpw", "toy1d", queries=GENERIC_QUERIES, repeat=5, max_time=20.0),
    "cpomcpow_lightdark_episode_s": lambda: _episode("cpomcpow"),
    "cpftdpw_lightdark_episode_s": lambda: _episode("cpft-dpw"),
}
