"""Property-based tests of the public API with random and hostile values (issue 12, item 7).

For every documented field of every registered problem, every option of every registered
controller and the belief verbs: a random or hostile value (NaN, +-inf, negative, zero, huge,
tiny, wrong type, wrong shape, strings) gives either a valid object / run with finite results
or a documented `BeliefCertError`, never another exception type and never NaN in a result.
The runs are kept small (horizon 0.4 s, 200 particles, bounded ``max_examples``).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from beliefcert import problems  # noqa: E402
from beliefcert.belief import ParticleBelief  # noqa: E402
from beliefcert.control import registry  # noqa: E402
from beliefcert.errors import BeliefCertError  # noqa: E402
from beliefcert.problem import parameter_table, with_overrides  # noqa: E402
from beliefcert.sim import simulate  # noqa: E402

SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True, database=None)

#: hand-picked hostile values (every one is tried on every field and option below)
HOSTILE = [math.nan, math.inf, -math.inf, -1.0, 0.0, -0.0, 1e-300, 1e300, -1e300, 2**70, 1.5, 7,
           True, None, "", "abc", "nan", "1e3", [1.0, 2.0], [[1.0]], np.array([math.nan]), {}, object()]

#: floats of every kind, ints, strings, small arrays
VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-5.0, max_value=5.0),
    st.integers(min_value=-10**20, max_value=10**20),
    st.text(max_size=6),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=3),
    st.sampled_from(HOSTILE),
)

ENV_FIELDS = [(env, f.name) for env in problems.names()
              for f in dataclasses.fields(problems.make(env))]
NUMERIC_OPTIONS = [(c, k) for c in registry.names() for k in registry.spec(c).options]


def _finite_problem(p) -> None:
    """Every real / array field of an accepted problem is finite (or a documented sentinel),
    and so are the arrays the algorithms read (sigma, G)."""
    table = parameter_table(p)
    for f in dataclasses.fields(p):
        v, spec = getattr(p, f.name), table.get(f.name)
        if isinstance(v, np.ndarray):
            assert v.dtype.kind == "f" and np.isfinite(v).all(), f.name
        elif isinstance(v, float):
            assert math.isfinite(v) or (spec is not None and (
                (spec.nan_ok and math.isnan(v)) or (spec.inf_ok and v == math.inf))), (f.name, v)
    for attr in ("sigma", "G"):
        a = getattr(p, attr)
        assert a is None or np.isfinite(a).all(), attr


def _try_make(env, key, value):
    """make(env, key=value) -> the problem, or None after a documented error."""
    try:
        p = problems.make(env, **{key: value})
    except BeliefCertError:
        return None
    _finite_problem(p)
    return p


def _short_run(p, controller="ref", **options):
    """A few closed-loop steps; every recorded number must be finite (R_eps may be +inf)."""
    if p.horizon != 0.4:
        try:
            p = with_overrides(p, horizon=0.4)
        except BeliefCertError:
            return
    if p.horizon / p.dt > 100:           # keep hostile tiny steps from making the run long
        return
    try:
        tr = simulate(p, controller, seed=0, n_particles=200, controller_options=options)
    except BeliefCertError:
        return
    for arr in (tr.true_state, tr.mean, tr.std, tr.u, tr.x_fine):
        assert np.isfinite(arr).all()
    assert not np.isnan(tr.R_eps).any()
    assert math.isfinite(tr.metrics.path_length)


# ----------------------------------------------------------------------------- problems
def test_every_field_of_every_problem_with_every_hostile_value():
    for env, key in ENV_FIELDS:
        for value in HOSTILE:
            _try_make(env, key, value)


@settings(max_examples=120, **SETTINGS)
@given(pair=st.sampled_from(ENV_FIELDS), value=VALUES)
def test_random_field_values_give_a_valid_problem_or_a_documented_error(pair, value):
    env, key = pair
    _try_make(env, key, value)


@settings(max_examples=25, **SETTINGS)
@given(pair=st.sampled_from([(e, k) for e, k in ENV_FIELDS if e in ("lightdark", "antenna", "toy1d", "bumper")]),
       scale=st.sampled_from([0.0, 0.1, 0.5, 0.9, 1.1, 2.0, 10.0, -1.0]))
def test_accepted_problems_run_with_finite_results(pair, scale):
    """Scaled defaults (inside and outside the documented ranges) either are refused or run."""
    env, key = pair
    cur = getattr(problems.make(env), key)
    if not isinstance(cur, (float, int)) or isinstance(cur, bool):
        return
    p = _try_make(env, key, type(cur)(cur * scale) if isinstance(cur, float) else int(cur * scale))
    if p is not None:
        _short_run(p)


# ----------------------------------------------------------------------------- controller options
def test_every_option_of_every_controller_with_every_hostile_value():
    for controller, key in NUMERIC_OPTIONS:
        for value in HOSTILE:
            try:
                opts = registry.resolve_options(controller, **{key: value})
            except BeliefCertError:
                continue
            v = opts[key]
            if isinstance(v, float):
                assert not math.isnan(v), (controller, key, value)


@settings(max_examples=60, **SETTINGS)
@given(pair=st.sampled_from(NUMERIC_OPTIONS), value=VALUES)
def test_random_option_values_resolve_or_raise_a_documented_error(pair, value):
    controller, key = pair
    try:
        opts = registry.resolve_options(controller, **{key: value})
    except BeliefCertError:
        return
    v = opts[key]
    assert not (isinstance(v, float) and math.isnan(v))


@settings(max_examples=25, **SETTINGS)
@given(key=st.sampled_from(sorted(registry.spec("ref+bcbf").options)),
       value=st.one_of(st.sampled_from(HOSTILE), st.floats(min_value=1e-6, max_value=0.999),
                       st.integers(min_value=1, max_value=1000)),
       env=st.sampled_from(["lightdark", "antenna"]))
def test_cheap_controller_runs_with_random_options(key, value, env):
    """ref+bcbf built through the registry and run for 0.4 s: finite results or a documented error."""
    p = problems.make(env, horizon=0.4)
    try:
        stack = registry.make("ref+bcbf", p, **{key: value})
    except BeliefCertError:
        return
    _short_run(p, stack)


@settings(max_examples=15, **SETTINGS)
@given(key=st.sampled_from(["ucb_c", "k_obs", "alpha_obs", "dual_step", "budget", "budget_eps", "gamma",
                            "cost", "leaf", "stop", "time_limit", "final_tol"]),
       value=st.one_of(st.sampled_from(HOSTILE), st.floats(min_value=0.0, max_value=0.99)))
def test_planner_options_build_a_stack_or_raise_a_documented_error(key, value):
    p = problems.make("lightdark", horizon=0.4)
    try:
        stack = registry.make("cpomcpow", p, **{key: value, "queries": 20, "depth": 3})
    except BeliefCertError:
        return
    assert stack.ig is not None and stack.ig_period > 0


# ----------------------------------------------------------------------------- belief verbs
SHAPED = st.one_of(
    st.sampled_from(HOSTILE),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=4),
    st.lists(st.floats(min_value=-3.0, max_value=3.0), min_size=1, max_size=4),
    st.floats(min_value=-3.0, max_value=3.0),
)


@settings(max_examples=80, **SETTINGS)
@given(env=st.sampled_from(["lightdark", "antenna", "bumper", "toy1d", "space"]),
       u=SHAPED, dt=st.one_of(st.none(), st.sampled_from(HOSTILE), st.floats(min_value=1e-4, max_value=0.1)),
       z=SHAPED)
def test_belief_verbs_finite_or_documented_error(env, u, dt, z):
    p = problems.make(env)
    b = ParticleBelief.initial(p, np.random.default_rng(0), 200)
    X0 = b.X.copy()
    try:
        b.propagate(u, dt)
    except BeliefCertError:
        assert np.array_equal(b.X, X0)             # a refused step moves nothing
    assert np.isfinite(b.X).all()
    X1 = b.X.copy()
    try:
        info = b.update(z)
    except BeliefCertError:
        assert np.array_equal(b.X, X1)
    else:
        assert not math.isnan(info.ess) and not math.isnan(info.log_evidence)
    assert np.isfinite(b.X).all()
    assert not math.isnan(b.uncertainty())
