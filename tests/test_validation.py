"""Validation at the boundary (issue 12, item 3): one test per defect found by the probes.

Each test names the defect it pins; every one of them failed on the main branch before the
fix (raw TypeError / IndexError / ValueError, a NaN input box, a silently dropped override,
a silently truncated measurement, ``missing: []``, a filter that could never certify).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re

import numpy as np
import pytest

import beliefcert as bc
from beliefcert import problems
from beliefcert.belief import ParticleBelief, measurement_dim
from beliefcert.cli import main
from beliefcert.control import registry
from beliefcert.control.barrier import BeliefCBF, make_ref_bcbf
from beliefcert.control.lyapunov import make_ours, make_ref_bclf, make_sc
from beliefcert.errors import InvalidParameterError, ProblemDefinitionError
from beliefcert.problem import Param, check_problem, parameter_table, protocol_members
from beliefcert.problems import Antenna, Bumper, Lightdark, SpacePlatform, Toy1D

NAN, INF = math.nan, math.inf

#: every field __post_init__ derives, with the primary fields the refusal must name
DERIVED = {
    "lightdark": {"u_low": "u_max", "u_high": "u_max", "ig_actions": "u_max"},
    "antenna": {"u_low": "speed", "u_high": "speed", "ig_actions": "speed",
                "goal_center": "goal_x / goal_y"},
    "bumper": {"u_low": "speed", "u_high": "speed", "ig_actions": "speed",
               "bounds": "width / height", "goal_center": "goal_x / goal_y"},
    "toy1d": {"u_low": "speed", "u_high": "speed", "ig_actions": "speed",
              "goal_center": "goal_lo / goal_hi"},
    "space": {"u_low": "a_max", "u_high": "a_max", "ig_actions": "a_max",
              "bounds": "width / height", "goal_center": "scenario"},
}
DERIVED["space-goal"] = DERIVED["space"]


# ----------------------------------------------------------------------------- problems
def test_nan_and_inf_overrides_are_refused_naming_env_field_value_and_range():
    # defect: make("antenna", speed=nan) gave a NaN input box
    with pytest.raises(InvalidParameterError, match=r"^antenna: speed must be a finite number > 0, got nan$"):
        problems.make("antenna", speed=NAN)
    with pytest.raises(InvalidParameterError, match=r"lightdark: light must be a finite number, got inf"):
        problems.make("lightdark", light=INF)
    with pytest.raises(InvalidParameterError, match=r"bumper: p_false must be a finite number in \[0, 1\)"):
        problems.make("bumper", p_false=1.0)
    with pytest.raises(InvalidParameterError, match=r"space: mocap_noise .* > 0, got 0"):
        problems.make("space", mocap_noise=0)      # log(0) in the likelihood
    with pytest.raises(InvalidParameterError, match=r"toy1d: n_particles .* integer .*got 1.5"):
        problems.make("toy1d", n_particles=1.5)    # not silently truncated
    with pytest.raises(InvalidParameterError, match=r"lightdark: eps .*got 'abc'"):
        problems.make("lightdark", eps="abc")
    with pytest.raises(InvalidParameterError, match=r"antenna: smooth_k .*1e\+09"):
        problems.make("antenna", smooth_k=1e300)   # huge: k * a overflows to inf / inf = NaN


def test_direct_construction_is_checked_too():
    with pytest.raises(InvalidParameterError, match="antenna: speed"):
        Antenna(speed=NAN)
    with pytest.raises(InvalidParameterError, match="bumper: notch_x must be < width"):
        Bumper(width=3.0)
    with pytest.raises(InvalidParameterError, match="lightdark: n is fixed"):
        Lightdark(n=2)
    with pytest.raises(InvalidParameterError, match="space: scenario must be one of corridor, goal_avoid"):
        SpacePlatform(scenario="nope")
    with pytest.raises(InvalidParameterError, match="toy1d: goal_lo must be < goal_hi"):
        Toy1D(goal_lo=2.0, goal_hi=1.0)
    # strings from the CLI are converted (exact values); documented sentinels accepted
    assert Antenna(speed="0.5").u_high.tolist() == [0.5, 0.5]
    assert math.isnan(problems.make("toy1d", x0_true="nan").x0_true)
    assert problems.make("antenna", ig_hysteresis="inf").ig_hysteresis == INF


def test_cross_field_rules_fail_at_make_not_mid_episode():
    with pytest.raises(InvalidParameterError, match=r"lightdark: meas_period \(0.2\) must be a whole multiple of dt \(0.03\)"):
        problems.make("lightdark", dt=0.03)
    with pytest.raises(InvalidParameterError, match=r"n_particles .*\[99, .*got 10"):
        problems.make("lightdark", n_particles=10)      # Lemma 1: N >= (1 - 0.01) / 0.01
    with pytest.raises(InvalidParameterError, match="at most 10000000"):
        problems.make("lightdark", horizon=1e6, dt=1e-3, meas_period=1e-3, ig_period=1e-3)
    with pytest.raises(InvalidParameterError, match=r"\[init_low, init_high\] must be inside bounds"):
        problems.make("lightdark", init_high=20.0)
    with pytest.raises(InvalidParameterError, match="space: width must be >= 3.3"):
        problems.make("space", width=3.0)             # the goal box would lie outside the room
    with pytest.raises(InvalidParameterError, match=r"bclf_model must be a name"):
        problems.make("space", bclf_model="../../etc/passwd")   # it becomes a file name


def test_set_name_is_an_invalid_parameter_not_a_type_error(capsys):
    # defect: `--set name=foo` raised TypeError (make(name, **overrides) got name twice)
    with pytest.raises(InvalidParameterError, match="the name is the environment's identity"):
        problems.make("lightdark", name="foo")
    assert main(["simulate", "--env", "lightdark", "--set", "name=foo"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "identity" in err[0]


@pytest.mark.parametrize("env", sorted(DERIVED))
def test_derived_field_overrides_are_refused_naming_the_primary_field(env):
    # defect: make("lightdark", u_low=-5, u_high=5).u_low stayed [-10]: the override was dropped
    p = problems.make(env)
    table = parameter_table(p)
    assert {k for k, s in table.items() if s.kind == "derived"} == set(DERIVED[env])
    for key, primary in DERIVED[env].items():
        value = np.asarray(getattr(p, key)) * 0.5
        with pytest.raises(InvalidParameterError, match=f"{key} is derived from .*set {primary} instead"):
            problems.make(env, **{key: value})


def test_primary_fields_drive_the_derived_ones():
    ld = problems.make("lightdark", u_max=5.0)
    assert ld.u_low.tolist() == [-5.0] and ld.u_high.tolist() == [5.0]
    assert ld.ig_actions[:, 0].tolist() == np.linspace(-5, 5, 7).tolist()
    an = problems.make("antenna", goal_x=1.5, goal_y=-0.1, speed=0.5)
    assert an.goal_center.tolist() == [1.5, -0.1] and an.u_low.tolist() == [-0.5, -0.5]
    bu = problems.make("bumper", width=5.0, height=3.5)
    assert bu.bounds.tolist() == [[0.0, 5.0], [0.0, 3.5]]
    assert problems.make("space", scenario="goal_avoid").goal_center.tolist() == pytest.approx([2.8, 0.45])
    assert problems.make("toy1d", goal_lo=0.2, goal_hi=0.6).goal_center.tolist() == pytest.approx([0.4])
    # a non-derived array field is honoured (and shape-checked)
    assert problems.make("lightdark", goal_center=[0.5]).goal_center.tolist() == [0.5]
    with pytest.raises(InvalidParameterError, match=r"goal_center must have shape \(1,\)"):
        problems.make("lightdark", goal_center=[0.5, 1.0])


#: sha256 prefixes of every dataclass field of every registered problem (json, arrays as
#: lists; the recipe of `experiments.runner.fingerprint`), recorded before the validation
#: was added: the defaults must come out exactly as before (lightdark: since its fields
#: ig_hysteresis = 0.5 and then roughening = 0.25 were added, issue 10 item 7; it was
#: 1760c52529920594, then 692a0816528fdd36, and the shipped table cells were recomputed for
#: each new hash; antenna: since departure_slack = 0.5 and ref_gain = 3, issue 10 item 7, it
#: was 07c9f04311192685)
DEFAULT_HASHES = {
    "toy1d": "aeaea2245a4b3d22", "lightdark": "4d1d81026ef29d71", "antenna": "5424b699e5ca502c",
    "bumper": "4d79d1490d496c0e", "space": "08802537fdfac239", "space-goal": "028195a24e5b7d2e",
}


def test_default_problems_are_unchanged_by_the_declarations():
    for name in problems.names():
        p = problems.make(name)
        params = {f.name: getattr(p, f.name) for f in dataclasses.fields(p)}
        text = json.dumps(params, sort_keys=True,
                          default=lambda v: v.tolist() if isinstance(v, np.ndarray) else repr(v)).encode()
        assert hashlib.sha256(text).hexdigest()[:16] == DEFAULT_HASHES[name], name
        for f in dataclasses.fields(p):
            v = getattr(p, f.name)
            if isinstance(v, np.ndarray):
                assert v.dtype == np.float64 and not v.flags.writeable, (name, f.name)
            else:
                assert type(v) is type(f.default) or f.default is dataclasses.MISSING, (name, f.name)


def test_every_field_of_every_problem_declares_its_range():
    for name in problems.names():
        p = problems.make(name)
        table = parameter_table(p)
        assert set(table) == {f.name for f in dataclasses.fields(p)}, name
        for key, spec in table.items():
            assert isinstance(spec, Param) and spec.describe(), (name, key)


def test_check_problem_names_the_missing_members():
    # defect: the message read "missing: []" on Python 3.11 (no __protocol_attrs__)
    class Half:
        name, n, m = "half", 1, 1

        def drift(self, X):
            return X

    with pytest.raises(ProblemDefinitionError, match=r"missing: dt, meas_period, .*barrier_hess, .*initial_state\)"):
        check_problem(Half())
    members = protocol_members()
    assert {"name", "u_low", "sigma", "measure", "constrain", "sample_initial"} <= set(members)
    with pytest.raises(ProblemDefinitionError) as info:
        check_problem(Half())
    assert "drift" not in str(info.value) and "name," not in str(info.value)   # present ones not listed


# ----------------------------------------------------------------------------- controller options
@pytest.mark.parametrize("controller,key,value,rule", [
    ("ours", "eta", NAN, r"a finite number > 0"),
    ("ours", "c", 1.0, r"in \(0, 1\)"),
    ("ref+bclf", "conflict_time", -1.0, r">= 0"),
    ("sc", "act_particles", -3, r"integer >= 0"),
    ("ref+bcbf", "delta_a", INF, r"in \(0, 1\)"),
    ("ref+bcbf", "gamma", -1.0, r"in \(0, 1e\+12\]"),
    ("ref+bcbf", "horizon_intervals", 2.5, r"integer in \[1, "),
    ("cpomcpow", "queries", 0, r"integer in \[1, 1000000\]"),
    ("cpomcpow", "depth", 10**6, r"integer in \[1, 100\]"),
    ("cpomcpow", "dt", NAN, r"in \(0, 1e\+06\]"),
    ("cpft-dpw", "gamma", 1.0, r"in \(0, 1\)"),
    ("cpft-dpw", "time_limit", -INF, r">= 0"),
    ("cpft-dpw", "n_belief", 0, r"integer in \[1, 100000\]"),
    ("cpomcpow", "stop", 2, r"invalid value 2"),
    ("cpomcpow", "cost", 3, r"must be one of indicator, depth, got 3"),
])
def test_controller_options_are_range_checked(controller, key, value, rule):
    # defect: NaN / inf / out-of-range options were accepted (float("nan") passes float())
    with pytest.raises(InvalidParameterError, match=rf"option '{key}' of '{re.escape(controller)}'.*{rule}"):
        registry.resolve_options(controller, **{key: value})


def test_every_numeric_option_documents_and_enforces_its_range():
    for name in registry.names():
        for key, opt in registry.spec(name).options.items():
            assert opt.describe(), (name, key)
            if opt.type in (float, int):
                with pytest.raises(InvalidParameterError, match=key):
                    registry.resolve_options(name, **{key: NAN})
                assert opt.lo is not None, f"{name}.{key} has no documented lower bound"
    assert registry.resolve_options("ours", relocalize="inf")["relocalize"] == INF
    assert main(["list"]) == 0


def test_factories_called_from_python_check_their_keywords():
    p = problems.make("lightdark")
    with pytest.raises(InvalidParameterError, match="option 'eta' of 'ours'"):
        make_ours(p, eta=NAN)
    with pytest.raises(InvalidParameterError, match="option 'c' of 'ref\\+bclf'"):
        make_ref_bclf(p, c=2.0)
    with pytest.raises(InvalidParameterError, match="option 'relocalize' of 'sc'"):
        make_sc(p, relocalize=-1.0)
    with pytest.raises(InvalidParameterError, match="option 'gamma' of 'ref\\+bcbf'"):
        make_ref_bcbf(p, gamma=NAN)


# ----------------------------------------------------------------------------- belief verbs
def _belief(env="lightdark", N=200, seed=0):
    p = problems.make(env)
    return ParticleBelief.initial(p, np.random.default_rng(seed), N)


@pytest.mark.parametrize("dt", [NAN, INF, -1.0, 0.0, "x"])
def test_propagate_refuses_bad_time_steps_before_moving_a_particle(dt):
    # defects: dt = nan turned every particle into NaN; dt = -1 gave "math domain error"
    b = _belief()
    X, xi = b.X.copy(), b.xi.copy()
    with pytest.raises(InvalidParameterError, match="propagation step dt must be a finite number > 0"):
        b.propagate(np.array([1.0]), dt)
    assert np.array_equal(b.X, X) and np.array_equal(b.xi, xi)


def test_propagate_refuses_a_wrongly_shaped_input():
    b = _belief("antenna")
    for u in (np.zeros(3), np.zeros((2, 1)), np.zeros(1), "ab"):
        with pytest.raises(InvalidParameterError, match="input u must"):
            b.propagate(u)
    b1 = _belief("lightdark")
    b1.propagate(0.5)                    # a scalar is the (1,) input when m = 1
    with pytest.raises(InvalidParameterError, match=r"shape \(1,\)"):
        b1.propagate([0.5, 0.5])


def test_update_refuses_empty_and_wrongly_sized_measurements():
    # defects: update(z=[]) raised IndexError; z of shape (3,) on Lightdark silently used z[0]
    b = _belief()
    X = b.X.copy()
    with pytest.raises(InvalidParameterError, match=r"must hold 1 number\(s\) .*got 0"):
        b.update([])
    with pytest.raises(InvalidParameterError, match=r"must hold 1 number\(s\) .*got 3"):
        b.update(np.array([1.0, 2.0, 3.0]))
    with pytest.raises(InvalidParameterError, match="array of numbers"):
        b.update("z")
    assert np.array_equal(b.X, X) and b.n_updates == 0
    bs = _belief("space", N=200)
    assert measurement_dim(bs.problem) == 3
    with pytest.raises(InvalidParameterError, match=r"must hold 3 number\(s\)"):
        bs.update([1.0])


def test_measurement_dim_uses_no_random_stream_of_the_belief():
    p = problems.make("bumper")
    a, b = (ParticleBelief.initial(p, np.random.default_rng(7), 200) for _ in range(2))
    z = np.array([1.0])
    a.update(z)                          # the first update finds dz (a fresh problem object)
    b._dz = 1                            # as if dz were already known
    b.update(z)
    assert np.array_equal(a.X, b.X) and a.rng.random() == b.rng.random()


# ----------------------------------------------------------------------------- the BCBF
def test_bcbf_with_too_few_particles_for_its_risk_says_so():
    # defect: the README's BeliefCBF(problem, delta_a=0.05) on Antenna (1000 particles, 500
    # intervals of 0.02 s) needed ~9748 particles; every step was "infeasible" without a word
    p = problems.make("antenna")
    rng = np.random.default_rng(0)
    belief = ParticleBelief.initial(p, rng)
    f = BeliefCBF(p, delta_a=0.05)
    assert f.min_particles == 9748
    with pytest.raises(InvalidParameterError, match=r"needs N >= 9748 particles.*N = 1000.*delta_a >= 0\.39"):
        f.certify(belief, np.array([1.0, 0.0]))
    with pytest.raises(InvalidParameterError, match="needs N >= 9748"):
        f.preview(belief, p.ig_actions)
    # through the registry the same refusal ends simulate with exit 2 on the CLI
    assert main(["simulate", "--env", "antenna", "--controller", "ref+bcbf", "--opt", "delta_a=0.05",
                 "--opt", "horizon_intervals=500", "--set", "horizon=0.1"]) == 2


def test_readme_bcbf_example_certifies_its_steps():
    """The corrected README example (per-interval risk 0.01: N >= 99) certifies every step."""
    problem = bc.make("antenna")
    rng = np.random.default_rng(0)
    belief = bc.ParticleBelief.initial(problem, rng)
    safety = BeliefCBF(problem, delta_a_bar=0.01)
    x = problem.initial_state(rng)
    k_meas = round(problem.meas_period / problem.dt)
    statuses = []
    for k in range(40):
        action = safety.certify(belief, np.array([1.0, 0.0]))
        statuses.append(action.status)
        x = bc.em_step(problem, x[None], action.u, problem.dt, rng)[0]
        belief.propagate(action.u)
        if (k + 1) % k_meas == 0:
            belief.update(problem.measure(x[None], rng)[0])
    assert "infeasible" not in statuses and "optimal" in statuses
    assert not problem.in_unsafe(x[None])[0]


def test_valid_inputs_keep_their_results():
    """Closed loops with valid inputs are unchanged by the checks: the exact numbers below
    were recorded on the code before the validation was added."""
    # (roughening off: the numbers predate it; Lightdark declares it since issue 10 item 7)
    tr = bc.simulate(bc.make("lightdark", horizon=2.0, roughening=0.0), "ref", seed=3, n_particles=300)
    m = tr.metrics
    assert (m.n_measurements, m.reached, m.avoided) == (10, True, True)
    assert float(tr.R_eps[-1]) == 3.402057469189779 and float(tr.mean[-1][0]) == 0.6919199687027197
    # (ref_gain 1: the numbers predate Antenna's gain 3, issue 10 item 7)
    tr = bc.simulate(bc.make("antenna", horizon=1.0, ref_gain=1.0), "ref+bcbf", seed=5, n_particles=300)
    assert tr.metrics.n_measurements == 50 and tr.filter_status == {"optimal": 10, "inactive": 40}
    assert float(tr.R_eps[-1]) == 0.1974840874957444 and float(tr.mean[-1][0]) == 0.7701979631765709


@pytest.mark.parametrize("factory", ["cpomcpow", "cpft-dpw"])
def test_planner_factories_called_directly_check_their_options(factory):
    # defect: make_cpomcpow(problem, queries=nan) was built without a word (only the registry checked)
    from beliefcert.planners.cpft_dpw import make_cpft_dpw
    from beliefcert.planners.cpomcpow import make_cpomcpow

    make = {"cpomcpow": make_cpomcpow, "cpft-dpw": make_cpft_dpw}[factory]
    p = problems.make("lightdark")
    for bad, rule in ((dict(queries=float("nan")), r"integer in \[1, 1000000\]"),
                      (dict(depth=0), r"integer in \[1, 100\]"), (dict(ucb_c=-1.0), r">= 0")):
        with pytest.raises(InvalidParameterError, match=rf"option '{next(iter(bad))}' of '{factory}' must be an {rule}|option '{next(iter(bad))}' of '{factory}' must be a finite number {rule}"):
            make(p, **bad)
    assert make(p, queries=50, depth=4).options["queries"] == 50
