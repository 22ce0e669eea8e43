"""Mutation-killing tests for sim.py (docs/mutation.md).

The loop in `simulate` owns three clocks (fine step, IG period, measurement period), the
scoring and the bookkeeping of the safety filter.  Each test here uses a configuration in which a
plausible one-line bug changes the result: the IG and measurement periods differ (and differ
from dt), the episode does enter the avoid set and comes back to the goal, the filter does change
the input and does report infeasible steps, and inputs are out of bounds so that clipping matters.
"""
import json
import math

import numpy as np
import pytest

import beliefcert as bc
from beliefcert.control.types import ControlStack, Decision, SafeAction
from beliefcert.errors import InvalidParameterError
from beliefcert.sim import episode_streams


class _Clock:
    """IG layer recording its call times; u follows a schedule of (t_end, u) pairs."""

    def __init__(self, schedule=((math.inf, 0.0),), value=math.nan, mode="clock"):
        self.calls, self.schedule, self.value, self.mode = [], schedule, value, mode
        self.resets = 0

    def reset(self, problem, rng):
        assert problem is not None and isinstance(rng, np.random.Generator)
        self.resets += 1
        self.calls.clear()

    def act(self, belief, u_ref, t):
        self.calls.append(round(t, 9))
        for t_end, u in self.schedule:
            if t < t_end - 1e-9:
                return Decision(np.atleast_1d(np.asarray(u if u is not None else u_ref, float)),
                                value=self.value, mode=self.mode)
        return Decision(np.asarray(u_ref, float), value=self.value, mode="ref-tail")


class _Filter:
    """Safety filter that halves the input, reports every third call infeasible and checks it
    receives a belief that tracks the history state xi (needed by the BCBF)."""

    def __init__(self):
        self.calls = 0
        self.reset_seen = False

    def reset(self, problem, rng):
        assert problem is not None and isinstance(rng, np.random.Generator)
        self.reset_seen = True

    def certify(self, belief, u_nominal):
        assert belief.track_history and np.isfinite(belief.xi).all()
        self.calls += 1
        infeasible = self.calls % 3 == 0
        return SafeAction(u=0.5 * np.asarray(u_nominal), status="infeasible" if infeasible else "optimal",
                          modified=not infeasible)


def test_ig_and_measurement_clocks_are_independent():
    p = bc.make("lightdark", horizon=1.2, meas_period=0.3, ig_period=0.2)
    clock = _Clock(((math.inf, 0.0),))
    tr = bc.simulate(p, ControlStack("c", ig=clock, ig_period=0.1), seed=0, initial_state=np.array([-5.0]))
    # stack.ig_period (0.1) wins over the problem's (0.2); records at the measurement period
    assert clock.calls == pytest.approx(np.arange(12) * 0.1)
    assert tr.t == pytest.approx([0.0, 0.3, 0.6, 0.9, 1.2])
    assert tr.metrics.n_measurements == 4 and tr.metrics.terminated == "timeout"
    assert tr.metrics.duration == pytest.approx(1.2) and len(tr.t_fine) == 61
    assert tr.t_fine == pytest.approx(np.arange(61) * 0.02)
    # no stack period: the problem's ig_period (0.2) is used
    clock2 = _Clock(((math.inf, 0.0),))
    bc.simulate(p, ControlStack("c", ig=clock2), seed=0, initial_state=np.array([-5.0]))
    assert clock2.calls == pytest.approx(np.arange(6) * 0.2) and clock2.resets == 1


def test_no_information_layer_applies_the_reference_of_the_mean():
    p = bc.make("lightdark", horizon=0.4)
    X0 = np.full((200, 1), -4.0)
    tr = bc.simulate(p, ControlStack("plain"), seed=0, initial_state=np.array([-4.0]), initial_particles=X0)
    assert tr.u[1, 0] == pytest.approx(4.0, abs=0.05)          # u_ref = -gain * mean
    assert tr.mode == ["ref"] * len(tr.t)


def test_an_episode_that_enters_the_avoid_set_is_scored_unsafe_even_when_it_ends_in_the_goal():
    p = bc.make("lightdark", horizon=5.0)
    X0 = np.full((200, 1), 9.5) + np.random.default_rng(0).normal(0, 0.01, (200, 1))
    # +10 m/s for 0.2 s (into x >= 10), then the reference brings it back to the goal
    clock = _Clock(((0.2, 10.0), (math.inf, None)))
    tr = bc.simulate(p, ControlStack("c", ig=clock, ig_period=0.2), seed=1,
                     initial_state=np.array([9.5]), initial_particles=X0)
    m = tr.metrics
    assert tr.x_fine[:, 0].max() >= p.light              # it was unsafe at some fine step
    assert m.reached and not m.avoided and not m.success
    assert not m.entered_goal                            # the avoid set came first ...
    assert m.t_goal is not None and m.t_goal > 0.2       # ... the goal later
    assert m.t_goal == pytest.approx(int(np.argmax(np.abs(tr.x_fine[:, 0]) < 1.0)) * p.dt)
    assert tr.mode[1] == "clock" and tr.mode[-1] == "clock"


def test_an_episode_that_starts_unsafe_is_not_avoided():
    p = bc.make("lightdark", horizon=0.4)
    clock = _Clock(((math.inf, -10.0),))
    tr = bc.simulate(p, ControlStack("c", ig=clock), seed=0, initial_state=np.array([10.05]))
    assert tr.x_fine[-1, 0] < p.light                    # left the avoid set at once
    assert not tr.metrics.avoided and not tr.metrics.success


def test_safe_episode_reaching_the_goal_mid_run_terminates_on_the_belief_goal_set():
    p = bc.make("lightdark", horizon=6.0)
    X0 = np.full((300, 1), 2.0) + np.random.default_rng(0).normal(0, 0.01, (300, 1))
    tr = bc.simulate(p, "ref", seed=0, initial_state=np.array([2.0]), initial_particles=X0)
    m = tr.metrics
    assert m.terminated == "belief-goal" and 0.5 < m.duration < 6.0
    assert m.reached and m.avoided and m.success and m.entered_goal and m.t_goal <= m.duration
    k = round(m.duration / p.meas_period)
    assert m.duration == pytest.approx(k * p.meas_period) and m.n_measurements == k
    assert len(tr.x_fine) == round(m.duration / p.dt) + 1


def test_without_a_filter_the_input_is_clipped_to_the_box():
    p = bc.make("lightdark", horizon=0.4, process_noise=1e-6)
    for u_cmd, expect in ((50.0, 10.0), (-50.0, -10.0)):
        clock = _Clock(((math.inf, u_cmd),))
        tr = bc.simulate(p, ControlStack("c", ig=clock), seed=0, initial_state=np.array([0.0]))
        assert tr.u[1:, 0] == pytest.approx(expect)
        assert tr.x_fine[-1, 0] == pytest.approx(expect * 0.4, abs=1e-3)


def test_filter_output_is_applied_and_its_statuses_are_counted():
    p = bc.make("lightdark", horizon=0.6, process_noise=1e-6)
    flt = _Filter()
    clock = _Clock(((math.inf, 4.0),))
    tr = bc.simulate(p, ControlStack("c", ig=clock, filter=flt), seed=0, initial_state=np.array([-5.0]))
    steps = 30
    assert flt.calls == steps and flt.reset_seen
    assert tr.metrics.n_infeasible == steps // 3 == tr.filter_status["infeasible"]
    assert tr.metrics.n_filter_modified == steps - steps // 3 == tr.filter_status["optimal"]
    assert tr.u[1:, 0] == pytest.approx(2.0)               # the filter's (halved) input
    assert tr.x_fine[-1, 0] == pytest.approx(-5.0 + 2.0 * 0.6, abs=1e-3)
    assert tr.to_json()["filter_status"] == {"optimal": 20, "infeasible": 10}


def test_path_length_is_the_euclidean_polyline_in_the_localisation_coordinates():
    p = bc.make("antenna", horizon=1.0)
    tr = bc.simulate(p, "ref", seed=2)
    loc = list(p.loc_dims)
    d = np.diff(tr.true_state[:, loc], axis=0)
    assert tr.metrics.path_length == pytest.approx(np.linalg.norm(d, axis=1).sum())
    assert tr.metrics.path_length < np.abs(d).sum()        # not the L1 length
    assert tr.std == pytest.approx(np.array([s for s in tr.std]))
    assert tr.true_state.shape == tr.mean.shape == tr.std.shape == (len(tr.t), p.n)
    assert tr.std[0] == pytest.approx(np.std(p.sample_initial(p.n_particles, episode_streams(2)[2]), axis=0), rel=0.05)


def test_path_length_ignores_the_velocity_coordinates():
    p = bc.make("space", horizon=1.0)                      # n = 4, loc_dims = (0, 1)
    x0 = np.array([1.0, 1.0, 0.05, 0.02])
    tr = bc.simulate(p, "ref", seed=0, n_particles=200, initial_state=x0)
    pos = np.diff(tr.true_state[:, :2], axis=0)
    assert tr.metrics.path_length == pytest.approx(np.linalg.norm(pos, axis=1).sum())
    assert tr.metrics.path_length < np.linalg.norm(np.diff(tr.true_state, axis=0), axis=1).sum()


def test_particle_snapshots_are_subsampled_to_the_requested_count():
    p = bc.make("lightdark", horizon=0.4)
    X0 = np.linspace(-3.0, 3.0, 200)[:, None]
    tr = bc.simulate(p, "ref", seed=0, initial_particles=X0, record_particles=7)
    assert len(tr.particles) == len(tr.t) and all(s.shape == (7, 1) for s in tr.particles)
    assert tr.particles[0][:, 0] == pytest.approx(X0[::28][:7, 0])      # every 200 // 7 = 28th
    tr = bc.simulate(p, "ref", seed=0, initial_particles=X0[:100], record_particles=150)
    assert all(s.shape == (100, 1) for s in tr.particles)                # at most all of them
    assert bc.simulate(p, "ref", seed=0).particles == []


def test_json_has_the_documented_keys_and_maps_non_finite_values_to_null():
    p = bc.make("lightdark", horizon=0.4)
    X0 = np.linspace(-3.0, 3.0, 10)[:, None]      # 10 < 99 particles: R_eps = +inf (no guarantee)
    clock = _Clock(((math.inf, 1.0),), value=2.5)
    tr = bc.simulate(p, ControlStack("named", ig=clock), seed=4, initial_particles=X0)
    js = json.loads(json.dumps(tr.to_json()))
    # the first record is the initial belief, before any input
    assert tr.u[0] == pytest.approx([0.0]) and tr.u[1] == pytest.approx([1.0])
    assert tr.mean[0] == pytest.approx(X0.mean(axis=0)) and tr.std[0] == pytest.approx(X0.std(axis=0))
    assert 0.0 <= tr.metrics.wall_time < 60.0
    assert js["env"] == "lightdark" and js["controller"] == "named"
    assert js["R_eps"] == [None] * len(tr.t)
    assert js["W"][0] is None and js["W"][1:] == [2.5] * (len(tr.t) - 1)   # NaN before the first IG call
    assert js["mode"] == ["ref"] + ["clock"] * (len(tr.t) - 1)
    assert js["metrics"]["seed"] == 4 and js["metrics"]["terminated"] == "timeout"
    assert js["t"] == pytest.approx([0.0, 0.2, 0.4])
    for key in ("true_state", "mean", "std", "u"):
        assert np.asarray(js[key]).shape == getattr(tr, key).shape
    assert set(tr.metrics.to_dict()) >= {"seed", "reached", "avoided", "success", "path_length",
                                         "duration", "n_recoveries", "entered_goal", "t_goal"}
    # finite R_eps stays a number
    js2 = bc.simulate(p, "ref", seed=4).to_json()
    assert all(isinstance(r, float) for r in js2["R_eps"])


def test_initial_state_is_validated():
    p = bc.make("lightdark", horizon=0.2)
    for bad in (np.array([0.0, 1.0]), np.array([np.nan]), np.array([np.inf])):
        with pytest.raises(InvalidParameterError, match=r"initial state must be a finite \(1,\) array"):
            bc.simulate(p, "ref", initial_state=bad)


def test_episode_streams_are_four_distinct_reproducible_generators():
    a, b = episode_streams(7), episode_streams(7)
    assert len(a) == 4
    draws = [g.random() for g in a]
    assert draws == [g.random() for g in b] and len(set(draws)) == 4
    assert episode_streams(8)[0].random() != episode_streams(7)[0].random()


def test_recovered_measurements_are_counted_in_the_metrics():
    p = bc.make("toy1d", horizon=0.1)
    X0 = np.full((500, 1), -0.8)                  # no particle near the sensor ...
    tr = bc.simulate(p, ControlStack("still", ig=_Clock(((math.inf, 0.0),))), seed=1,
                     initial_state=np.array([0.0]), initial_particles=X0)
    m = tr.metrics                                # ... which fires (seed 1: |x| <= 0.1 at t = 0.1)
    assert m.n_measurements == 1 and m.n_recoveries == 1


def test_defaults_and_errors_that_name_the_period():
    p = bc.make("lightdark", horizon=0.2)
    tr = bc.simulate(p)                                   # default controller "ref", seed 0
    assert tr.controller == "ref" and tr.metrics.seed == 0
    with pytest.raises(InvalidParameterError, match=r"^lightdark: meas_period \(0\.03\) must be a whole multiple of dt \(0\.02\)$"):
        bc.simulate(bc.make("lightdark", meas_period=0.03, horizon=0.2))    # refused by make now
    with pytest.raises(InvalidParameterError, match=r"^ig_period \(0\.05\) must be a whole multiple of dt \(0\.02\)$"):
        bc.simulate(p, ControlStack("c", ig=_Clock(), ig_period=0.05))
    # a state given as text (as a command line hands it over) is converted to numbers
    tr = bc.simulate(p, "ref", initial_state=["-0.5"])
    assert tr.x_fine[0, 0] == -0.5


def test_filter_gets_a_tracked_belief_from_given_particles_too():
    p = bc.make("lightdark", horizon=0.1)
    flt = _Filter()
    X0 = np.linspace(-6.0, -4.0, 200)[:, None]
    bc.simulate(p, ControlStack("c", ig=_Clock(((math.inf, 1.0),)), filter=flt), seed=0,
                initial_state=np.array([-5.0]), initial_particles=X0)
    assert flt.calls == 5 and flt.reset_seen

