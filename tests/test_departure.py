"""The horizon-aware departure rule of the BCLF controllers (`DepartureRule`, issue 10 item 7).

Eq. LyapControl ends information gathering at the first localisation.  With a finite
``departure_slack`` the IG layer holds the belief localised with the greedy BCLF input until
``t + tau(mean) + slack`` reaches the horizon (tau: the reference's noise-free travel time),
then hands over to Eq. LyapControl for good.
"""
import math

import numpy as np
import pytest

import beliefcert as bc
from beliefcert import spec
from beliefcert.control import lyapunov as ly
from beliefcert.control import registry
from beliefcert.errors import InvalidParameterError


class _B:
    """A belief as the rule sees it: its mean."""
    def __init__(self, mean):
        self.mean = np.asarray(mean, dtype=float)


def _rule(problem, **opts):
    stack = registry.make("ours", problem, **opts)
    rule = stack.ig.departure
    rule.reset(problem)
    return stack, rule


def test_travel_time_is_the_reference_drive_to_the_eps_ball():
    p = bc.make("antenna", ref_gain=3.0, departure_slack=1.0)
    _, rule = _rule(p)
    c = np.asarray(p.goal_center, dtype=float)
    assert rule.travel_time(c, 0.0, 5.0) == 0.0                     # already there
    # from 1.8 m west of the goal: at least the saturated drive 1.8 - (margin) at 1 m/s,
    # and the goal test is made at IG decisions (multiples of the IG period)
    start = c - np.array([1.8, 0.0])
    tau = rule.travel_time(start, 0.0, 9.0)
    assert (1.8 - (p.goal_radius - p.eps)) / p.speed <= tau <= 3.0
    assert tau / p.ig_period == pytest.approx(round(tau / p.ig_period))
    # a gain-1 reference (exponential approach from 1 m on) takes longer from the same start
    slow = bc.make("antenna", ref_gain=1.0, departure_slack=1.0)
    _, rule1 = _rule(slow)
    assert rule1.travel_time(start, 0.0, 9.0) > tau + 0.5
    # not within the budget: inf
    assert math.isinf(rule.travel_time(start, 0.0, tau - p.dt))
    assert rule.travel_time(start, 0.0, tau) == tau


def test_holding_latches_off_at_the_departure_time():
    p = bc.make("antenna", ref_gain=3.0, departure_slack=1.0)
    _, rule = _rule(p)
    m = np.array([0.0, 0.8])                                       # at the antenna
    tau = rule.travel_time(m, 0.0, 10.0)
    t_dep = p.horizon - tau - rule.slack
    assert rule.holding(_B(m), 0.0) and rule.holding(_B(m), t_dep - 0.25)
    assert not rule.holding(_B(m), t_dep + 0.05)
    assert not rule.holding(_B(m), 0.0)                                # never holds again
    rule.reset(p)
    assert rule.holding(_B(m), 0.0)                                    # a new episode holds


def test_the_reference_is_looked_up_at_call_time():
    """A reference swapped into the stack after it was built is the one whose travel time
    counts (here: one that never moves, so the goal is never reached and the robot departs)."""
    p = bc.make("antenna", ref_gain=3.0, departure_slack=1.0)
    stack, rule = _rule(p)
    m = np.array([0.0, 0.8])
    assert rule.holding(_B(m), 0.0)
    stack.reference = lambda problem, mean, t: np.zeros(problem.m)
    rule.reset(p)
    assert not rule.holding(_B(m), 0.0)


def test_off_by_default_and_inf_is_the_papers_rule():
    for name in ("lightdark", "bumper", "space"):
        p = bc.make(name)
        assert math.isinf(spec.departure_slack(p))
        assert not registry.make("ours", p).ig.departure.active
    p = bc.make("antenna")
    assert registry.make("ours", p, depart=math.inf).ig.departure.active is False
    assert registry.make("ours", p, depart=0.5).ig.departure.slack == 0.5


@pytest.mark.parametrize("bad", [-1.0, float("nan")])
def test_invalid_slack_is_refused(bad):
    p = bc.make("antenna")
    # the message names the whole range, inf included (the option and the field admit it)
    with pytest.raises(InvalidParameterError, match=r">= 0 or inf"):
        registry.make("ours", p, depart=bad)
    with pytest.raises(InvalidParameterError, match=r"departure_slack must be .* or inf"):
        bc.make("antenna", departure_slack=bad)
    with pytest.raises(InvalidParameterError, match="depart"):
        ly.DepartureRule(bad)


def _episode(slack, seed=11):
    p = bc.make("antenna", departure_slack=slack)
    return p, bc.simulate(p, "ours", seed=seed)


def test_an_antenna_episode_holds_then_departs_for_good():
    """With the rule the robot keeps gathering information after it has localised (mode
    "hold": the greedy BCLF input, also at localised beliefs), departs once, and from then on
    acts as Eq. LyapControl; without it (inf) no decision holds."""
    p, tr = _episode(1.0)
    modes = list(tr.mode)[1:]           # record 0 is the initial state, before any decision
    assert "hold" in modes
    last_hold = max(i for i, m in enumerate(modes) if m == "hold")
    first_other = modes.index(next(m for m in modes if m != "hold"))
    assert first_other > 0 and modes[:first_other] == ["hold"] * first_other
    assert "hold" not in modes[first_other:]                       # one-way
    R = np.asarray(tr.R_eps)
    assert (R[1:last_hold + 1] <= 0).any()                         # held while localised
    t_last = float(tr.t[last_hold + 1])
    assert t_last < p.horizon - p.departure_slack                  # departs with time to go
    _, tr_off = _episode(float("inf"))
    assert "hold" not in tr_off.mode
    # the two episodes are different controllers from the same start: their inputs differ
    assert not np.allclose(np.asarray(tr.u)[1:last_hold], np.asarray(tr_off.u)[1:last_hold])


def test_hold_input_is_the_greedy_bclf_input():
    p = bc.make("antenna", departure_slack=1.0)
    stack = registry.make("ours", p)
    rng = np.random.default_rng(0)
    from beliefcert.belief import ParticleBelief
    b = ParticleBelief.initial(p, rng)
    stack.ig.reset(p, np.random.default_rng(5))
    d = stack.ig.act(b, np.array([1.0, -1.0]), 0.0)
    assert d.mode == "hold"
    stack.ig.bclf.rng = np.random.default_rng(5)            # the same particle-subset views
    ev = stack.ig.bclf.evaluate(b)
    E = np.asarray(ev.expected_next)
    assert np.allclose(d.u, stack.ig.bclf.actions[int(np.argmin(E))])
    # ... which is not what Eq. LyapControl picks for this u_ref (the minimum-deviation input)
    stack_off = registry.make("ours", p, depart=float("inf"))
    stack_off.ig.reset(p, np.random.default_rng(5))
    assert not np.allclose(stack_off.ig.act(b, np.array([1.0, -1.0]), 0.0).u, d.u)


def test_episode_plot_shades_the_hold():
    """The episode figure marks the hold (so the departure time reads off the plot): one span
    per contiguous run of ``hold`` decisions, none for an episode without the rule."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from beliefcert.plots import _shade_hold

    fig, ax = plt.subplots()
    t = np.arange(8) * 0.2
    _shade_hold(ax, t, ["ref", "hold", "hold", "ig", "hold", "ref", "ref", "ref"])
    spans = ax.patches
    assert len(spans) == 2
    assert ax.get_legend_handles_labels()[1] == ["hold (departure rule)"]   # one legend entry
    x0, x1 = spans[0].get_x(), spans[0].get_x() + spans[0].get_width()
    assert (x0, x1) == pytest.approx((0.2, 0.6))
    fig2, ax2 = plt.subplots()
    _shade_hold(ax2, t, ["ref"] * 8)
    assert not ax2.patches
    plt.close(fig)
    plt.close(fig2)


def test_a_controller_built_by_hand_uses_the_library_reference():
    """A `BCLFController` made directly (no factory, so no stack reference bound) estimates the
    travel time with the library's reference law: the same as the factory's default stack."""
    p = bc.make("antenna", ref_gain=3.0, departure_slack=1.0)
    _, bound = _rule(p)
    rule = ly.DepartureRule(1.0)
    rule.reset(p)
    m = np.array([0.0, 0.8])
    assert rule.travel_time(m, 0.0, 9.0) == bound.travel_time(m, 0.0, 9.0) > 0


def test_infinite_options_and_overrides_are_recorded_as_text_and_resume(tmp_path):
    """``depart=inf`` / ``relocalize=inf`` / ``--set ig_hysteresis=inf`` are valid values: the
    result JSON is strict (no Infinity), a stream header with them can be written (it raised
    a ValueError before) and a second run resumes from it instead of recomputing."""
    import json

    opts, over = {"depart": float("inf"), "relocalize": float("inf")}, {"ig_hysteresis": float("inf")}
    path = tmp_path / "s.jsonl"
    res = bc.evaluate("antenna", "ours", episodes=2, seed=3, options=opts, env_overrides=over,
                      stream=path)

    def strict(text):
        return json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON {c}"))

    rec = strict(json.dumps(res.to_json()))
    assert rec["options"]["depart"] == "inf" and rec["env_overrides"]["ig_hysteresis"] == "inf"
    header = strict(path.read_text().splitlines()[0])
    assert header["config"]["options"]["relocalize"] == "inf"
    again = bc.evaluate("antenna", "ours", episodes=2, seed=3, options=opts, env_overrides=over,
                        stream=path)
    assert [e.path_length for e in again.per_episode] == [e.path_length for e in res.per_episode]
    assert len(path.read_text().splitlines()) == 3          # header + 2 episodes: nothing re-run
    # the text reads back as the value it stands for
    assert registry.build_options("ours", depart="inf").depart == float("inf")
