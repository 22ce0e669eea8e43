"""Mutation-killing tests for problem.py (docs/mutation.md).

`check_problem` is the conformance gate of every environment; each of its checks is reached
here by a problem that breaks exactly that one rule (a thin wrapper over a real environment
that overrides one attribute or function), and the error must name the rule.  The override
conversions, the parameter ranges at their boundaries and the Euler-Maruyama step (against
the formula, with the same normal draws) are pinned as well.
"""
import math

import numpy as np
import pytest

import beliefcert as bc
from beliefcert import problems
from beliefcert.errors import InvalidParameterError, ProblemDefinitionError
from beliefcert.problem import (check_problem, clip_input, em_step, input_effect, rate_steps,
                                validate_parameters, with_overrides)


class _Over:
    """A real problem with some attributes replaced (or removed, when the value is _GONE)."""

    def __init__(self, base, **over):
        # replacing a barrier function removes the fast paths derived from the original barrier
        # (the compiled geometry tree of the shipped problem), unless given: the wrapper is the
        # problem with the replaced functions, not a mix of the two barriers
        if {"barrier", "barrier_grad", "barrier_hess"} & set(over):
            for fast in ("barrier_all", "barrier_with_trace", "barrier_geometry"):
                over.setdefault(fast, _GONE)
        self.__dict__["_b"], self.__dict__["_o"] = base, over

    def __getattr__(self, key):
        o = self.__dict__["_o"]
        if key in o:
            if o[key] is _GONE:
                raise AttributeError(key)
            return o[key]
        return getattr(self.__dict__["_b"], key)


_GONE = object()
LD = problems.make("lightdark")
AN = problems.make("antenna")


def _nan_like(X):
    out = np.zeros(X.shape)
    out[0] = np.nan
    return out


CASES = [
    # (Python 3.11 has no Protocol.__protocol_attrs__, so the list of missing names is empty there)
    (LD, dict(barrier=_GONE), r"^lightdark: does not satisfy ReachAvoidProblem \(missing: barrier\)$"),
    (LD, dict(dt=-1.0), r"^lightdark: dt must be a finite number > 0, got -1\.0$"),
    (LD, dict(u_low=np.array([-1.0, -1.0])), r"u_low and u_high must have shape \(1,\), got \(2,\) and \(1,\)$"),
    (LD, dict(u_high=np.array([1.0, 1.0])), r"u_low and u_high must have shape \(1,\), got \(1,\) and \(2,\)$"),
    (LD, dict(bounds=np.array([-15.0, 15.0])), r"bounds must be \(n, 2\) = \(1, 2\) with lower < upper, got \[-15\.0, 15\.0\]$"),
    (LD, dict(sigma=np.array([0.1])), r"sigma must be \(n, q\), got \(1,\)$"),
    (LD, dict(sigma=np.zeros((2, 1))), r"sigma must be \(n, q\), got \(2, 1\)$"),
    (LD, dict(G=np.eye(2)), r"G must be \(n, m\) = \(1, 1\), got \(2, 2\)$"),
    (LD, dict(ig_actions=np.zeros(3)), r"ig_actions must have shape \(K, 1\) with K >= 1, got \(3,\)$"),
    (LD, dict(ig_actions=np.zeros((3, 2))), r"ig_actions must have shape \(K, 1\) with K >= 1, got \(3, 2\)$"),
    (LD, dict(ig_actions=np.array([[0.0], [10.5]])), r"ig_actions must lie inside the input box \[u_low, u_high\]$"),
    (LD, dict(ig_actions=np.array([[-10.5], [0.0]])), r"ig_actions must lie inside the input box \[u_low, u_high\]$"),
    (LD, dict(loc_dims=(1,)), r"loc_dims must be distinct coordinates in range\(1\), got \(1,\)$"),
    (LD, dict(goal_center=np.zeros(2)), r"goal_center must have shape \(1,\) \(one entry per loc_dim\), got \(2,\)$"),
    (LD, dict(sample_initial=lambda N, rng: np.random.default_rng().uniform(-1, 1, (N, 1))),
     r"sample_initial must return \(N, n\) and be reproducible from the generator$"),
    (LD, dict(sample_initial=lambda N, rng: np.zeros((N + 1, 1))), r"sample_initial must return \(N, n\)"),
    (LD, dict(sample_initial=lambda N, rng: np.full((N, 1), 15.5)), "sample_initial leaves the workspace bounds$"),
    (LD, dict(sample_initial=lambda N, rng: np.full((N, 1), -15.5)), "sample_initial leaves the workspace bounds$"),
    (LD, dict(initial_state=lambda rng: np.zeros(2)), r"initial_state must return a finite \(n,\) state$"),
    (LD, dict(initial_state=lambda rng: np.array([np.nan])), r"initial_state must return a finite \(n,\) state$"),
    (LD, dict(drift=_nan_like), r"drift must return finite \(N, n\)$"),
    (LD, dict(drift=lambda X: np.zeros((X.shape[0], 2))), r"drift must return finite \(N, n\)$"),
    (LD, dict(input_matrix=lambda X: np.ones((X.shape[0], 1))), r"input_matrix must return finite \(N, n, m\)$"),
    (LD, dict(input_matrix=lambda X: np.full((X.shape[0], 1, 1), np.inf)), r"input_matrix must return finite \(N, n, m\)$"),
    (LD, dict(input_matrix=lambda X: np.full((X.shape[0], 1, 1), 2.0)), "input_matrix disagrees with the constant G$"),
    (LD, dict(constrain=lambda X: X + 1.0), r"constrain must return \(N, n\) and be idempotent$"),
    (LD, dict(constrain=lambda X: X[:-1]), r"constrain must return \(N, n\) and be idempotent$"),
    (LD, dict(fused_step=lambda X, u, dt, Z: np.full(X.shape, np.nan)), "an Euler-Maruyama step produced non-finite states$"),
    (LD, dict(measure=lambda X, rng: X[:, 0]), r"measure must return finite \(N, dz\)$"),
    (LD, dict(measure=lambda X, rng: X[:-1]), r"measure must return finite \(N, dz\)$"),
    (LD, dict(measure=lambda X, rng: np.full((X.shape[0], 1), np.nan)), r"measure must return finite \(N, dz\)$"),
    (LD, dict(log_likelihood=lambda z, X: np.full(X.shape[0], np.nan)), r"log_likelihood must return \(N,\) without NaN$"),
    (LD, dict(log_likelihood=lambda z, X: np.zeros(X.shape[0] - 1)), r"log_likelihood must return \(N,\) without NaN$"),
    (LD, dict(log_likelihood=lambda z, X: np.full(X.shape[0], -np.inf)),
     "a measurement has zero likelihood at the state that produced it$"),
    (LD, dict(barrier=lambda X: np.zeros((X.shape[0], 1))), "barrier / barrier_grad / barrier_hess have wrong shapes$"),
    (LD, dict(barrier_grad=lambda X: np.zeros(X.shape[0])), "barrier / barrier_grad / barrier_hess have wrong shapes$"),
    (LD, dict(barrier_hess=lambda X: np.zeros((X.shape[0], 1))), "barrier / barrier_grad / barrier_hess have wrong shapes$"),
    (LD, dict(barrier_grad=lambda X: np.full(X.shape, np.inf)), "barrier functions must be finite on the workspace$"),
    (LD, dict(barrier_hess=lambda X: np.full((X.shape[0], 1, 1), np.nan)), "barrier functions must be finite on the workspace$"),
    (AN, dict(barrier_hess=lambda X: np.broadcast_to([[0.0, 1.0], [0.0, 0.0]], (X.shape[0], 2, 2)).copy()),
     "barrier_hess must be symmetric$"),
    (LD, dict(barrier_grad=lambda X: -2.0 * np.ones_like(X)),
     r"barrier_grad disagrees with finite differences on 100\.0% of states$"),
    (LD, dict(barrier_grad=lambda X: -1.01 * np.ones_like(X)), r"barrier_grad disagrees with finite differences on 100\.0% of states$"),
    (LD, dict(barrier_hess=lambda X: np.full((X.shape[0], 1, 1), 0.5)),
     r"barrier_hess disagrees with finite differences on 100\.0% of states$"),
    (LD, dict(in_unsafe=lambda X: (X[:, 0] >= 10.0).astype(int)), r"in_unsafe must return a \(N,\) bool array$"),
    (LD, dict(in_unsafe=lambda X: np.zeros(X.shape[0] + 1, bool)), r"in_unsafe must return a \(N,\) bool array$"),
    (LD, dict(in_unsafe=lambda X: X[:, 0] >= 9.0), r"the barrier under-approximates the avoid set \(h >= 0 at an unsafe state\)$"),
    (LD, dict(goal_margin=lambda X: np.zeros((X.shape[0], 1))), r"goal_margin must be \(N,\) and in_goal a bool array$"),
    (LD, dict(in_goal=lambda X: (np.abs(X[:, 0]) < 1.0).astype(float)), r"goal_margin must be \(N,\) and in_goal a bool array$"),
    (LD, dict(goal_margin=lambda X: 2.0 - np.abs(X[:, 0])), "goal_margin > 0 outside the goal set$"),
]


@pytest.mark.parametrize("base,over,message", CASES, ids=[f"{i:02d}" for i in range(len(CASES))])
def test_check_problem_names_the_broken_rule(base, over, message):
    if not message.startswith("^"):
        message = f"^{base.name}: " + message         # the whole message, from its start
    with pytest.raises(ProblemDefinitionError, match=message):
        check_problem(_Over(base, **over), n_samples=32)


def test_check_problem_accepts_the_unmodified_wrapper_and_a_state_dependent_g():
    check_problem(_Over(LD), n_samples=32)
    check_problem(_Over(AN, G=None), n_samples=32)       # g(x) from input_matrix


def test_validate_parameters_at_the_boundaries():
    ok = dict(meas_period=0.02, dt=0.02)                   # meas_period == dt is allowed
    validate_parameters(_Over(LD, **ok))
    validate_parameters(_Over(LD, meas_period=0.02 - 1e-12))   # ... within the 1e-12 tolerance
    validate_parameters(_Over(LD, n_particles=99, u_low=np.array([3.0]), u_high=np.array([3.0]),
                              ig_actions=np.array([[3.0]])))        # u_low == u_high is allowed
    with pytest.raises(InvalidParameterError, match=r"n_particles \(Lemma 1 with delta_l=0\.01, "
                       r"delta_a_bar=0\.01\) must be an integer in \[99, 100000000\], got 98$"):
        validate_parameters(_Over(LD, n_particles=98))     # Lemma 1: N >= (1 - d) / d = 99
    bad = [
        (dict(meas_period=0.02 - 2e-12), r"meas_period \(0\.01999999999\d*\) must be >= dt \(0\.02\)$"),
        (dict(meas_period=0.01), r"meas_period \(0\.01\) must be >= dt \(0\.02\)$"),
        (dict(horizon=math.inf), "horizon must be a finite number > 0, got inf$"),
        (dict(eps=0.0), "eps must be a finite number > 0, got 0.0$"),
        (dict(ig_period=math.nan), "ig_period must be a finite number > 0, got nan$"),
        (dict(delta_l=1.0), r"delta_l must be a finite number in \(0, 1\), got 1\.0$"),
        (dict(delta_a_bar=0.0), r"delta_a_bar must be a finite number in \(0, 1\), got 0\.0$"),
        (dict(n_particles=0), r"n_particles \(Lemma 1 .*\) must be an integer in \[99, 100000000\], got 0$"),
        (dict(u_low=np.array([1.0]), u_high=np.array([0.5])), r"u_low must be <= u_high, got \[1\.0\] and \[0\.5\]$"),
    ]
    for over, msg in bad:
        with pytest.raises(InvalidParameterError, match="^lightdark: " + msg):
            validate_parameters(_Over(LD, **over))


def test_rate_steps():
    assert rate_steps(0.2, 0.02, "p") == 10 and rate_steps(0.02, 0.02, "p") == 1
    assert rate_steps(1000.0, 0.5, "p") == 2000
    assert rate_steps(1000.0 + 5e-7, 0.1, "p") == 10000       # relative tolerance 1e-9 * period
    with pytest.raises(InvalidParameterError):
        rate_steps(1.0 + 1.5e-9, 0.5, "p")                     # ... but at least 1e-9 absolute
    for period in (0.01, 0.03):
        with pytest.raises(InvalidParameterError, match=r"^ig_period \(.*\) must be a whole multiple of dt \(0\.02\)$"):
            rate_steps(period, 0.02, "ig_period")
    with pytest.raises(InvalidParameterError, match=r"^ig_period \(0\.0\) and dt \(0\.02\) must be finite and > 0$"):
        rate_steps(0.0, 0.02, "ig_period")


def test_with_overrides_converts_to_the_field_type():
    assert with_overrides(LD) is LD
    p = with_overrides(LD, n_particles=300.0, horizon=3, goal_center=[[1.5]])
    assert type(p.n_particles) is int and p.n_particles == 300
    assert type(p.horizon) is float and p.horizon == 3.0
    assert p.goal_center.shape == (1,) and p.goal_center[0] == 1.5
    with pytest.raises(InvalidParameterError, match=r"^lightdark: n_particles must be an integer >= 1, got 2\.5$"):
        with_overrides(LD, n_particles=2.5)
    with pytest.raises(InvalidParameterError, match=r"^lightdark: horizon must be a finite number > 0, got 'x'$"):
        with_overrides(LD, horizon="x")
    with pytest.raises(InvalidParameterError, match=r"^lightdark: goal_center must have shape \(1,\), got \(2,\)$"):
        with_overrides(LD, goal_center=[1.0, 2.0])
    with pytest.raises(InvalidParameterError, match=r"lightdark: unknown parameter 'zz'; valid: .*delta_l, dt, eps"):
        with_overrides(LD, zz=1)
    with pytest.raises(InvalidParameterError, match="overrides need a dataclass problem"):
        with_overrides(_Over(LD), horizon=1.0)
    with pytest.raises(InvalidParameterError, match="horizon must be a finite number > 0"):
        with_overrides(LD, horizon=-1.0)                   # the copy is validated


def test_with_overrides_of_a_bool_field():
    from dataclasses import dataclass, replace

    @dataclass(frozen=True)
    class Flagged(type(LD)):
        flag: bool = False

    p = with_overrides(Flagged(), flag=1)
    assert p.flag is True and with_overrides(Flagged(), flag=0).flag is False


def test_euler_maruyama_step_follows_the_formula():
    X = np.array([[0.0, 1.0], [2.0, -1.0], [0.5, 0.5]])
    u = np.array([0.3, -0.2])
    dt = 0.04
    got = em_step(AN, X, u, dt, np.random.default_rng(5))
    Z = np.random.default_rng(5).standard_normal((3, AN.sigma.shape[1]))
    want = X + (AN.drift(X) + u @ AN.G.T) * dt + math.sqrt(dt) * Z @ AN.sigma.T
    assert got == pytest.approx(AN.constrain(want))
    state_dep = _Over(AN, G=None, input_matrix=lambda Y: np.broadcast_to(2.0 * np.eye(2), (Y.shape[0], 2, 2)))
    assert input_effect(state_dep, X, u) == pytest.approx(np.tile(2.0 * u, (3, 1)))
    assert input_effect(AN, X, u) == pytest.approx(np.tile(u, (3, 1)))


def test_clip_input():
    assert clip_input(LD, [25.0]).tolist() == [10.0]
    assert clip_input(LD, -25.0).tolist() == [-10.0]
    assert clip_input(LD, [3.0]).tolist() == [3.0]
    out = clip_input(AN, [[0.5, 30.0]])                  # any array of m numbers -> shape (m,)
    assert out.shape == (2,) and out.tolist() == [0.5, float(AN.u_high[1])]


def test_check_problem_names_an_object_without_a_name():
    with pytest.raises(ProblemDefinitionError, match=r"^<object object at 0x[0-9a-f]+>: does not satisfy"):
        check_problem(object())


def _grad_wrong_where(mask_fn, factor=2.0, record=None):
    def grad(X):
        if record is not None and not record:
            record.append(X.copy())
        g = -np.ones_like(X)
        g[mask_fn(X)] *= factor
        return g
    return grad


def test_check_problem_samples_the_whole_workspace():
    # a gradient wrong only on 12 < x < 15: inside the workspace, outside the initial sampler
    with pytest.raises(ProblemDefinitionError, match="barrier_grad disagrees"):
        check_problem(_Over(LD, barrier_grad=_grad_wrong_where(lambda X: X[:, 0] > 12.0)))
    # drift that is undefined outside the workspace is never evaluated there
    check_problem(_Over(LD, drift=lambda X: np.where(np.abs(X) <= 15.0, 0.0, np.nan)))


def test_gradient_error_percentage_is_reported():
    seen = []
    with pytest.raises(ProblemDefinitionError) as err:
        check_problem(_Over(LD, barrier_grad=_grad_wrong_where(lambda X: X[:, 0] > 0.3, record=seen)))
    frac = float(np.mean(seen[0][:, 0] > 0.3))
    assert 0.2 < frac < 0.8
    assert str(err.value) == f"lightdark: barrier_grad disagrees with finite differences on {100 * frac:.1f}% of states"


def test_hessian_error_percentage_is_reported():
    seen = []

    def hess(X):
        if not seen:
            seen.append(X.copy())
        return np.where(X[:, 0] > -2.0, 0.5, 0.0)[:, None, None]

    with pytest.raises(ProblemDefinitionError) as err:
        check_problem(_Over(LD, barrier_hess=hess))
    frac = float(np.mean(seen[0][:, 0] > -2.0))
    assert str(err.value) == f"lightdark: barrier_hess disagrees with finite differences on {100 * frac:.1f}% of states"


def test_gradient_and_hessian_tolerances():
    # |error| 1.5e-4 < 1e-4 (1 + |grad|) = 2e-4 passes, 2.5e-4 does not
    check_problem(_Over(LD, barrier_grad=lambda X: -(1 + 1.5e-4) * np.ones_like(X)))
    with pytest.raises(ProblemDefinitionError, match="barrier_grad disagrees"):
        check_problem(_Over(LD, barrier_grad=lambda X: -(1 + 2.5e-4) * np.ones_like(X)))
    # Hessian: |error| 1e-3 <= 1e-3 (1 + 1e-3) passes, 1.5e-3 > 1e-3 (1 + 1.5e-3) does not
    check_problem(_Over(LD, barrier_hess=lambda X: np.full((X.shape[0], 1, 1), 1e-3)))
    with pytest.raises(ProblemDefinitionError, match="barrier_hess disagrees"):
        check_problem(_Over(LD, barrier_hess=lambda X: np.full((X.shape[0], 1, 1), 1.5e-3)))
    # a few wrong states (well under 2 %) are tolerated as kinks
    check_problem(_Over(LD, barrier_grad=_grad_wrong_where(lambda X: X[:, 0] > 14.5)))


def _zero_likelihood_at_row(target):
    def ll(z, X):
        out = np.zeros(X.shape[0])
        out[target] = -np.inf
        return out
    return ll


def test_measurements_are_checked_at_every_sixteenth_state():
    # N = 512 states, every 32nd is checked: row 32 is one of them
    with pytest.raises(ProblemDefinitionError, match="zero likelihood"):
        check_problem(_Over(LD, log_likelihood=_zero_likelihood_at_row(32)))
    check_problem(_Over(LD, log_likelihood=_zero_likelihood_at_row(33)))     # not checked
    # N = 16 states: all of them are checked, including row 1
    with pytest.raises(ProblemDefinitionError, match="zero likelihood"):
        check_problem(_Over(LD, log_likelihood=_zero_likelihood_at_row(1)), n_samples=8)


def test_bounds_checks_are_inclusive_at_the_tolerance():
    lo, hi = np.array([-15.0]) - 1e-9, np.array([15.0]) + 1e-9
    edge = lambda N, rng: np.where(np.arange(N)[:, None] % 2 == 0, lo, hi)
    check_problem(_Over(LD, sample_initial=edge, ig_actions=np.array([[-10.0 - 1e-9], [10.0 + 1e-9]])))
    with pytest.raises(ProblemDefinitionError, match="leaves the workspace"):
        check_problem(_Over(LD, sample_initial=lambda N, rng: np.where(np.arange(N)[:, None] % 2 == 0, lo - 1e-9, 0.0)))


def test_unsafe_states_need_a_negative_barrier():
    # h = 0 (not < 0) on the avoid set x >= 9 is an under-approximation
    over = dict(in_unsafe=lambda X: X[:, 0] >= 9.0,
                barrier=lambda X: np.maximum(9.0 - X[:, 0], 0.0),
                barrier_grad=lambda X: np.where(X < 9.0, -1.0, 0.0))
    with pytest.raises(ProblemDefinitionError, match="under-approximates"):
        check_problem(_Over(LD, **over))


def test_the_test_input_is_the_middle_of_the_box():
    from beliefcert.problem import generic_step

    seen = []
    base = _Over(LD, u_low=np.array([0.0]), u_high=np.array([4.0]), ig_actions=np.array([[0.0], [4.0]]))

    def fused(X, u, dt, Z):                 # a faithful fast path that records its inputs
        seen.append(float(u[0]))
        return LD.constrain(generic_step(base, X, u, dt, Z))

    check_problem(_Over(base, fused_step=fused))
    assert seen[0] == 2.0                  # the Euler-Maruyama check steps at (0 + 4) / 2


def test_gradient_tolerance_is_relative_to_each_state():
    # h = -x^2/2: |grad| = |x| varies; a constant error 1.5e-4 exceeds 1e-4 (1 + |x|) for |x| < 0.5
    quad = dict(barrier=lambda X: -0.5 * X[:, 0] ** 2, barrier_hess=lambda X: -np.ones((X.shape[0], 1, 1)))
    check_problem(_Over(LD, barrier_grad=lambda X: -X, **quad))
    with pytest.raises(ProblemDefinitionError, match="barrier_grad disagrees"):
        check_problem(_Over(LD, barrier_grad=lambda X: -X + 1.5e-4, **quad))


def test_goal_margin_tolerance_outside_the_goal():
    # a margin of exactly 1e-9 outside the goal is rounding, not a wrong goal set
    check_problem(_Over(LD, goal_margin=lambda X: np.where(np.abs(X[:, 0]) < 1.0, 1.0 - np.abs(X[:, 0]), 1e-9)))
    with pytest.raises(ProblemDefinitionError, match="goal_margin > 0 outside"):
        check_problem(_Over(LD, goal_margin=lambda X: np.where(np.abs(X[:, 0]) < 1.0, 1.0 - np.abs(X[:, 0]), 2e-9)))


def _wrong_at_first_max(value_fn):
    """A function wrong only at the largest state of the first array it is called with."""
    first = []

    def fn(X):
        if not first:
            first.append(X[:, 0].max())
        out = value_fn(X)
        out[X[:, 0] == first[0]] += 1.0
        return out
    return fn


def test_kink_allowances_are_98_and_95_percent():
    # 2 * 25 = 50 states: one wrong gradient is exactly 98 % agreement, still accepted
    check_problem(_Over(LD, barrier_grad=_wrong_at_first_max(lambda X: -np.ones_like(X))), n_samples=25)
    # 2 * 10 = 20 states: one wrong Hessian is exactly 95 %, still accepted
    check_problem(_Over(LD, barrier_hess=_wrong_at_first_max(lambda X: np.zeros((X.shape[0], 1, 1)))),
                  n_samples=10)


def test_hessian_tolerance_is_relative_to_each_state():
    # h = -x^3/6: |hess| = |x| varies; a constant error 3e-3 exceeds 1e-3 (1 + |x|) for |x| < 2
    cubic = dict(barrier=lambda X: -X[:, 0] ** 3 / 6.0, barrier_grad=lambda X: -0.5 * X ** 2)
    check_problem(_Over(LD, barrier_hess=lambda X: -X[:, :, None], **cubic))
    with pytest.raises(ProblemDefinitionError, match="barrier_hess disagrees"):
        check_problem(_Over(LD, barrier_hess=lambda X: -X[:, :, None] + 3e-3, **cubic))


# ------------------------------------------------------------------ sampled mutation run
# (docs/mutation.md, "Sampled score": survivors of the seeded sample of all mutants)
SP = problems.make("space")


def test_check_problem_finds_a_fused_step_that_swaps_the_inputs():
    """The space platform's input box is the same on both axes, so its corners and centre all
    have u_0 = u_1: only the uniformly drawn input of the fast-path check can see a fused step
    that reads the inputs in the wrong order (`_check_fast_paths` 73: a scalar draw, i.e. an
    input on the diagonal, would pass it)."""
    def swapped(X, u, dt, Z):
        return SP.fused_step(X, np.ascontiguousarray(u[::-1]), dt, Z)

    check_problem(_Over(SP, fused_step=lambda X, u, dt, Z: SP.fused_step(X, u, dt, Z)), n_samples=32)
    with pytest.raises(ProblemDefinitionError,
                       match=r"^space: fused_step disagrees with the generic Euler-Maruyama step \+ "
                             r"constrain \(relative error .+ > .+ at x = \[.+\], u = \[.+\], dt = .+\)$"):
        check_problem(_Over(SP, fused_step=swapped), n_samples=32)


def test_check_problem_names_the_barrier_all_output_and_the_state_that_disagree():
    """A barrier_all whose h is off by 1e-6 relative: the message names "h" (not grad / hess)
    and the state (`_check_fast_paths` 159 renamed the output, 171 dropped the state)."""
    def h_off(X):
        h, g, H = SP.barrier_all(X)
        return h * (1 + 1e-6) + 1e-6, g, H

    num = r"-?[0-9.e+-]+"
    with pytest.raises(ProblemDefinitionError,
                       match=rf"^space: barrier_all's h disagrees with barrier / barrier_grad / "
                             rf"barrier_hess \(relative error {num} > {num} at x = "
                             rf"\[{num}, {num}, {num}, {num}\]\)$"):
        check_problem(_Over(SP, barrier_all=h_off, barrier_with_trace=_GONE), n_samples=32)


def test_a_fixed_field_takes_only_its_own_value():
    """`with_overrides` on a fixed field: the environment's value (in any spelling: a list for
    a tuple, "2" for 2) is a no-op, any other value is refused naming the field and both values
    (`_override_equal` 3 inverted the tuple comparison)."""
    assert with_overrides(AN, loc_dims=[0, 1]).loc_dims == (0, 1)
    assert with_overrides(AN, loc_dims=("0", "1"), n="2").n == 2
    with pytest.raises(InvalidParameterError,
                       match=r"^antenna: loc_dims is fixed by the environment at \(0, 1\) and cannot "
                             r"be overridden \(got \(1, 0\)\)$"):
        with_overrides(AN, loc_dims=(1, 0))
    with pytest.raises(InvalidParameterError, match=r"^antenna: loc_dims is fixed .* \(got 'xy'\)$"):
        with_overrides(AN, loc_dims="xy")
    with pytest.raises(InvalidParameterError,
                       match=r"^antenna: n is fixed by the environment at 2 and cannot be overridden "
                             r"\(got 3\)$"):
        with_overrides(AN, n=3)


def test_the_name_given_at_construction_is_checked_and_stripped():
    """The identity field (the name) is not overridable but a class may be built with one; it is
    checked like a text field (`clean_value` 51 let it through unchecked)."""
    from beliefcert.problems import Lightdark

    assert Lightdark(name=" my-ld.2 ").name == "my-ld.2"
    # (the message's label is the environment's name, here the refused one itself)
    with pytest.raises(InvalidParameterError,
                       match=r"^two words: name must be a name of letters, digits and _\.\+- \(at most "
                             r"64\), got 'two words'$"):
        Lightdark(name="two words")
    with pytest.raises(InvalidParameterError, match=r"^3: name must be .*, got 3$"):
        Lightdark(name=3)

