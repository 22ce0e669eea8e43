"""Tests of the constrained MCTS baselines (beliefcert.planners)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from beliefcert import InvalidParameterError, evaluate, make, simulate
from beliefcert.control import registry
from beliefcert.planners import (SearchConfig, TreePlanner, effective_depth, generative_model,
                                 plan_cpft_dpw, plan_cpomcpow, two_path_model, update_budget)
from beliefcert.planners.tree import dual_update

PLANNERS = {"cpomcpow": plan_cpomcpow, "cpft-dpw": plan_cpft_dpw}
START = np.zeros((1, 1))          # the two-path start state, as a one-particle belief


# ----------------------------------------------------------------------------- models
@pytest.mark.parametrize("env", ["lightdark", "antenna"])
@pytest.mark.parametrize("dt", [0.1, 1.0])
def test_generative_model_agrees_with_the_problem(env, dt):
    problem = make(env)
    model = generative_model(problem, dt)
    rng = np.random.default_rng(0)
    lo, hi = problem.bounds[:, 0], problem.bounds[:, 1]
    X = lo + (hi - lo) * rng.random((400, problem.n))
    for a in range(model.n_actions):
        tr = model.step(X, a, rng)
        if a == model.stop:
            assert tr.terminal.all() and np.array_equal(tr.X, X)
            assert set(np.unique(tr.reward)) <= {100.0, -100.0}
            assert np.array_equal(tr.reward == 100.0, problem.in_goal(X))
            continue
        # s' = s + u dt + noise of the environment's SDE over dt
        drift = X + model.actions[a] * dt
        assert np.abs(tr.X - drift).max() < 6 * problem.process_noise * math.sqrt(dt)
        assert np.array_equal(tr.cost == 1.0, problem.in_unsafe(tr.X))
        assert np.array_equal(model.goal_distance(tr.X) == 0.0, problem.in_goal(tr.X))
        moving = ~tr.terminal
        assert np.all(tr.reward[moving] <= -model.params[4])           # step penalty
        assert np.all(tr.reward[tr.terminal] == 100.0)                 # Antenna goal
    # the planner's likelihood is the environment's, up to a constant
    z = problem.measure(X[:1], rng)[0]
    d = model.log_likelihood(z, X) - problem.log_likelihood(z, X)
    assert np.allclose(d, d[0])
    assert effective_depth(1000, model.gamma) == (90 if env == "lightdark" else 459)
    assert effective_depth(10, model.gamma) == 10


def test_depth_cost_and_options():
    problem = make("lightdark")
    model = generative_model(problem, 0.1, cost="depth")
    assert model.state_cost(np.array([[9.0], [10.5], [12.0]])).tolist() == [0.0, 0.5, 2.0]
    assert generative_model(problem, 0.1, stop=False).stop == -1
    with pytest.raises(InvalidParameterError):
        generative_model(problem, 0.03)                   # not a multiple of problem.dt
    with pytest.raises(InvalidParameterError, match="no compiled planner kernel"):
        generative_model(make("toy1d"), 0.1, kernel="compiled")   # toy1d declares none
    assert generative_model(make("toy1d"), 0.1).generic           # ... and gets the generic one
    with pytest.raises(InvalidParameterError):
        generative_model(problem, 0.1, kernel="numba")
    with pytest.raises(InvalidParameterError):
        SearchConfig(leaf="nope")
    assert model.lambda_max(0.0) == math.inf
    assert model.lambda_max(0.5) == pytest.approx((model.r_max - model.r_min) / (0.05 * 0.5))


# ----------------------------------------------------------------------------- constrained optimum
@pytest.mark.parametrize("name", list(PLANNERS))
def test_constrained_optimum_as_queries_grow(name):
    plan = PLANNERS[name]
    model = two_path_model(budget=0.0)            # the greedy path costs, the budget is 0
    few = plan(model, START, np.random.default_rng(0), SearchConfig(queries=2, depth=5, ucb_c=1.0))
    assert few.action == 1                         # too few queries: the cost is not seen yet
    for seed in range(5):
        info = plan(model, START, np.random.default_rng(seed),
                    SearchConfig(queries=2000, depth=5, ucb_c=1.0))
        assert info.action == 0                    # the constrained optimum
        assert info.Qc[1] > info.tau and info.Q[1] > info.Q[0] - 1.0
        assert info.lam > 0.0                      # lambda rose: Qc(greedy) > tau
        assert info.Qc[0] == 0.0


@pytest.mark.parametrize("name", list(PLANNERS))
def test_unconstrained_when_budget_is_large(name):
    info = PLANNERS[name](two_path_model(budget=100.0), START, np.random.default_rng(1),
                          SearchConfig(queries=2000, depth=5, ucb_c=1.0))
    assert info.action == 1 and info.lam == 0.0


@pytest.mark.parametrize("name", list(PLANNERS))
def test_lambda_rises_while_the_cost_estimate_exceeds_the_budget(name):
    # chunks of 256 simulations (time_limit > 0) record lambda after each chunk
    cfg = SearchConfig(queries=2048, depth=5, ucb_c=1.0, time_limit=60.0)
    info = PLANNERS[name](two_path_model(budget=0.0), START, np.random.default_rng(2), cfg)
    assert np.all(np.diff(info.lam_trace) >= 0) and info.lam_trace[-1] > 0
    # one step of dual ascent: up by step (Qc - tau) when the estimate exceeds tau, clipped
    assert dual_update(1.0, 0.5, 2.0, 0.5, 10.0) == pytest.approx(1.75)
    assert dual_update(1.0, 0.5, 0.0, 4.0, 10.0) == 0.0
    assert dual_update(9.0, 0.5, 10.0, 0.0, 10.0) == 10.0


@pytest.mark.parametrize("name", list(PLANNERS))
def test_progressive_widening_bound(name):
    model = generative_model(make("lightdark"), 1.0)
    X = make("lightdark").sample_initial(1000, np.random.default_rng(0))
    cfg = SearchConfig(queries=3000, depth=10, leaf="zero")
    info = PLANNERS[name](model, X, np.random.default_rng(0), cfg, keep_tree=True)
    n, kids = info.tree["an_N"], info.tree["an_nchild"]
    v = n > 0
    # a child is added only while #children <= k N^alpha (N counted before the visit),
    # so after N visits: #children <= k (N - 1)^alpha + 1 <= k N^alpha + 1
    assert np.all(kids[v] <= cfg.k_obs * (n[v] - 1.0) ** cfg.alpha_obs + 1 + 1e-9)
    assert np.all(kids[v] <= np.maximum(cfg.k_obs * n[v] ** cfg.alpha_obs, 1) + 1)
    busiest = np.argmax(n)
    assert 1 < kids[busiest] < n[busiest] / 10    # widening happened, and was limited


# ----------------------------------------------------------------------------- planner as controller
def test_budget_is_spent_and_stop_latches():
    assert update_budget(0.5, 0.2, 0.95, 0.0) == pytest.approx(0.3 / 0.95)
    assert update_budget(0.1, 0.5, 0.95, 1e-3) == pytest.approx(1e-3)
    problem = make("lightdark")
    stack = registry.make("cpomcpow", problem, queries=300, dt=1.0)
    planner = stack.ig
    assert isinstance(planner, TreePlanner) and stack.ig_period == 1.0 and stack.filter is None
    planner.reset(problem, np.random.default_rng(0))

    class B:                                   # a belief localised inside the goal
        X = np.full((100, 1), 0.2)

    d = planner.act(B, np.zeros(1), 0.0)
    assert d.mode == "stop" and d.u.tolist() == [0.0]
    assert planner.tau == pytest.approx(0.5 / 0.95 + 1e-3)
    assert planner.act(B, np.zeros(1), 1.0).mode == "stopped"


def test_paper_defaults_and_options():
    lightdark, antenna = make("lightdark"), make("antenna")
    s = registry.make("cpomcpow", lightdark)
    cfg = s.ig.config
    assert (cfg.queries, cfg.depth, cfg.ucb_c, cfg.k_obs, cfg.dual_step, cfg.leaf) == \
        (10_000, 10, 90.0, 5.0, 0.5, "true-cost")
    assert s.ig_period == 0.1 and s.ig.model.budget == 0.5 and s.ig.model.gamma == 0.95
    s = registry.make("cpft-dpw", antenna, dt=0.1)
    assert (s.ig.config.queries, s.ig.config.depth, s.ig.config.n_belief, s.ig.config.leaf) == \
        (1_000, 20, 10, "random")
    assert s.ig.model.budget == 0.0 and s.ig.model.n_actions == 9
    with pytest.raises(InvalidParameterError):
        registry.make("cpomcpow", lightdark, n_belief=3)
    with pytest.raises(InvalidParameterError):
        registry.make("cpomcpow", lightdark, dt=0.05)


def test_time_limit_stops_early():
    X = make("lightdark").sample_initial(1000, np.random.default_rng(0))
    model = generative_model(make("lightdark"), 0.1)
    info = plan_cpomcpow(model, X, np.random.default_rng(0),
                         SearchConfig(queries=200_000, time_limit=0.02))
    assert 0 < info.queries < 200_000 and info.elapsed < 1.0


@pytest.mark.parametrize("name", ["cpomcpow", "cpft-dpw"])
def test_same_seed_same_actions(name):
    problem = make("lightdark")
    opts = {"queries": 300, "dt": 1.0}
    a = simulate(problem, name, seed=11, controller_options=opts)
    b = simulate(problem, name, seed=11, controller_options=opts)
    assert np.array_equal(a.u, b.u) and np.array_equal(a.x_fine, b.x_fine)
    model = generative_model(problem, 0.1)
    X = problem.sample_initial(1000, np.random.default_rng(3))
    p1 = PLANNERS[name](model, X, np.random.default_rng(4), SearchConfig(queries=500))
    p2 = PLANNERS[name](model, X, np.random.default_rng(4), SearchConfig(queries=500))
    assert p1.action == p2.action and np.array_equal(p1.Q, p2.Q) and p1.lam == p2.lam


@pytest.mark.parametrize("name", ["cpomcpow", "cpft-dpw"])
def test_evaluate_smoke(name):
    res = evaluate("lightdark", name, episodes=2, options={"queries": 200})
    assert res.episodes == 2 and 0.0 <= res.success <= 1.0
    assert res.options["queries"] == 200
