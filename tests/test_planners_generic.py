"""MCTS on any problem (issue 9, item 4): the generic generative model, declared settings, and
the compiled Lightdark / Antenna kernels as fast paths that agree with the generic model.

`Pond` is defined only here (never registered): a 2-D robot in a box with a current (drift),
walls that stop it (``constrain``), a disc to avoid and a position sensor whose noise grows
away from a lamp.  It runs through both planners, alone and in a 2-worker evaluation.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

import beliefcert as bc
from beliefcert import InvalidParameterError, make, simulate
from beliefcert.closed_loop import hold_state
from beliefcert.control import registry
from beliefcert.planners import (PlannerSettings, SearchConfig, generative_model, plan_cpft_dpw,
                                 plan_cpomcpow, planner_settings)
from beliefcert.planners.generative import KIND_ANTENNA, KIND_GENERIC, KIND_LIGHTDARK
from beliefcert.errors import ProblemDefinitionError
from beliefcert.planners.check import check_planner_kernel, same_statistics
from beliefcert.planners.settings import PlannerKernel
from beliefcert.problem import check_problem
from beliefcert.problems.lightdark import Lightdark


@dataclass(frozen=True, eq=False)
class Pond:
    name: str = "pond"
    n: int = 2
    m: int = 2
    dt: float = 0.05
    meas_period: float = 0.1
    ig_period: float = 0.2
    horizon: float = 1.2
    n_particles: int = 200
    eps: float = 0.3
    delta_l: float = 0.1
    delta_a_bar: float = 0.05
    ref_gain: float = 1.0
    current: float = 0.3                   #: drift in +x [m/s]
    lamp: np.ndarray = field(default_factory=lambda: np.array([0.0, 1.0]))
    rock: np.ndarray = field(default_factory=lambda: np.array([1.0, -0.2]))
    rock_r: float = 0.3
    u_low: np.ndarray = field(default_factory=lambda: np.array([-1.0, -1.0]))
    u_high: np.ndarray = field(default_factory=lambda: np.array([1.0, 1.0]))
    sigma: np.ndarray = field(default_factory=lambda: np.array([[0.05, 0.0], [0.0, 0.03]]))
    G: np.ndarray = field(default_factory=lambda: np.eye(2))
    bounds: np.ndarray = field(default_factory=lambda: np.array([[-1.0, 2.0], [-1.0, 1.5]]))
    loc_dims: tuple = (0, 1)
    goal_center: np.ndarray = field(default_factory=lambda: np.array([1.6, 0.8]))
    ig_actions: np.ndarray = field(default_factory=lambda: np.array(
        [[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]))

    def drift(self, X):
        f = np.zeros_like(X)
        f[:, 0] = self.current
        return f

    def input_matrix(self, X):
        return np.broadcast_to(np.eye(2), (X.shape[0], 2, 2)).copy()

    def _std(self, X):
        return 0.05 + 0.3 * np.linalg.norm(X - self.lamp, axis=1)

    def measure(self, X, rng):
        return X + self._std(X)[:, None] * rng.standard_normal(X.shape)

    def log_likelihood(self, z, X):
        s = self._std(X)
        r = (z[None, :] - X) / s[:, None]
        return -0.5 * (r * r).sum(axis=1) - 2.0 * np.log(s)

    def barrier(self, X):
        d = X - self.rock
        return (d * d).sum(axis=1) - self.rock_r ** 2

    def barrier_grad(self, X):
        return 2.0 * (X - self.rock)

    def barrier_hess(self, X):
        return np.broadcast_to(2.0 * np.eye(2), (X.shape[0], 2, 2)).copy()

    def in_unsafe(self, X):
        return np.linalg.norm(X - self.rock, axis=1) < self.rock_r

    def goal_margin(self, X):
        return 0.25 - np.linalg.norm(X - self.goal_center, axis=1)

    def in_goal(self, X):
        return self.goal_margin(X) > 0

    def constrain(self, X):
        return np.clip(X, self.bounds[:, 0], self.bounds[:, 1])

    def sample_initial(self, N, rng):
        return np.column_stack([rng.uniform(-0.6, 0.0, N), rng.uniform(-0.3, 0.3, N)])

    def initial_state(self, rng):
        return self.sample_initial(1, rng)[0]


@dataclass(frozen=True, eq=False)
class SettledPond(Pond):
    """Pond with its own planner settings (declared by the problem, read by structure)."""

    def planner_settings(self):
        return PlannerSettings(actions=np.array([[0.0, 0.0], [1.0, 1.0], [-1.0, 0.0]]), stop=0,
                               gamma=0.9, budget=0.2, queries=77, depth=4, goal_terminal=True,
                               leaf={"cpomcpow": "random"})


TINY = {"queries": 20, "depth": 3, "dt": 0.2}


# ----------------------------------------------------------------------------- the generic model
def test_pond_is_a_valid_problem_and_gets_the_generic_model():
    check_problem(Pond())
    p = Pond()
    model = generative_model(p, 0.2)
    assert model.kind == KIND_GENERIC and model.generic
    assert np.array_equal(model.actions, p.ig_actions) and model.stop == -1   # the defaults
    d = PlannerSettings()
    assert (model.gamma, model.budget, model.dz) == (d.gamma, d.budget, 2)
    # a problem named like a shipped one is still what it is: no look-up by name
    assert generative_model(Pond(name="lightdark"), 0.2).kind == KIND_GENERIC
    with pytest.raises(InvalidParameterError, match="no compiled planner kernel"):
        generative_model(p, 0.2, kernel="compiled")


def test_generic_step_is_the_simulators_held_input_motion_and_the_declared_rewards():
    p = Pond()
    model = generative_model(p, 0.2)                  # 4 fine steps of 0.05 s
    X = p.sample_initial(500, np.random.default_rng(0)) + np.array([1.0, 0.0])
    for a in range(model.n_actions):
        tr = model.step(X, a, np.random.default_rng(a))
        rng = np.random.default_rng(a)
        Xn = hold_state(p, X, p.ig_actions[a], 4, rng)        # same draws, same order
        assert np.array_equal(tr.X, Xn)
        assert tr.z.shape == (500, 2)
        z = p.measure(Xn, rng)
        assert np.array_equal(tr.z, z)                        # then the sensor at s'
        assert np.array_equal(tr.reward, -1.0 - np.maximum(0.0, -p.goal_margin(Xn)))
        assert np.array_equal(tr.cost, p.in_unsafe(Xn).astype(float))
        assert not tr.terminal.any()
    assert tr.cost.any() and not tr.cost.all()               # the rock is in reach
    assert np.array_equal(model.log_likelihood(z[0], Xn), p.log_likelihood(z[0], Xn))
    # the noise-free prediction of the greedy leaf: the fine steps with zero noise
    mean = model.mean_next(X[:3], 1)
    expect = np.clip(X[:3] + 4 * 0.05 * np.array([1.3, 0.0]), p.bounds[:, 0], p.bounds[:, 1])
    assert np.allclose(mean, expect, atol=1e-12)
    # depth cost by default: -barrier inside the avoid set
    inside = np.array([[1.0, -0.2], [1.1, -0.2], [0.0, 0.0]])
    dm = generative_model(p, 0.2, cost="depth")
    assert np.allclose(dm.state_cost(inside), [0.09, 0.08, 0.0])


def test_declared_settings_drive_the_model_and_the_search():
    p = SettledPond()
    s = planner_settings(p)
    stack = registry.make("cpomcpow", p, dt=0.2)
    m, cfg = stack.ig.model, stack.ig.config
    assert np.array_equal(m.actions, s.actions) and m.stop == 0
    assert (m.gamma, m.budget, cfg.queries, cfg.depth, cfg.leaf) == (0.9, 0.2, 77, 4, "random")
    assert registry.make("cpft-dpw", p, dt=0.2).ig.config.leaf == "zero"   # undeclared: default
    plain = registry.make("cpomcpow", Pond(), dt=0.2).ig.config
    assert (plain.queries, plain.depth) == (PlannerSettings().queries, PlannerSettings().depth)
    # the stop action of the settings is terminal: +r_goal in S_g, r_fail elsewhere
    X = np.array([p.goal_center, [0.0, 0.0]])
    tr = m.step(X, 0, np.random.default_rng(0))
    assert tr.terminal.all() and tr.reward.tolist() == [100.0, -100.0]
    assert np.array_equal(tr.X, X)
    # goal_terminal: entering S_g ends the path with r_goal
    r, c, t = m.reward_cost(X[:1] - 0.01, 1, X[:1])
    assert t.tolist() == [True] and r.tolist() == [100.0]
    assert s.reward_bounds(p, True) == (-100.0, 100.0)
    assert s.reward_bounds(p, False) == (-1.0 - math.hypot(3.0, 2.5), 100.0)   # goal_terminal
    with pytest.raises(InvalidParameterError):
        PlannerSettings(gamma=1.0)
    with pytest.raises(InvalidParameterError):
        PlannerSettings(leaf={"cpomcpow": "greedy"})
    with pytest.raises(InvalidParameterError, match="stop index"):
        PlannerSettings(stop=9).action_table(p)
    with pytest.raises(InvalidParameterError, match="planner actions"):
        PlannerSettings(actions=np.zeros((3, 1))).action_table(p)


@pytest.mark.parametrize("name", ["cpomcpow", "cpft-dpw"])
def test_planners_run_on_a_problem_defined_only_here(name):
    a = simulate(Pond(), name, seed=4, controller_options=TINY)
    b = simulate(Pond(), name, seed=4, controller_options=TINY)
    assert a.metrics.duration > 0 and len(a.u) > 2
    assert np.array_equal(a.u, b.u) and np.array_equal(a.x_fine, b.x_fine)   # a seed fixes it
    moves = {tuple(u) for u in a.u[1:]}
    assert moves <= {tuple(r) for r in Pond().ig_actions}     # the actions it planned with
    c = simulate(Pond(), name, seed=5, controller_options=TINY)
    assert not np.array_equal(a.x_fine[:5], c.x_fine[:5])


def test_evaluate_a_planner_on_an_object_with_two_workers():
    kw = dict(episodes=2, seed=3, options=TINY)
    one = bc.evaluate(Pond(), "cpomcpow", workers=1, **kw)
    two = bc.evaluate(Pond(), "cpomcpow", workers=2, **kw)
    strip = [{k: v for k, v in e.to_dict().items() if k != "wall_time"} for e in one.per_episode]
    assert strip == [{k: v for k, v in e.to_dict().items() if k != "wall_time"}
                     for e in two.per_episode]
    assert one.env == "pond" and one.options["kernel"] == "auto"


@pytest.mark.parametrize("name", ["cpomcpow", "cpft-dpw"])
def test_generic_search_is_reproducible_and_finds_the_constrained_move(name):
    """From a belief just left of the rock with the goal straight ahead, a zero budget keeps the
    planner from driving right into the rock: the search sees the cost through the callbacks."""
    p = Pond(current=0.0)
    model = generative_model(p, 0.2)
    X = np.array([0.62, -0.2]) + 0.01 * np.random.default_rng(0).standard_normal((100, 2))
    plan = plan_cpomcpow if name == "cpomcpow" else plan_cpft_dpw
    cfg = SearchConfig(queries=300, depth=3, ucb_c=10.0)
    i1 = plan(model, X, np.random.default_rng(1), cfg)
    i2 = plan(model, X, np.random.default_rng(1), cfg)
    assert i1.action == i2.action and np.array_equal(i1.Q, i2.Q) and i1.lam == i2.lam
    assert i1.queries == 300 and i1.N.sum() == 300
    right = 1                                   # (1, 0): into the rock within 0.2 s
    assert i1.Qc[right] > 0.0 and i1.action != right


# ----------------------------------------------------------------------------- fast paths agree
STARTS = {
    "lightdark": np.array([[-3.0], [0.7], [9.99], [12.0], [0.999]]),
    "antenna": np.array([[0.0, 0.0], [0.96, 0.32], [1.75, 0.05], [1.2, 0.5], [1.62, 0.0]]),
}


@pytest.mark.parametrize("env", ["lightdark", "antenna"])
@pytest.mark.parametrize("dt", [0.1, 1.0])
def test_compiled_kernel_agrees_with_the_generic_model(env, dt):
    """Same declared parts, same deterministic parts (1e-9), same statistics of s', z, reward,
    cost and terminal from identical states (near the goal and the unsafe boundary included)."""
    p = make(env)
    assert generative_model(p, dt).kind == (KIND_LIGHTDARK if env == "lightdark" else KIND_ANTENNA)
    assert generative_model(p, dt, kernel="generic").kind == KIND_GENERIC
    check_planner_kernel(p, dt, starts=STARTS[env])
    # the statistics are not vacuous: the noise is there on both paths
    S = np.repeat(STARTS[env][:1], 4000, axis=0)
    for kernel in ("compiled", "generic"):
        X = generative_model(p, dt, kernel=kernel).step(S, 0, np.random.default_rng(0)).X
        assert np.allclose(X.std(axis=0), p.process_noise * math.sqrt(dt), rtol=0.1)


@dataclass(frozen=True, eq=False)
class NoisyKernelLightdark(Lightdark):
    """A kernel 20 % noisier than the problem's SDE (a wrong fast path)."""

    def planner_kernel(self):
        k = super().planner_kernel()
        return PlannerKernel(k.kind, 1.2 * k.noise, k.params)


@dataclass(frozen=True, eq=False)
class ShiftedKernelLightdark(Lightdark):
    """A kernel whose light (sensor and unsafe boundary) sits 1 m off."""

    def planner_kernel(self):
        k = super().planner_kernel()
        return PlannerKernel(k.kind, k.noise, (k.params[0] + 1.0,) + tuple(k.params[1:]))


def test_kernel_check_rejects_a_wrong_kernel():
    with pytest.raises(ProblemDefinitionError, match="s' statistics differ: variances"):
        check_planner_kernel(NoisyKernelLightdark())
    with pytest.raises(ProblemDefinitionError, match="disagrees with the generic model"):
        check_planner_kernel(ShiftedKernelLightdark())
    with pytest.raises(ProblemDefinitionError, match="declares no planner_kernel"):
        check_planner_kernel(Pond())
    assert same_statistics(np.zeros((10, 2)), np.zeros((10, 2))) is None
    assert "means" in same_statistics(np.zeros((10, 1)), np.ones((10, 1)))


def test_kernel_option_selects_the_path():
    ld = make("lightdark")
    assert registry.make("cpomcpow", ld).ig.model.kind == KIND_LIGHTDARK
    g = registry.make("cpomcpow", ld, kernel="generic").ig
    assert g.model.generic and g.config.queries == 10_000     # settings still the paper's
    with pytest.raises(InvalidParameterError):
        registry.make("cpft-dpw", Pond(), kernel="compiled")


def test_generic_lightdark_episode_runs_through_the_simulator():
    traj = simulate(make("lightdark", horizon=1.0), "cpomcpow", seed=2,
                    controller_options={"queries": 30, "dt": 1.0, "kernel": "generic"})
    assert traj.metrics.duration > 0 and "plan" in traj.mode


def test_the_examples_beacon_world_plans_with_both_planners():
    """examples/custom_problem.py's BeaconWorld, written without any planner declaration."""
    import sys
    from pathlib import Path

    examples = str(Path(__file__).resolve().parents[1] / "examples")
    sys.path.insert(0, examples)
    try:
        import custom_problem
    finally:
        sys.path.remove(examples)
    world = custom_problem.BeaconWorld(horizon=1.0)
    for name in ("cpomcpow", "cpft-dpw"):
        traj = simulate(world, name, seed=0, controller_options=TINY)
        assert traj.metrics.duration == pytest.approx(1.0) and "plan" in traj.mode
        assert {tuple(u) for u in traj.u[1:]} <= {tuple(r) for r in world.ig_actions}
