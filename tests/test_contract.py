"""The problem contract is complete and checked (issue 9, item 2).

`check_problem` rejects: a fast path that disagrees with the generic path, a barrier 10 % too
small, a missing reference gain, an ignored override; the shipped environments pass it.
"""
from dataclasses import dataclass, field

import numpy as np
import pytest

from beliefcert import problems
from beliefcert.errors import InvalidParameterError, ProblemDefinitionError
from beliefcert.problem import (FAST_PATHS, OPTIONAL_ATTRIBUTES, BarrierAll, BarrierWithTrace,
                                FusedStep, check_problem, em_step, generic_step, reference_law,
                                with_overrides)
from beliefcert.problems import Bumper


class _Wrap:
    """A problem that forwards everything to a shipped one (a user's wrapper)."""

    def __init__(self, inner):
        self._inner = inner

    def __getattr__(self, item):
        return getattr(self._inner, item)


# ------------------------------------------------------------------ (a) fast paths
class _GradOff(_Wrap):
    def barrier_all(self, X):
        h, g, H = self._inner.barrier_all(X)
        return h, g * (1 + 1e-6), H


class _TraceOff(_Wrap):
    def barrier_with_trace(self, X):
        h, g, T = self._inner.barrier_with_trace(X)
        return h, g, T * (1 + 1e-6)


class _NoWalls(_Wrap):
    """A fused step that forgets `constrain` (the inelastic walls)."""

    def fused_step(self, X, u, dt, Z):
        p = self._inner
        return X + (p.drift(X) + p.G @ u) * dt + Z @ (p.sigma.T * np.sqrt(dt))


class _DriftMatrixOff(_Wrap):
    """A linear-drift declaration that is not the drift (a transposed F)."""

    def drift_matrix(self):
        return self._inner.drift_matrix().T


class _HessOff(_Wrap):
    def barrier_all(self, X):
        h, g, H = self._inner.barrier_all(X)
        return h, g, H + 1e-6


class _MeasureBatchOff(_Wrap):
    """Batched measurements that draw the rows' normals from the wrong generators (row b from
    generator b + 1): each number is a valid measurement, but not the one its episode draws."""

    def measure_batch(self, X, rngs):
        return self._inner.measure_batch(X, rngs[1:] + rngs[:1])


class _LikelihoodBatchOff(_Wrap):
    """Batched log-likelihoods whose last belief is weighed with the first one's measurement."""

    def log_likelihood_batch(self, Z, X):
        Z = Z.copy()
        Z[-1] = Z[0]
        return self._inner.log_likelihood_batch(Z, X)


@pytest.mark.parametrize("wrapper, what", [
    (_MeasureBatchOff, "measure_batch disagrees with measure row by row"),
    (_LikelihoodBatchOff, "log_likelihood_batch disagrees with log_likelihood belief by belief"),
])
def test_check_rejects_a_batched_measurement_that_disagrees(wrapper, what):
    inner = problems.make("antenna")
    check_problem(_Wrap(inner), seed=2)              # the wrapper itself passes
    with pytest.raises(ProblemDefinitionError, match=what):
        check_problem(wrapper(inner), seed=2)


class _Truncated(_Wrap):
    """Antenna with its Gaussian range likelihood truncated at ``cut`` standard deviations (log
    -inf beyond), per belief and batched alike; a batched ``cut`` of its own moves only the
    infinities (a fast path that disagrees nowhere else)."""

    cut = batch_cut = 5.0

    def _truncate(self, ll, z, X, cut):
        r = np.hypot(X[..., 0] - self.antenna_x, X[..., 1] - self.antenna_y)
        return np.where(np.abs(z - r) > cut * (r + self.noise_floor), -np.inf, ll)

    def log_likelihood(self, z, X):
        return self._truncate(self._inner.log_likelihood(z, X), z[0], X, self.cut)

    def log_likelihood_batch(self, Z, X):
        return self._truncate(self._inner.log_likelihood_batch(Z, X), Z[:, :1], X, self.batch_cut)


class _TruncatedOff(_Truncated):
    batch_cut = 1.5


def test_equal_infinities_agree_and_misplaced_ones_do_not():
    p = _Truncated(problems.make("antenna"))
    X = np.random.default_rng(0).uniform(-1.5, 2.5, (500, 2))
    ll = p.log_likelihood(np.array([3.0]), X)
    assert np.isinf(ll).any() and np.isfinite(ll).any()          # both kinds of entries
    check_problem(p, seed=4)
    with pytest.raises(ProblemDefinitionError, match="log_likelihood_batch disagrees"):
        check_problem(_TruncatedOff(problems.make("antenna")), seed=4)


def test_agreement_counts_equal_infinities_and_scales_by_finite_entries():
    from beliefcert.problem import _agree

    inf = np.inf
    assert _agree([[-inf, 1.0]], [[-inf, 1.0]])[0]
    assert not _agree([[-inf, 2.0]], [[-inf, 1.0]])[0]     # the -inf hides no error
    assert not _agree([[0.0, 1.0]], [[-inf, 1.0]])[0]
    assert not _agree([[np.nan]], [[np.nan]])[0]           # NaN never agrees


def test_antenna_batched_measurement_is_the_per_row_numbers_bit_for_bit():
    """What the batched environment relies on for bit-identical transitions: Antenna's
    ``measure_batch`` and ``log_likelihood_batch`` give exactly the one-row / one-belief
    numbers and draw each generator as the one-row call does."""
    p = problems.make("antenna")
    rng = np.random.default_rng(5)
    B, N = 6, 333
    X = rng.uniform(-1.5, 2.5, (B, N, 2)) * np.array([1.0, 0.8])
    X[2, :100] = X[2, 0]                                 # copies, as after resampling
    x = rng.uniform(-1.5, 2.5, (B, 2))
    seeds = list(range(40, 40 + B))
    one, batch = [np.random.default_rng(s) for s in seeds], [np.random.default_rng(s) for s in seeds]
    Z = np.stack([p.measure(x[b:b + 1], one[b])[0] for b in range(B)])
    Zb = p.measure_batch(x, batch)
    assert Zb.shape == (B, 1) and Zb.tobytes() == Z.tobytes()
    assert all(a.random() == b.random() for a, b in zip(one, batch))    # streams in step
    ref = np.stack([p.log_likelihood(Z[b], X[b]) for b in range(B)])
    got = p.log_likelihood_batch(Z, X)
    assert got.dtype == np.float64 and got.tobytes() == ref.tobytes()


@pytest.mark.parametrize("wrapper, what", [
    (_GradOff, "barrier_all's grad"),
    (_HessOff, "barrier_all's hess"),
    (_TraceOff, r"barrier_with_trace's tr\(sigma sigma\^T hess\)"),
    (_NoWalls, "fused_step disagrees"),
    (_DriftMatrixOff, "drift_matrix.. disagrees with drift"),
])
def test_check_rejects_a_fast_path_that_disagrees(wrapper, what):
    with pytest.raises(ProblemDefinitionError, match=what):
        check_problem(wrapper(problems.make("space")))


def test_fast_paths_of_the_shipped_space_platform_are_checked_and_agree():
    p = problems.make("space")
    assert isinstance(p, FusedStep) and isinstance(p, BarrierAll) and isinstance(p, BarrierWithTrace)
    assert set(FAST_PATHS) == {"fused_step", "barrier_all", "barrier_with_trace", "barrier_geometry",
                               "drift_matrix", "measure_batch", "log_likelihood_batch"}
    rng = np.random.default_rng(1)
    X = p.sample_initial(64, rng)
    X[:8, 0] = 1e-3                      # next to the left wall, moving into it
    X[:8, 2] = -0.5
    Z = rng.standard_normal((64, 2))
    u = np.array([0.1, -0.1])
    fused = p.fused_step(X, u, p.dt, Z)
    generic = generic_step(p, X, u, p.dt, Z)
    assert np.abs(fused - generic).max() <= 1e-12
    assert np.all(fused[:8, 0] == 0.0) and np.all(fused[:8, 2] == 0.0)   # the walls acted
    check_problem(p, seed=3)


def test_em_step_is_generic_step_with_the_generators_normals():
    p = problems.make("bumper")
    X = p.sample_initial(50, np.random.default_rng(0))
    u = np.array([0.3, -0.2])
    a = em_step(p, X, u, p.dt, np.random.default_rng(7))
    b = generic_step(p, X, u, p.dt, np.random.default_rng(7).standard_normal((50, 2)))
    assert np.array_equal(a, b)


# ------------------------------------------------------------------ (b) barrier 10 % too small
class _SmallBarrier(_Wrap):
    """Bumper's avoid disc of radius 0.5 with the barrier of a disc of radius 0.45."""

    TRUE_R = 0.5

    def __init__(self):
        super().__init__(Bumper(obstacle_r=0.45))

    def in_unsafe(self, X):
        p = self._inner
        return np.hypot(X[:, 0] - p.obstacle_x, X[:, 1] - p.obstacle_y) < self.TRUE_R


def test_check_rejects_a_barrier_ten_percent_too_small_at_every_seed():
    """The boundary search finds the 0.05-wide shell at every seed (the random-state test alone
    missed it at 8 of 100 seeds): each of the 256 segments crossing the disc's boundary gets
    probe points at depths 0.4, 0.04, ..., inside the true disc, and any probe below 0.05
    cos(theta) lies in the gap; the 1280 uniform workspace states of the pool all miss the disc
    (6.5 % of the room) with probability 0.935^1280 < 1e-37.  Today's check caught it at 98 of
    these 100 seeds (random states only)."""
    p = _SmallBarrier()
    for seed in range(100):
        with pytest.raises(ProblemDefinitionError, match="under-approximates the avoid set"):
            check_problem(p, seed=seed)


def test_check_rejects_a_barrier_slightly_too_small_with_few_samples():
    """Even with 16 samples, a barrier 2 % too small is caught (dense boundary probing)."""
    class _Tight(_SmallBarrier):
        TRUE_R = 0.45 / 0.98

    for seed in range(20):
        with pytest.raises(ProblemDefinitionError, match="under-approximates"):
            check_problem(_Tight(), seed=seed, n_samples=16)


def test_an_exact_barrier_passes_the_boundary_probe():
    class _Exact(_SmallBarrier):
        TRUE_R = 0.45

    for seed in range(10):
        check_problem(_Exact(), seed=seed)


@pytest.mark.parametrize("name", problems.names())
def test_shipped_problems_pass_at_several_seeds(name):
    p = problems.make(name)
    for seed in (1, 2, 7):
        check_problem(p, seed=seed, n_samples=128)


# ------------------------------------------------------------------ (c) reference gains
class _Without(_Wrap):
    def __init__(self, inner, *hidden):
        super().__init__(inner)
        self._hidden = hidden

    def __getattr__(self, item):
        if item in self.__dict__.get("_hidden", ()):
            raise AttributeError(item)
        return getattr(self._inner, item)


@pytest.mark.parametrize("name, hidden, law", [
    ("lightdark", ("ref_gain",), "single-integrator reference law"),
    ("bumper", ("ref_gain",), "single-integrator reference law"),
    ("space", ("kp",), "double-integrator reference law"),
    ("space", ("kd",), "double-integrator reference law"),
])
def test_check_rejects_a_missing_reference_gain(name, hidden, law):
    with pytest.raises(ProblemDefinitionError) as info:
        check_problem(_Without(problems.make(name), *hidden))
    msg = str(info.value)
    assert f"missing the reference gain {hidden[0]}" in msg and law in msg


def test_check_names_every_missing_reference_gain():
    """Both gains of the double-integrator law missing: both named, in the law's order
    (`_check_reference` 29 joined them with another separator)."""
    with pytest.raises(ProblemDefinitionError,
                       match=r"^space: missing the reference gains kp, kd: the double-integrator "
                             r"reference law .*reads kp, kd, which this problem does not define$"):
        check_problem(_Without(problems.make("space"), "kp", "kd"))


def test_check_rejects_a_non_finite_reference_gain():
    class _NanGain(_Wrap):
        ref_gain = float("nan")

    with pytest.raises(ProblemDefinitionError, match="reference gain ref_gain must be a finite"):
        check_problem(_NanGain(problems.make("bumper")))


def test_reference_law_names_the_gains_by_structure():
    assert reference_law(problems.make("toy1d"))[1] == ("ref_gain",)
    assert reference_law(problems.make("space"))[1] == ("kp", "kd")

    class _Three(_Wrap):
        n = 3

    with pytest.raises(ProblemDefinitionError, match="n=3, m=2"):
        reference_law(_Three(problems.make("bumper")))


def test_check_rejects_invalid_optional_attributes():
    class _BadGamma(_Wrap):
        cbf_gamma = -1.0

    class _BadDz(_Wrap):
        dz = 3

    with pytest.raises(ProblemDefinitionError, match="cbf_gamma"):
        check_problem(_BadGamma(problems.make("antenna")))
    with pytest.raises(ProblemDefinitionError, match="dz = 3 disagrees with measure"):
        check_problem(_BadDz(problems.make("antenna")))
    assert set(OPTIONAL_ATTRIBUTES) == {"cbf_gamma", "ig_hysteresis", "departure_slack", "roughening",
                                        "bclf_model", "dz"}


# ------------------------------------------------------------------ (d) ignored overrides
@dataclass(frozen=True)
class _DropsULow(Bumper):
    """A user's subclass that makes u_low an __init__ argument again; Bumper's __post_init__
    recomputes it from speed, so an override would be silently dropped (the issue's bug)."""

    u_low: np.ndarray = field(default_factory=lambda: np.array([-1.0, -1.0]))


def test_check_rejects_an_ignored_override():
    with pytest.raises(ProblemDefinitionError, match="override of u_low is ignored"):
        check_problem(_DropsULow())


def test_with_overrides_refuses_an_ignored_override():
    with pytest.raises(InvalidParameterError, match="override u_low = .* is ignored"):
        with_overrides(_DropsULow(), u_low=[-0.5, -0.5])
    # an honoured override of the same problem still works
    assert with_overrides(_DropsULow(), speed=0.5).u_low.tolist() == [-0.5, -0.5]


def test_missing_members_are_named():
    class _Partial:
        name = "partial"
        n = m = 1

    with pytest.raises(ProblemDefinitionError, match=r"missing: dt, meas_period, .*initial_state\)"):
        check_problem(_Partial())
