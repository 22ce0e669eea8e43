"""Barrier expression trees compiled into one kernel (issue 11, item 1).

The compiled field of a geometry tree (`beliefcert.geometry_kernel`) must equal the numpy
evaluation of the same tree (`beliefcert.geometry.Node.field`) -- value, gradient, the Ito
trace tr(sigma sigma^T hess h) and the Hessian -- on random states, next to h = 0 and in the
switching bands of every smooth min / max, for every shipped environment and for trees using
every node kind; `check_problem` must reject a compiled field or a barrier that disagrees.
"""
import numpy as np
import pytest

from beliefcert import geometry as geo
from beliefcert import geometry_kernel as gk
from beliefcert import problems
from beliefcert.control.barrier import _Dynamics, linear_alpha, rcbf_rows
from beliefcert.errors import InvalidParameterError, ProblemDefinitionError
from beliefcert.problem import check_problem

TOL = 1e-12


def _rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    N = b.shape[0]
    scale = 1.0 + np.abs(b).reshape(N, -1).max(axis=1)
    return float((np.abs(a - b).reshape(N, -1).max(axis=1) / scale).max())


def _states(expr, lo, hi, rng, n=1500, pairs=128):
    X = lo + (hi - lo) * rng.random((n, expr.dim))
    return np.vstack([X, geo.critical_points(expr, X, rng, pairs, 0.1 * float(np.max(hi - lo)))])


def _compare(expr, sigma, X):
    ref = expr.field(X)
    cf = geo.compile_field(expr, sigma)
    h, g, T = cf.with_trace(X)
    S = sigma @ sigma.T
    return {"value": _rel(cf.value(X), ref.h), "h": _rel(h, ref.h), "grad": _rel(g, ref.grad),
            "trace": _rel(T, np.einsum("ij,nji->n", S, ref.hess)),
            "hess": _rel(cf.all(X).hess, ref.hess)}


@pytest.mark.parametrize("env", problems.names())
def test_compiled_field_equals_numpy_field_on_every_shipped_environment(env):
    p = problems.make(env)
    expr = p.barrier_geometry()
    rng = np.random.default_rng(11)
    X = _states(expr, p.bounds[:, 0], p.bounds[:, 1], rng)
    err = _compare(expr, np.asarray(p.sigma, float), X)
    assert max(err.values()) <= 1e-12, err
    # what the BCBF consumes (the problem's fast path) is the compiled tree
    h, g, T = p.barrier_with_trace(X)
    ref = expr.field(X)
    assert _rel(h, ref.h) <= TOL and _rel(g, ref.grad) <= TOL
    assert _rel(p.barrier(X), ref.h) <= TOL


def test_critical_points_reach_the_zero_level_and_the_switching_bands():
    """The test states of the antenna cover h ~ 0 and both smooth operators' bands, at
    |a - b| from the band edge down to a tie (otherwise the comparison above would miss them)."""
    p = problems.make("antenna")
    expr = p.barrier_geometry()
    rng = np.random.default_rng(0)
    lo, hi = p.bounds[:, 0], p.bounds[:, 1]
    C = geo.critical_points(expr, lo + (hi - lo) * rng.random((500, 2)), rng, 64, 0.4)
    k = p.smooth_k
    wall = 1.0 - C[:, 0]
    up, down = 0.3 - C[:, 1], 0.3 + C[:, 1]
    corridor = -np.logaddexp(-k * up, -k * down) / k
    for gap in (np.abs(up - down), np.abs(wall - corridor)):
        assert np.sum(k * gap < 1e-3) >= 10 and np.sum((k * gap > 0.1) & (k * gap < 3)) >= 5
    assert np.sum(np.abs(p.barrier(C)) < 1e-6) >= 10


def _every_kind():
    """Trees using every node kind, in 2-D and 4-D (not all used by the shipped problems)."""
    disc = geo.Disc([0.5, -0.2], 0.3)
    sup = geo.Superellipse([1.0, 0.5], [0.4, 0.2], 4)
    box = geo.box_superellipse([-1.0, -0.5], [-0.2, 0.4], 6)
    half = geo.Affine([0.3, -0.7], 0.1)
    three = geo.SmoothMin([disc, sup, box], 15.0)
    lse_box = geo.box_outside([0.2, 0.2], [0.8, 0.9], 20.0, poly=False)
    tree2 = geo.SmoothMax([geo.PolySmoothMin(three, half, 0.2), geo.PolySmoothMax(lse_box, disc, 0.1),
                           geo.At(sup, [[0.9, 0.2], [-0.1, 1.1]], offset=[0.05, -0.1])], 8.0)
    # 4-D: look-ahead of a disc with the log-sum-exp min, velocities in columns 2, 3
    tree4 = geo.PolySmoothMin(geo.lookahead(disc, 1.5, (0, 1), (2, 3), 4, 10.0, poly=False),
                              geo.Lift(box, (1, 0), 4), 0.3)
    return tree2, tree4


@pytest.mark.parametrize("which", [0, 1])
def test_compiled_field_equals_numpy_field_for_every_node_kind(which):
    expr = _every_kind()[which]
    rng = np.random.default_rng(5)
    n = expr.dim
    lo, hi = -1.5 * np.ones(n), 1.5 * np.ones(n)
    X = _states(expr, lo, hi, rng, 1000, 48)
    # a diffusion with off-diagonal sigma sigma^T (the trace's off-diagonal terms)
    sigma = 0.05 * rng.standard_normal((n, 2))
    err = _compare(expr, sigma, X)
    assert max(err.values()) <= 1e-11, err


def test_kernels_are_shared_by_structure_and_read_the_numbers_at_run_time():
    a = problems.make("antenna")
    b = problems.make("antenna", smooth_k=25.0, corridor_half=0.4)
    X = a.sample_initial(200, np.random.default_rng(1))
    ka = gk._kernels(a.barrier_geometry(), "value")
    kb = gk._kernels(b.barrier_geometry(), "value")
    assert ka is kb
    assert _rel(b.barrier(X), b.barrier_geometry().field(X).h) <= TOL
    assert np.abs(a.barrier(X) - b.barrier(X)).max() > 1e-3


def test_parallel_kernel_gives_the_serial_numbers():
    p = problems.make("antenna")
    N = gk.PARALLEL_MIN + 1000
    X = np.random.default_rng(2).uniform(-1.5, 2.5, (N, 2))
    cf = geo.compile_field(p.barrier_geometry(), p.sigma)
    h, g, T = cf.with_trace(X)
    serial, _ = gk._kernels(cf.expr, "trace", cf.S_nz)
    h2, g2, T2 = np.empty(N), np.empty((N, 2)), np.empty(N)
    serial(X, cf.p, cf.Sv, h2, g2, T2)
    assert np.array_equal(h, h2) and np.array_equal(g, g2) and np.array_equal(T, T2)


# ------------------------------------------------------------------ check_problem catches
class _Wrap:
    def __init__(self, inner):
        self._inner = inner

    def __getattr__(self, item):
        return getattr(self._inner, item)


class _OtherGeometry(_Wrap):
    """Declares a geometry that is not its barrier (the disc 5 % larger)."""

    def barrier_geometry(self):
        p = self._inner
        return geo.Disc(p.obstacle, 1.05 * p.obstacle_r)


def test_check_rejects_a_barrier_that_is_not_its_declared_geometry():
    with pytest.raises(ProblemDefinitionError, match="barrier is not the declared barrier_geometry"):
        check_problem(_OtherGeometry(problems.make("bumper")))


@pytest.mark.parametrize("what, patch", [
    ("tr\\(sigma sigma\\^T hess\\)", lambda h, g, T: (h, g, T * (1 + 1e-6))),
    ("grad", lambda h, g, T: (h, g * (1 + 1e-6), T)),
])
def test_check_rejects_a_compiled_kernel_that_disagrees(monkeypatch, what, patch):
    real = gk.CompiledField.with_trace
    monkeypatch.setattr(gk.CompiledField, "with_trace", lambda self, X: patch(*real(self, X)))
    # caught as a fast path that disagrees with the generic path, or by the geometry check
    with pytest.raises(ProblemDefinitionError, match=f"{what}.*disagrees|disagrees.*{what}"):
        check_problem(problems.make("antenna"))


def test_check_rejects_a_compiled_kernel_wrong_only_in_a_switching_band(monkeypatch):
    """A kernel wrong only where the two corridor faces nearly tie (|a - b| < 0.02 / k, a band
    0.5 mm wide that random states of the check miss at seeds 0-2) is caught by the geometry
    check's states next to the smooth-min switch (without them the check passed, 3 of 3)."""
    real = gk.CompiledField.value
    p = problems.make("antenna")

    def value(self, X):
        h = real(self, X)
        band = np.abs(2 * X[:, 1]) < 0.02 / p.smooth_k
        return np.where(band & (X[:, 0] > 1.0), h + 1e-6, h)

    monkeypatch.setattr(gk.CompiledField, "value", value)
    with pytest.raises(ProblemDefinitionError, match="compiled kernel of barrier_geometry.*value"):
        check_problem(p)


# ------------------------------------------------------------------ the filter uses it
class _GeometryOnly(_Wrap):
    """A user's problem that declares its geometry but writes no fast path of its own."""

    barrier_with_trace = None
    barrier_all = None

    def barrier_geometry(self):
        return self._inner.barrier_geometry()


def test_the_filter_uses_the_compiled_geometry_of_a_problem_without_fast_paths():
    p = problems.make("antenna")
    user = _GeometryOnly(p)
    dyn = _Dynamics(user, linear_alpha(p.cbf_gamma))
    assert dyn.geometry is not None
    X = p.sample_initial(500, np.random.default_rng(3))
    A, b, h = rcbf_rows(user, X)
    A0, b0, h0 = rcbf_rows(p, X)
    assert np.array_equal(A, A0) and np.array_equal(b, b0) and np.array_equal(h, h0)


# ------------------------------------------------------------------ construction errors
@pytest.mark.parametrize("make", [
    lambda: geo.Disc([0.0, 0.0], 0.0),
    lambda: geo.Disc([0.0, np.nan], 1.0),
    lambda: geo.SmoothMin([geo.Affine([1.0], 0.0)], 5.0),
    lambda: geo.SmoothMax([geo.Affine([1.0], 0.0), geo.Affine([1.0, 0.0], 0.0)], 5.0),
    lambda: geo.PolySmoothMin(geo.Affine([1.0], 0.0), "x", 0.1),
    lambda: geo.Superellipse([0.0, 0.0], [1.0, 1.0], 3),
    lambda: geo.At(geo.Affine([1.0, 0.0], 0.0), np.eye(3)),
    lambda: geo.Lift(geo.Affine([1.0, 0.0], 0.0), (0, 0), 3),
    lambda: geo.SmoothMin([geo.Affine([1.0], 0.0), geo.Affine([1.0], 0.0)], -1.0),
])
def test_invalid_trees_are_refused(make):
    with pytest.raises(InvalidParameterError):
        make()


def test_points_of_the_wrong_width_are_refused():
    cf = geo.compile_field(geo.Affine([1.0], 0.0), np.eye(1))
    with pytest.raises(InvalidParameterError, match=r"\(N, 1\)"):
        cf.value(np.zeros((3, 2)))
    with pytest.raises(InvalidParameterError, match="sigma"):
        geo.compile_field(geo.Affine([1.0], 0.0)).with_trace(np.zeros((3, 1)))


def test_disk_cache_writes_the_source_once_and_rewrites_a_damaged_file(tmp_path, monkeypatch):
    monkeypatch.setenv("BELIEFCERT_KERNEL_CACHE", str(tmp_path))
    expr = geo.Affine([2.0, -1.0, 0.0], 0.5)       # a structure no other test compiles
    serial, _ = gk._load(expr, "value", ())
    files = list(tmp_path.glob("geo_*.py"))
    assert len(files) == 1 and files[0].read_text() == gk.kernel_source(expr, "value", cache=True)
    X = np.random.default_rng(0).random((7, 3))
    h = np.empty(7)
    serial(X, np.asarray(expr.params()), h)
    assert np.allclose(h, 2 * X[:, 0] - X[:, 1] + 0.5, rtol=0, atol=1e-15)
    files[0].write_text("raise SystemExit('not our kernel')\n")
    gk._load(expr, "value", ())                        # rewritten, not executed
    assert files[0].read_text() == gk.kernel_source(expr, "value", cache=True)
    monkeypatch.setenv("BELIEFCERT_KERNEL_CACHE", "off")
    assert gk._cache_dir() is None


def test_a_large_tree_is_announced_before_its_slow_compilation(monkeypatch):
    """No compilation here: the warning comes when the kernel is loaded, before its first call."""
    monkeypatch.setenv("BELIEFCERT_KERNEL_CACHE", "off")
    rng = np.random.default_rng(0)
    boxes = [geo.box_outside([x, y], [x + 0.3, y + 0.3], 0.1) for x, y in rng.uniform(0, 3, (8, 2))]
    big = geo.lookahead(geo.poly_min_of(boxes, 0.1), 2.0, (0, 1), (2, 3), 4, 0.1)
    assert kernel_lines(big) > gk.LARGE_KERNEL_LINES
    with pytest.warns(gk.LargeKernelWarning, match="lines of generated code"):
        gk._load(big, "value", ())
    small = problems.make("antenna").barrier_geometry()
    assert kernel_lines(small) < gk.LARGE_KERNEL_LINES


def kernel_lines(expr):
    return gk.kernel_source(expr, "value").count("\n")
