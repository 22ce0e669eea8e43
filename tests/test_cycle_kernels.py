"""The compiled paths of the control cycle (issue 11) give the very numbers of the numpy
expressions they replace: compared bit for bit (``view(int)``), not to a tolerance, because
an episode must not change by a single rounding.  Each test names the one-line bug it catches.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from beliefcert import ParticleBelief, make, particle_stats, resampling
from beliefcert.conformal import localization_radius, localization_scores
from beliefcert.errors import NonFiniteError
from beliefcert.learning import network
from beliefcert.problems import space


def _bits(a):
    a = np.ascontiguousarray(a)
    return a.view(np.int64 if a.dtype.itemsize == 8 else np.int32)


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(_bits(a), _bits(b))


def _arrays(rng, count=60):
    """Random (N, n) arrays over many magnitudes, some on a coarse grid (ties, exact zeros)."""
    for t in range(count):
        N, n = int(rng.integers(1, 3000)), int(rng.integers(2, 7))
        X = rng.standard_normal((N, n)) * 10.0 ** rng.uniform(-4, 4, n) + rng.uniform(-50, 50, n)
        yield np.round(X, 1) if t % 3 == 0 else X


# ------------------------------------------------------------------ particle_stats
def test_column_mean_and_std_are_numpys_bit_for_bit():
    # catches: summing the rows in another order (pairwise, reversed), ddof = 1, a missing sqrt
    rng = np.random.default_rng(0)
    for X in _arrays(rng):
        assert _same(particle_stats.column_mean(X), X.mean(axis=0))
        assert _same(particle_stats.column_std(X), X.std(axis=0))


def test_column_stats_fall_back_to_numpy_where_the_kernel_would_differ():
    # one column (numpy sums it pairwise), column-major, float32: numpy's own result
    rng = np.random.default_rng(1)
    one = rng.standard_normal((5000, 1)) * 1e3 + 7.0
    fortran = np.asfortranarray(rng.standard_normal((5000, 3)) * 1e3)
    single = rng.standard_normal((500, 3)).astype(np.float32)
    for X in (one, fortran, single):
        assert _same(particle_stats.column_mean(X), X.mean(axis=0))
        assert _same(particle_stats.column_std(X), X.std(axis=0))


def test_localization_scores_are_the_numpy_scores():
    # catches: the mean taken by a sequential sum (numpy's column copy sums pairwise), a wrong
    # column, a missing sqrt
    rng = np.random.default_rng(2)
    for X in _arrays(rng):
        n = X.shape[1]
        for dims in ([0, 1], [n - 1, 0], list(range(min(n, 3)))):
            if len(dims) < 2:
                continue
            got = particle_stats.localization_scores(X, dims)
            assert got is not None and _same(got, localization_scores(X, dims))


def test_localization_scores_leave_masks_and_odd_dims_to_numpy():
    # catches: a boolean mask read as the column indices 0/1, more than 3 columns compiled
    X = np.random.default_rng(14).standard_normal((300, 4))
    assert particle_stats.localization_scores(X, [True, False, True, False]) is None
    assert particle_stats.localization_scores(X, [0, 1, 2, 3]) is None
    assert particle_stats.localization_scores(X, [0]) is None
    assert _same(particle_stats.localization_scores(X, (-1, 0)), localization_scores(X, (-1, 0)))


def test_localization_radius_still_refuses_non_finite_particles():
    # catches: the compiled path skipping the finiteness check
    X = np.random.default_rng(3).standard_normal((500, 4))
    X[7, 3] = np.nan                       # outside the localisation coordinates
    assert particle_stats.localization_scores(X, (0, 1)) is None
    with pytest.raises(NonFiniteError):
        localization_radius(X, 0.05, (0, 1))


def test_belief_summaries_equal_numpy():
    p = make("space")
    b = ParticleBelief.initial(p, np.random.default_rng(4), 2000)
    for _ in range(3):
        b.propagate(np.array([0.1, -0.05]))
    assert _same(b.mean, b.X.mean(axis=0)) and _same(b.std, b.X.std(axis=0))


# ------------------------------------------------------------------ space platform kernels
def _space_states(rng, N=40_000):
    yield np.column_stack([rng.uniform(-0.5, 4.0, N), rng.uniform(-0.5, 3.0, N),
                           rng.uniform(-0.6, 0.6, (N, 2))])
    X = np.round(np.column_stack([rng.uniform(0, 3.5, N), rng.uniform(0, 2.5, N),
                                  rng.uniform(-0.5, 0.5, (N, 2))]), 2)
    yield X                                   # on a grid: faces and blend edges hit exactly
    X = X.copy()
    X[:, 2:] = 0.0                            # at rest: h_p(p) = h_p(p + tau v), ties
    yield X


@pytest.mark.parametrize("scenario", ["corridor", "goal_avoid"])
def test_unrolled_space_barrier_equals_the_box_loop(scenario):
    # catches: a box corner swapped in the unrolled kernel, the look-ahead point built from
    # the wrong velocity, the smooth min taken over (now, now)
    p = make("space", scenario=scenario)
    boxes = space._BOXES[scenario]
    rng = np.random.default_rng(5)
    for X in _space_states(rng):
        ref = np.empty(X.shape[0])
        space._barrier_h_kernel(X, boxes, float(p.blend), float(p.lookahead), ref)
        assert _same(p.barrier(X), ref)


@pytest.mark.parametrize("nb", [1, 2, 3])
@pytest.mark.parametrize("N", [space.H_PARALLEL_MIN, 9999])
def test_space_barrier_on_threads_equals_the_serial_kernel(nb, N):
    # catches: a chunk bound that skips or repeats a row (N not a multiple of the threads),
    # the parallel driver picking another box body than the serial one
    boxes = np.vstack([space._BOXES["corridor"], [[0.5, 0.8, 0.5, 0.8]]])[:nb]
    X = next(_space_states(np.random.default_rng(9), N))
    got, ref = np.full(N, np.nan), np.full(N, np.nan)
    space._h_parallel(X, boxes, 0.1, 2.0, got, 3)
    space._h_serial(X, boxes, 0.1, 2.0, ref)
    assert _same(got, ref) and not np.isnan(got).any()


def test_space_barrier_with_more_boxes_uses_the_loop():
    boxes = np.vstack([space._BOXES["corridor"], [[0.5, 0.8, 0.5, 0.8]]])
    X = next(_space_states(np.random.default_rng(6), 2000))
    got, ref = np.empty(2000), np.empty(2000)
    space._barrier_h(X, boxes, 0.1, 2.0, got)
    space._barrier_h_kernel(X, boxes, 0.1, 2.0, ref)
    assert _same(got, ref)


def test_space_drift_is_velocity_then_zeros():
    # catches: the velocity copied into the wrong columns, the input rows left uninitialised
    p = make("space")
    X = next(_space_states(np.random.default_rng(7), 3000))
    X[0, 2] = -0.0
    ref = np.zeros_like(X)
    ref[:, 0:2] = X[:, 2:4]
    assert _same(p.drift(X), ref)
    X32 = X.astype(np.float32)                  # another dtype: the numpy path, same dtype out
    assert p.drift(X32).dtype == np.float32


# ------------------------------------------------------------------ resampling + belief update
def test_systematic_gather_is_systematic_then_take():
    # catches: a different uniform draw, an off-by-one in the scan, h gathered with a stale j
    rng = np.random.default_rng(8)
    for N in (1, 2, 17, 8000):
        w = rng.random(N) ** 4
        X, h = rng.standard_normal((N, 4)), rng.standard_normal(N)
        s = int(rng.integers(1 << 30))
        r1, r2 = np.random.default_rng(s), np.random.default_rng(s)
        idx = resampling.systematic(w, r1)
        Xg, hg, xig = resampling.systematic_gather(w, r2, X, h)
        assert _same(Xg, X[idx]) and _same(hg, h[idx]) and _same(xig, h[idx])
        assert xig is not hg                                  # xi is its own array
        assert r1.random() == r2.random()                     # same stream consumed


class _FixedDraw:
    """A generator stand-in whose one uniform draw is ``u``."""

    def __init__(self, u):
        self.u = u

    def random(self):
        return self.u


def _numpy_systematic(w, u0, M):
    """Systematic resampling written in numpy with the kernel's arithmetic: weights summed in
    index order (``cumsum``, not the pairwise ``sum``), pointers ``u0 * step`` advanced by
    repeated addition of ``step``, each the first particle whose cumulative weight reaches it
    (the last particle for a pointer past the total)."""
    cw = np.cumsum(np.asarray(w, dtype=float))
    step = cw[-1] / M
    pos = np.cumsum(np.r_[u0 * step, np.full(M - 1, step)])
    return np.minimum(np.searchsorted(cw, pos, side="left"), len(cw) - 1)


def _weight_cases(rng):
    yield rng.random(8000) ** 4                       # the particle filter's size
    yield rng.random(17)
    yield np.ones(1)                                  # one particle
    yield np.full(1000, 0.25)                         # equal weights: every particle once
    one = np.zeros(500)
    one[321] = 2.5
    yield one                                         # one particle carries all the weight
    first = np.zeros(64)
    first[0] = 1.0
    yield first
    last = np.zeros(64)
    last[-1] = 1e-300
    yield last                                        # all on the last, tiny total
    z = rng.random(300)
    z[rng.random(300) < 0.7] = 0.0
    yield z                                           # most weights zero


def test_both_systematic_resamplers_are_the_numpy_reference():
    # catches: a scan that drifts from the reference (a different comparison, step, offset or
    # order of summation) in either public function or in the batched environment's per-row
    # resampling, which all share one kernel
    from beliefcert.learning.vec_env import _resample_batch

    rng = np.random.default_rng(21)
    for w in _weight_cases(rng):
        N = len(w)
        X, h = rng.standard_normal((N, 3)), rng.standard_normal(N)
        s = int(rng.integers(1 << 30))
        u0 = np.random.default_rng(s).random()
        ref = _numpy_systematic(w, u0, N)
        idx = resampling.systematic(w, np.random.default_rng(s))
        assert idx.dtype == np.int64 and np.array_equal(idx, ref)
        Xg, hg, xig = resampling.systematic_gather(w, np.random.default_rng(s), X, h)
        assert _same(Xg, X[ref]) and _same(hg, h[ref]) and _same(xig, h[ref])
        for M in (1, 3, 2 * N + 1):                   # n draws other than len(weights)
            assert np.array_equal(resampling.systematic(w, np.random.default_rng(s), M),
                                  _numpy_systematic(w, u0, M))
        out = np.zeros((2, N, 3))
        _resample_batch(np.stack([X, X]), np.stack([w, w]), np.array([u0, u0]),
                        np.array([True, False]), out)
        assert _same(out[0], X[ref]) and not out[1].any()     # inactive rows untouched
    assert np.array_equal(resampling.systematic(np.full(1000, 0.25), np.random.default_rng(0)),
                          np.arange(1000))
    # pointers exactly on a cumulative weight (offset 0, dyadic weights: exact arithmetic)
    # stay on the particle whose interval they close, as searchsorted's "left" does
    w = np.full(64, 0.125)
    ref = _numpy_systematic(w, 0.0, 128)
    assert list(ref[:5]) == [0, 0, 0, 1, 1]
    assert np.array_equal(resampling.systematic(w, _FixedDraw(0.0), 128), ref)
    _, hg, _ = resampling.systematic_gather(w, _FixedDraw(0.0), np.eye(64), np.arange(64.0))
    assert list(hg) == [0.0] + list(np.arange(63.0))
    one = np.zeros(500)
    one[321] = 2.5
    assert set(resampling.systematic(one, np.random.default_rng(0))) == {321}


def test_belief_update_resamples_particles_and_history_together():
    # the gathered update against the index path, step by step on the space platform
    p = make("space")
    rng = np.random.default_rng(9)
    a = ParticleBelief.initial(p, np.random.default_rng(10), 3000)
    ref = a.copy(rng=np.random.default_rng(10))
    a.rng = np.random.default_rng(11)
    ref.rng = np.random.default_rng(11)
    x = p.initial_state(rng)
    for k in range(12):
        u = np.array([0.1, 0.05 * (-1) ** k])
        a.propagate(u)
        ref.propagate(u)
        if k % 3 == 2:
            z = p.measure(x[None], rng)[0]
            a.update(z)
            # the reference: indices, then np.take of X and h, xi = h (the former code path)
            ll = p.log_likelihood(z, ref.X)
            w = np.exp(ll - ll.max())
            idx = resampling.systematic(w, ref.rng)
            ref.X, ref._h = np.take(ref.X, idx, axis=0), np.take(ref._h, idx)
            ref.xi = ref._h.copy()
            ref.n_updates += 1
        assert _same(a.X, ref.X) and _same(a.xi, ref.xi) and _same(a._h, ref._h)
    a.xi[0] = -1.0                   # xi and h must not share memory after an update
    assert a._h[0] != -1.0


# ------------------------------------------------------------------ the BCLF's inference path
def test_normaliser_compiled_path_is_the_float32_numpy_expression():
    # catches: the affine map done in float64 then cast (different rounding), scale and shift
    # swapped
    rng = np.random.default_rng(12)
    for n in (1, 2, 4):
        bounds = np.sort(rng.uniform(-5, 5, (n, 2)), axis=1) + np.array([0.0, 0.5])
        nm = network.Normaliser(bounds)
        X = rng.standard_normal((4000, n)) * 10.0 ** rng.uniform(-3, 3)
        ref = np.asarray(X, dtype=np.float32) * nm.scale
        ref += nm.shift
        assert _same(nm(X), ref)


def test_particle_max_equals_torch_amax_and_keeps_autograd():
    # catches: a max over the wrong axis, NaN not propagated, the compiled path used under
    # autograd (no gradient would reach the encoder)
    g = torch.Generator().manual_seed(0)
    for N in (1, 2, 3, 4, 5, 8, 501):       # every remainder of the four-way scan
        x = torch.randn(3, N, 8, generator=g)
        x[1, N // 2, 5] = float("nan")
        x[2, N - 1, 0] = 1e30                 # the maximum in the tail
        with torch.inference_mode():
            got = network._particle_max(x)
        ref = x.amax(dim=-2)
        assert torch.equal(got.isnan(), ref.isnan())
        assert torch.equal(torch.nan_to_num(got), torch.nan_to_num(ref))
    net = network.SetQNet(4, 9)
    xs = torch.randn(1, 200, 4, generator=g)
    net(xs).sum().backward()
    assert net.encoder[0].weight.grad is not None and net.encoder[0].weight.grad.abs().sum() > 0


@pytest.mark.parametrize("env", ["space", "antenna", "lightdark"])
def test_shipped_bclf_q_values_unchanged_by_the_compiled_paths(env):
    # the forward pass with the compiled normaliser and max against the plain torch one
    from beliefcert.control import registry

    p = make(env)
    bclf = registry.make("ours", p).ig.bclf
    b = ParticleBelief.initial(p, np.random.default_rng(13))
    ref_x = np.asarray(b.X, dtype=np.float32) * bclf.normalise.scale
    ref_x += bclf.normalise.shift
    with torch.no_grad():
        e = torch.from_numpy(ref_x[None].copy())
        for layer in bclf.net.encoder:
            e = torch.relu(e) if isinstance(layer, torch.nn.ReLU) else layer(e)
        ref = bclf.net.head(e.amax(dim=-2)).numpy().astype(float)
    assert _same(bclf.view_q(b.X), ref)
