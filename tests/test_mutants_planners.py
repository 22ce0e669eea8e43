"""Mutation-killing tests for planners/ (docs/mutation.md, "Sampled score").

`check_planner_kernel` is the gate a compiled planner kernel must pass against the generic
model.  Each check is reached here by a compiled model that is wrong in exactly one part (a
proxy of the real compiled model with one method or attribute replaced), and the whole
message must name that part, the state and both values.
"""
import numpy as np
import pytest

from beliefcert.errors import ProblemDefinitionError
from beliefcert.planners import check as check_mod
from beliefcert.problems import make

NUM = r"-?[0-9.e+-]+"


class _Off:
    """A generative model with some attributes replaced."""

    def __init__(self, model, over):
        self._m, self._o = model, over

    def __getattr__(self, key):
        return self._o[key] if key in self._o else getattr(self._m, key)


def _patched(monkeypatch, make_over):
    orig = check_mod.generative_model

    def model(problem, dt=0.1, **kw):
        m = orig(problem, dt, **kw)
        return _Off(m, make_over(m)) if kw.get("kernel") == "compiled" and kw.get("cost") is None else m

    monkeypatch.setattr(check_mod, "generative_model", model)


def _one_off(f, delta):
    def g(*args):
        out = np.array(f(*args), dtype=float)
        out[3] += delta                                 # wrong at one state only
        return out
    return g


def _flip_one(f):
    def g(X):
        out = np.array(f(X))
        out[3] = ~out[3]
        return out
    return g


PREFIX = r"^lightdark: planner kernel \(dt=0\.1\): "


@pytest.mark.parametrize("over, message", [
    (lambda m: {"gamma": 0.5}, r"gamma differs: 0\.5 vs 0\.95$"),
    (lambda m: {"goal_distance": _one_off(m.goal_distance, 1e-3)},
     rf"goal distance disagrees with the generic model at state \[{NUM}\]: {NUM} vs {NUM}$"),
    (lambda m: {"in_goal": _flip_one(m.in_goal)},       # booleans: compared as numbers
     r"goal test disagrees with the generic model at state \[-?[0-9.e+-]+\]: (1\.0 vs 0\.0|0\.0 vs 1\.0)$"),
    (lambda m: {"log_likelihood": _one_off(m.log_likelihood, 1e-3)},
     rf"log-likelihood disagrees with the generic model at state \[{NUM}\]: {NUM} vs {NUM}$"),
], ids=["attribute", "goal-distance", "goal-test", "log-likelihood"])
def test_kernel_check_names_the_part_the_state_and_both_values(monkeypatch, over, message):
    _patched(monkeypatch, over)
    with pytest.raises(ProblemDefinitionError, match=PREFIX + message):
        check_mod.check_planner_kernel(make("lightdark"), n=500)


def test_the_unmodified_proxy_passes(monkeypatch):
    _patched(monkeypatch, lambda m: {})
    check_mod.check_planner_kernel(make("lightdark"), n=500)


@pytest.mark.parametrize("kw, message", [
    (dict(step_penalty=float("nan")), r"step_penalty must be a finite number, got nan"),
    (dict(r_fail="x"), r"r_fail must be a finite number, got 'x'"),
    (dict(gamma=1.0), r"gamma must be in \(0, 1\), got 1\.0"),
    (dict(budget=-0.5), r"budget must be >= 0, got -0\.5"),
    (dict(depth=0), r"queries and depth must be >= 1, got \(1000, 0\)"),
    (dict(n_particles=0), r"n_particles must be >= 1 or None, got 0"),
    (dict(leaf={"cpomcpow": "greedy"}),
     r"leaf must be a dict \{planner: leaf\} over \('cpomcpow', 'cpft-dpw'\) and \('zero', "
     r"'true-cost', 'heuristic', 'random'\), got \{'cpomcpow': 'greedy'\}"),
    (dict(leaf={"pomcp": "zero"}), r"leaf must be a dict \{planner: leaf\} over .+, got \{'pomcp': 'zero'\}"),
])
def test_planner_settings_refusals_name_the_field_rule_and_value(kw, message):
    from beliefcert.errors import InvalidParameterError
    from beliefcert.planners.settings import PlannerSettings

    with pytest.raises(InvalidParameterError, match=rf"^PlannerSettings: {message}$"):
        PlannerSettings(**kw)


def test_largest_step_reward_is_zero_unless_a_path_can_end_with_r_goal():
    """Without a stop action and without goal_terminal every step's reward is -step_penalty -
    w_dist dist <= 0, so R_max = 0 (`reward_bounds` 23 gave r_goal, a looser lambda_max)."""
    from beliefcert.planners.settings import PlannerSettings

    p = make("antenna")
    width = float(np.hypot(*(p.bounds[list(p.loc_dims), 1] - p.bounds[list(p.loc_dims), 0])))
    plain = PlannerSettings(step_penalty=2.0, w_dist=0.5)
    assert plain.reward_bounds(p, True) == (-2.0 - 0.5 * width, 0.0)
    stop = PlannerSettings(stop=0, step_penalty=2.0, w_dist=0.5)
    assert stop.reward_bounds(p, False) == (-2.0 - 0.5 * width, 0.0)      # stop not offered
    assert stop.reward_bounds(p, True) == (-100.0, 100.0)
    assert PlannerSettings(goal_terminal=True).reward_bounds(p, False)[1] == 100.0
