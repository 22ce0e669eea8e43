"""The space-robotics platform (Section "Hardware Experiments"), in simulation.

Stochastic double integrator ``d[p; v] = [v; u] dt + sigma dW`` with an acceleration input,
walls that stop the robot (inelastic: the velocity component into the wall is zeroed), bump
(impact) detection on the left, right and top walls only ("the air bearings get stuck near the
others"; touching the bottom wall reads 0), velocity from noise-corrupted motion capture,
information gathering at 10 Hz, safety filter at 50 Hz, 8000 particles.

Scenarios (the geometry is not published; chosen to reproduce the described behaviour):

``corridor`` (Fig. SpaceExperiment, the default): workspace [0, 3.5] x [0, 2.5] m; an avoid
wall at x in [2.0, 2.3] with a narrow corridor y in (1.5, 2.0); the repair station (goal box
[2.8, 3.3] x [1.0, 1.6]) lies behind it; the initial belief is uniform over [0.3, 1.7] x
[0.3, 2.2] at rest.  A top-wall bump fixes y well enough to pass the corridor; a right-wall
bump behind it fixes x for the reach guarantee.

``goal_avoid`` (Fig. FirstPage): an avoid box [1.3, 2.1] x [0.7, 1.4] between an initial belief
uniform over [0.3, 3.0] x [1.5, 2.3] and a goal box [2.5, 3.1] x [0.2, 0.7].

Velocity-dependent barrier (relative degree): with an acceleration input, a position-only
barrier has no input in its derivative.  We use the *look-ahead* barrier
``h(x) = smin(h_p(p), h_p(p + tau v))`` where ``h_p`` is the smooth position barrier of the
avoid boxes (smooth max over the faces of each box, smooth min over boxes) and ``tau`` a
look-ahead time.  The smooth operators are the polynomial C^2 ones of `beliefcert.geometry`
(blending width ``blend``; both never exceed the exact min/max, so the avoid set is
over-approximated) because they need no exp/log: the barrier runs at 50 Hz on 8000 particles; ``dh/dv = tau * w * grad h_p(p + tau v)`` gives the input authority, and since
``smin <= min``, ``h <= h_p(p) <= exact signed distance``: {h >= 0} is inside the safe set.
With |u| <= a_max, braking from speed s needs s^2 / (2 a_max) <= tau s for s <= 2 a_max tau.

``cbf_gamma = 1000`` (the BCBF's ``alpha_3(h) = gamma h``): the reciprocal-CBF row lets h fall
at most at ``gamma h^3``, so the filter starts to brake at ``h ~ (rate / gamma)^(1/3)``; with
the library default gamma = 10 that is 0.2 m for a 0.1 m/s approach, close to the corridor's
0.25 m half-width, and `ours` was held in front of the corridor until the 60-s timeout in 5 of
10 episodes (success 0.50); with gamma = 1000 (4.6 cm) it passed in 10 of 10 (avoid 1.00 both).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .. import geometry as geo
from .. import geometry_kernel as _geometry_kernel
from ..spec import EnvSpec
from ..problem import (derived, finish_parameters, fixed, identity, init_parameters, int_param,
                       nonnegative, positive, probability, require, text_param)
from ._common import arr, binary_loglik, const, eight_directions, gaussian_loglik, uniform_box

_SCENARIOS = {
    "corridor": dict(
        avoid=((2.0, 2.3, -1.0, 1.5), (2.0, 2.3, 2.0, 3.5)),
        goal=(2.8, 3.3, 1.0, 1.6),
        init=(0.3, 1.7, 0.3, 2.2),
    ),
    "goal_avoid": dict(
        avoid=((1.3, 2.1, 0.7, 1.4),),
        goal=(2.5, 3.1, 0.2, 0.7),
        init=(0.3, 3.0, 1.5, 2.3),
    ),
}

_BOXES = {k: np.array(v["avoid"], dtype=float) for k, v in _SCENARIOS.items()}


@numba.njit(cache=True, inline="always")
def _inelastic_wall(p, v, hi):
    """Clip a coordinate to [0, hi]; a wall stops the velocity component into it."""
    if p < 0.0:
        return 0.0, max(v, 0.0)
    if p > hi:
        return hi, min(v, 0.0)
    return p, v


@numba.njit(cache=True)
def _fused_step(X, u0, u1, dt, Z, sv, width, height):
    """Euler-Maruyama step of the double integrator + inelastic walls, one pass (Eq. SDE)."""
    N = X.shape[0]
    out = np.empty_like(X)
    sq = math.sqrt(dt)
    for i in range(N):
        px = X[i, 0] + X[i, 2] * dt
        py = X[i, 1] + X[i, 3] * dt
        vx = X[i, 2] + u0 * dt + sv * sq * Z[i, 0]
        vy = X[i, 3] + u1 * dt + sv * sq * Z[i, 1]
        px, vx = _inelastic_wall(px, vx, width)
        py, vy = _inelastic_wall(py, vy, height)
        out[i, 0] = px
        out[i, 1] = py
        out[i, 2] = vx
        out[i, 3] = vy
    return out


@numba.njit(cache=True)
def _drift_kernel(X):
    out = np.empty((X.shape[0], 4))
    for i in range(X.shape[0]):
        out[i, 0] = X[i, 2]
        out[i, 1] = X[i, 3]
        out[i, 2] = 0.0
        out[i, 3] = 0.0
    return out


# --------------------------------------------------------------------------- compiled barrier
# A 2-D field is the 6-tuple (h, g0, g1, H00, H01, H11).  The operators are the polynomial
# C^2 smooth min / max of `beliefcert.geometry` (poly_smooth_min / poly_smooth_max), which
# need no transcendental functions; `SpacePlatform._field` is the numpy reference.
@numba.njit(cache=True, inline="always")
def _smin2(a, b, k):
    d = a[0] - b[0]
    ad = abs(d)
    if ad >= k:
        return a if d < 0.0 else b
    hh = (k - ad) / k
    sg = 1.0 if d > 0.0 else (-1.0 if d < 0.0 else 0.0)
    p1 = sg * 0.5 * (1.0 - hh * hh)
    p2 = hh / k
    gd0, gd1 = a[1] - b[1], a[2] - b[2]
    return (0.5 * (a[0] + b[0]) - (0.5 * ad + k / 6.0 * hh * hh * hh),
            0.5 * (a[1] + b[1]) - p1 * gd0,
            0.5 * (a[2] + b[2]) - p1 * gd1,
            0.5 * (a[3] + b[3]) - p1 * (a[3] - b[3]) - p2 * gd0 * gd0,
            0.5 * (a[4] + b[4]) - p1 * (a[4] - b[4]) - p2 * gd0 * gd1,
            0.5 * (a[5] + b[5]) - p1 * (a[5] - b[5]) - p2 * gd1 * gd1)


@numba.njit(cache=True, inline="always")
def _neg2(a):
    return (-a[0], -a[1], -a[2], -a[3], -a[4], -a[5])


@numba.njit(cache=True, inline="always")
def _smax2(a, b, k):
    f = _neg2(_smin2(_neg2(a), _neg2(b), k))
    return (f[0] - k / 6.0, f[1], f[2], f[3], f[4], f[5])


@numba.njit(cache=True, inline="always")
def _position_field(px, py, boxes, k):
    out = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    for j in range(boxes.shape[0]):
        f0 = (boxes[j, 0] - px, -1.0, 0.0, 0.0, 0.0, 0.0)
        f1 = (px - boxes[j, 1], 1.0, 0.0, 0.0, 0.0, 0.0)
        f2 = (boxes[j, 2] - py, 0.0, -1.0, 0.0, 0.0, 0.0)
        f3 = (py - boxes[j, 3], 0.0, 1.0, 0.0, 0.0, 0.0)
        fb = _smax2(_smax2(f0, f1, k), _smax2(f2, f3, k), k)
        out = fb if j == 0 else _smin2(out, fb, k)
    return out


@numba.njit(cache=True, inline="always")
def _smin1(a, b, k):
    """Value-only `_smin2` (plain floats: about twice as fast as the tuple version)."""
    ad = abs(a - b)
    if ad >= k:
        return min(a, b)
    hh = (k - ad) / k
    return 0.5 * (a + b) - (0.5 * ad + k / 6.0 * hh * hh * hh)


@numba.njit(cache=True, inline="always")
def _smax1(a, b, k):
    return -_smin1(-a, -b, k) - k / 6.0


@numba.njit(cache=True, inline="always")
def _position_h(px, py, boxes, k):
    out = 0.0
    for j in range(boxes.shape[0]):
        fb = _smax1(_smax1(boxes[j, 0] - px, px - boxes[j, 1], k),
                    _smax1(boxes[j, 2] - py, py - boxes[j, 3], k), k)
        out = fb if j == 0 else _smin1(out, fb, k)
    return out


@numba.njit(cache=True, inline="always")
def _h_rows_any(X, boxes, k, tau, H, lo, hi):
    """h of rows lo..hi-1 of X into H, any number of avoid boxes (the loop over the boxes)."""
    for i in range(lo, hi):
        a = _position_h(X[i, 0], X[i, 1], boxes, k)
        b = _position_h(X[i, 0] + tau * X[i, 2], X[i, 1] + tau * X[i, 3], boxes, k)
        H[i] = _smin1(a, b, k)


@numba.njit(cache=True, inline="always")
def _box_h(px, py, x0, x1, y0, y1, k):
    """`_position_h`'s value of one box (the same operations in the same order)."""
    return _smax1(_smax1(x0 - px, px - x1, k), _smax1(y0 - py, py - y1, k), k)


@numba.njit(cache=True, inline="always")
def _h_rows_1box(X, boxes, k, tau, H, lo, hi):
    """`_h_rows_any` for one avoid box, its corners held in registers (same numbers)."""
    a0, a1, a2, a3 = boxes[0, 0], boxes[0, 1], boxes[0, 2], boxes[0, 3]
    for i in range(lo, hi):
        px = X[i, 0]
        py = X[i, 1]
        qx = px + tau * X[i, 2]
        qy = py + tau * X[i, 3]
        H[i] = _smin1(_box_h(px, py, a0, a1, a2, a3, k), _box_h(qx, qy, a0, a1, a2, a3, k), k)


@numba.njit(cache=True, inline="always")
def _h_rows_2box(X, boxes, k, tau, H, lo, hi):
    """`_h_rows_any` for two avoid boxes (the corridor), unrolled: the same numbers, about
    1.5x faster (the loop over the boxes array and its first-box branch were the cost)."""
    a0, a1, a2, a3 = boxes[0, 0], boxes[0, 1], boxes[0, 2], boxes[0, 3]
    b0, b1, b2, b3 = boxes[1, 0], boxes[1, 1], boxes[1, 2], boxes[1, 3]
    for i in range(lo, hi):
        px = X[i, 0]
        py = X[i, 1]
        qx = px + tau * X[i, 2]
        qy = py + tau * X[i, 3]
        now = _smin1(_box_h(px, py, a0, a1, a2, a3, k), _box_h(px, py, b0, b1, b2, b3, k), k)
        ahead = _smin1(_box_h(qx, qy, a0, a1, a2, a3, k), _box_h(qx, qy, b0, b1, b2, b3, k), k)
        H[i] = _smin1(now, ahead, k)


@numba.njit(cache=True)
def _barrier_h_kernel(X, boxes, k, tau, H):
    """h of every row by the loop over the boxes: the reference of the unrolled bodies."""
    _h_rows_any(X, boxes, k, tau, H, 0, X.shape[0])


@numba.njit(cache=True, inline="always")
def _h_rows(X, boxes, k, tau, H, lo, hi):
    """h of rows lo..hi-1: the unrolled body for one or two boxes, else the box loop."""
    nb = boxes.shape[0]
    if nb == 2:
        _h_rows_2box(X, boxes, k, tau, H, lo, hi)
    elif nb == 1:
        _h_rows_1box(X, boxes, k, tau, H, lo, hi)
    else:
        _h_rows_any(X, boxes, k, tau, H, lo, hi)


@numba.njit(cache=True)
def _h_serial(X, boxes, k, tau, H):
    _h_rows(X, boxes, k, tau, H, 0, X.shape[0])


@numba.njit(cache=True, parallel=True)
def _h_parallel(X, boxes, k, tau, H, T):
    """`_h_serial` in T chunks, one per thread (each particle's h alone: the same numbers)."""
    N = X.shape[0]
    for c in numba.prange(T):
        _h_rows(X, boxes, k, tau, H, c * N // T, (c + 1) * N // T)


#: particle count from which `SpacePlatform.barrier` (h alone: the history state of every
#: propagation step) runs on all numba threads: the geometry kernels' `PARALLEL_MIN`.  Not
#: lower: at 8000 particles two threads took 0.16 ms against one thread's 0.26 ms at load 1.4,
#: but 8.0 ms (median of 300, ``pf_step_space_N8000``) at load 2.7, with other processes on
#: the cores (2026-12-22): the chunk of a descheduled thread waits a time slice.
H_PARALLEL_MIN = _geometry_kernel.PARALLEL_MIN


def _barrier_h(X, boxes, k, tau, H):
    """h of every row of X into H: the unrolled body for one or two boxes, else the loop; on
    all numba threads from `H_PARALLEL_MIN` particles (a worker process of an evaluation has
    NUMBA_NUM_THREADS=1, `beliefcert.executors`, so no oversubscription)."""
    threads = numba.get_num_threads()
    if X.shape[0] >= H_PARALLEL_MIN and threads > 1:
        _h_parallel(X, boxes, k, tau, H, threads)
    else:
        _h_serial(X, boxes, k, tau, H)


@numba.njit(cache=True, inline="always")
def _smin_coefficients(a, b, k):
    """(smin(a, b), psi'(a - b), psi''(a - b)) of the polynomial smooth min (see geometry)."""
    d = a - b
    ad = abs(d)
    if ad >= k:
        return min(a, b), (0.5 if d > 0.0 else -0.5), 0.0
    hh = (k - ad) / k
    sg = 1.0 if d > 0.0 else (-1.0 if d < 0.0 else 0.0)
    return 0.5 * (a + b) - (0.5 * ad + k / 6.0 * hh * hh * hh), sg * 0.5 * (1.0 - hh * hh), hh / k


#: particle count from which `barrier_with_trace` runs its kernel on all cores (below it the
#: thread start-up costs more than it saves; the geometry kernels' threshold)
PARALLEL_MIN = _geometry_kernel.PARALLEL_MIN


@numba.njit(cache=True)
def _barrier_kernel(X, boxes, k, tau, want_derivs, H, G, HH):
    """h (and optionally grad, Hessian) of smin(h_p(p), h_p(p + tau v)) for every particle."""
    N = X.shape[0]
    for i in range(N):
        a = _position_field(X[i, 0], X[i, 1], boxes, k)
        b = _position_field(X[i, 0] + tau * X[i, 2], X[i, 1] + tau * X[i, 3], boxes, k)
        H[i], p1, p2 = _smin_coefficients(a[0], b[0], k)
        if not want_derivs:
            continue
        # lifted fields: now = grad (a1, a2, 0, 0); ahead = (b1, b2, tau b1, tau b2)
        ga = (a[1], a[2], 0.0, 0.0)
        gb = (b[1], b[2], tau * b[1], tau * b[2])
        for r in range(4):
            G[i, r] = 0.5 * (ga[r] + gb[r]) - p1 * (ga[r] - gb[r])
        Ha = ((a[3], a[4]), (a[4], a[5]))
        Hb = ((b[3], b[4]), (b[4], b[5]))
        for r in range(4):
            for c in range(4):
                har = Ha[r][c] if (r < 2 and c < 2) else 0.0
                sr = 1.0 if r < 2 else tau
                sc = 1.0 if c < 2 else tau
                hbr = sr * sc * Hb[r % 2][c % 2]
                gd_r = ga[r] - gb[r]
                gd_c = ga[c] - gb[c]
                HH[i, r, c] = 0.5 * (har + hbr) - p1 * (har - hbr) - p2 * gd_r * gd_c


@numba.njit(cache=True)
def _loglik_kernel(X, bump, vx, vy, tol, width, height, lp_true, lp_false, s):
    N = X.shape[0]
    out = np.empty(N)
    c = -math.log(s)
    for i in range(N):
        hit = X[i, 0] <= tol or X[i, 0] >= width - tol or X[i, 1] >= height - tol
        ll = lp_true if hit == bump else lp_false
        rx = (vx - X[i, 2]) / s
        ry = (vy - X[i, 3]) / s
        out[i] = ll - 0.5 * (rx * rx + ry * ry) + 2.0 * c
    return out


@dataclass(frozen=True, eq=False)
class SpacePlatform:
    """The space platform.  Every field's valid values are declared with it (`Param`);
    ``u_low``, ``u_high``, ``ig_actions`` are derived from ``a_max``, ``bounds`` from ``width``,
    ``height`` and ``goal_center`` from ``scenario`` (overrides of derived fields are refused
    naming those)."""

    name: str = identity("space")
    scenario: str = text_param("corridor", tuple(_SCENARIOS))
    bclf_model: str = text_param("space")   #: both scenarios share one BCLF (it depends on the walls only)
    n: int = fixed(4)
    m: int = fixed(2)
    dt: float = positive(0.02)
    meas_period: float = positive(0.1)
    ig_period: float = positive(0.1)
    horizon: float = positive(60.0)
    n_particles: int = int_param(8000, 1)
    width: float = positive(3.5)             #: the room [0, width] x [0, height] holds the scenario's goal and initial boxes
    height: float = positive(2.5)
    velocity_noise: float = nonnegative(0.01)   #: diffusion on the velocity (acceleration disturbance)
    mocap_noise: float = positive(0.02)      #: std of the motion-capture velocity measurement [m/s], > 0
    init_speed_std: float = nonnegative(0.005)
    contact_tol: float = nonnegative(0.01)
    p_false: float = probability(0.01, closed_low=True)   #: probability of a wrong bump reading, [0, 1)
    a_max: float = positive(0.2)             #: acceleration bound per axis [m/s^2]
    lookahead: float = positive(2.0)         #: tau of the look-ahead barrier [s]
    blend: float = positive(0.1)             #: blending width k of the polynomial smooth min/max [m]
    eps: float = positive(0.12)
    delta_l: float = probability(0.01)
    delta_a_bar: float = probability(0.01)
    cbf_gamma: float = positive(1000.0)      #: alpha_3(h) = cbf_gamma h of the BCBF (module doc)
    kp: float = nonnegative(0.08)            #: reference PD gains
    kd: float = nonnegative(0.6)
    #: (-a_max, -a_max) -- derived from a_max
    u_low: np.ndarray = derived(lambda: arr(-0.2, -0.2), "a_max")
    #: (a_max, a_max) -- derived from a_max
    u_high: np.ndarray = derived(lambda: arr(0.2, 0.2), "a_max")
    #: [[0, width], [0, height], [-0.5, 0.5], [-0.5, 0.5]] -- derived from width, height
    bounds: np.ndarray = derived(lambda: const([[0, 3.5], [0, 2.5], [-0.5, 0.5], [-0.5, 0.5]]),
                                 "width", "height")
    loc_dims: tuple = fixed((0, 1))
    #: centre of the scenario's goal box -- derived from scenario
    goal_center: np.ndarray = derived(lambda: arr(3.05, 1.3), "scenario")
    #: standing still and the 8 compass accelerations at a_max -- derived from a_max
    ig_actions: np.ndarray = derived(lambda: eight_directions(0.2), "a_max")

    def __post_init__(self):
        init_parameters(self)
        a = self.a_max
        object.__setattr__(self, "u_low", arr(-a, -a))
        object.__setattr__(self, "u_high", arr(a, a))
        object.__setattr__(self, "ig_actions", const(eight_directions(a)))
        object.__setattr__(self, "bounds", const([[0, self.width], [0, self.height], [-0.5, 0.5], [-0.5, 0.5]]))
        g = _SCENARIOS[self.scenario]["goal"]
        object.__setattr__(self, "goal_center", arr(0.5 * (g[0] + g[1]), 0.5 * (g[2] + g[3])))
        finish_parameters(self, self._relations)

    def _relations(self):
        sc = _SCENARIOS[self.scenario]
        x1 = max(sc["goal"][1], sc["init"][1])
        y1 = max(sc["goal"][3], sc["init"][3])
        require(self, self.width >= x1, "width", self.width,
                f">= {x1:g} (the {self.scenario} scenario's goal and initial boxes)")
        require(self, self.height >= y1, "height", self.height,
                f">= {y1:g} (the {self.scenario} scenario's goal and initial boxes)")

    # -------------------------------------------------------------- dynamics
    @property
    def sigma(self):
        s = np.zeros((4, 2))
        s[2, 0] = s[3, 1] = self.velocity_noise
        return s

    @property
    def G(self):
        g = np.zeros((4, 2))
        g[2, 0] = g[3, 1] = 1.0
        return g

    def drift(self, X):
        """f(x) = [v; 0] (compiled for a float64 (N, 4) array: the BCBF rows read it at every
        fine step, and the numpy version took 0.05 ms at 8000 particles)."""
        if type(X) is np.ndarray and X.dtype == np.float64 and X.ndim == 2 and X.shape[1] == 4:
            return _drift_kernel(X)
        f = np.zeros_like(X)
        f[:, 0:2] = X[:, 2:4]
        return f

    def drift_matrix(self):
        """The drift is linear, ``f(x) = F x`` (position' = velocity); the BCBF rows kernel
        computes it inline (`beliefcert.problem.DriftMatrix`)."""
        F = np.zeros((4, 4))
        F[0, 2] = F[1, 3] = 1.0
        return F

    def input_matrix(self, X):
        return np.broadcast_to(self.G, (X.shape[0], 4, 2)).copy()

    def fused_step(self, X, u, dt, Z):
        """Compiled Euler-Maruyama step + walls (same result as the generic path)."""
        return _fused_step(X, float(u[0]), float(u[1]), float(dt), Z, float(self.velocity_noise),
                           float(self.width), float(self.height))

    def constrain(self, X):
        """Inelastic walls: clip the position, zero the velocity component into the wall."""
        p = X[:, 0:2]
        lo_hit = p < 0.0
        hi_hit = p > np.array([self.width, self.height])
        if not (lo_hit.any() or hi_hit.any()):
            return X
        X = X.copy()
        X[:, 0:2] = np.clip(p, 0.0, [self.width, self.height])
        v = X[:, 2:4]
        v[lo_hit & (v < 0)] = 0.0
        v[hi_hit & (v > 0)] = 0.0
        return X

    # -------------------------------------------------------------- sensing
    def bump(self, X) -> np.ndarray:
        """Contact with a wall that registers an impact: left, right or top (not bottom)."""
        x, y = X[:, 0], X[:, 1]
        tol = self.contact_tol
        return (x <= tol) | (x >= self.width - tol) | (y >= self.height - tol)

    def measure(self, X, rng):
        hit = self.bump(X) ^ (rng.random(X.shape[0]) < self.p_false)
        v = X[:, 2:4] + self.mocap_noise * rng.standard_normal((X.shape[0], 2))
        return np.column_stack([hit.astype(float), v])

    def log_likelihood(self, z, X):
        """Bump (wrong w.p. p_false) times Gaussian motion-capture velocity likelihood."""
        lp_false = math.log(self.p_false) if self.p_false > 0 else -math.inf
        return _loglik_kernel(np.ascontiguousarray(X, dtype=float), bool(z[0] > 0.5), float(z[1]),
                              float(z[2]), float(self.contact_tol), float(self.width),
                              float(self.height), math.log1p(-self.p_false), lp_false,
                              float(self.mocap_noise))

    # -------------------------------------------------------------- sets
    def _position_field(self, P):
        k = self.blend
        out = None
        for x0, x1, y0, y1 in _SCENARIOS[self.scenario]["avoid"]:
            f0, f1 = geo.affine(P, np.array([-1.0, 0.0]), x0), geo.affine(P, np.array([1.0, 0.0]), -x1)
            f2, f3 = geo.affine(P, np.array([0.0, -1.0]), y0), geo.affine(P, np.array([0.0, 1.0]), -y1)
            fb = geo.poly_smooth_max(geo.poly_smooth_max(f0, f1, k), geo.poly_smooth_max(f2, f3, k), k)
            out = fb if out is None else geo.poly_smooth_min(out, fb, k)
        return out

    def _field(self, X):
        P, V = X[:, 0:2], X[:, 2:4]
        tau = self.lookahead
        now = geo.lift(self._position_field(P), (0, 1), 4)
        ahead_p = self._position_field(P + tau * V)
        # chain rule for q = p + tau v: d/dp = grad, d/dv = tau grad
        N = X.shape[0]
        J = np.zeros((2, 4))
        J[0, 0] = J[1, 1] = 1.0
        J[0, 2] = J[1, 3] = tau
        ahead = geo.Field(ahead_p.h, ahead_p.grad @ J, np.einsum("ai,nab,bj->nij", J, ahead_p.hess, J))
        return geo.poly_smooth_min(now, ahead, self.blend)

    def barrier_geometry(self) -> geo.Node:
        """The same barrier as a geometry tree: `geo.lookahead` of the polynomial smooth min
        over the avoid boxes of `geo.box_outside` (max over the axes of the max over each
        axis' two faces).  The problem keeps its hand-written kernels (``barrier``,
        ``barrier_with_trace``, ``barrier_all``); `check_problem` compares them with the
        tree's numpy evaluation and the tree's compiled kernel with both."""
        k = self.blend
        boxes = [geo.box_outside([x0, y0], [x1, y1], k) for x0, x1, y0, y1 in self._boxes]
        return geo.lookahead(geo.poly_min_of(boxes, k), self.lookahead, (0, 1), (2, 3), 4, k)

    def _compiled(self, X, derivs: bool):
        X = np.ascontiguousarray(X, dtype=float)
        N = X.shape[0]
        boxes = self._boxes
        h = np.empty(N)
        g = np.empty((N, 4) if derivs else (0, 4))
        H = np.empty((N, 4, 4) if derivs else (0, 4, 4))
        _barrier_kernel(X, boxes, float(self.blend), float(self.lookahead), derivs, h, g, H)
        return geo.Field(h, g, H)

    def barrier(self, X):
        """h(x) = smin(h_p(p), h_p(p + tau v)), compiled (`_field` is the numpy reference)."""
        X = np.ascontiguousarray(X, dtype=float)
        h = np.empty(X.shape[0])
        _barrier_h(X, self._boxes, float(self.blend), float(self.lookahead), h)
        return h

    @property
    def _boxes(self) -> np.ndarray:
        return _BOXES[self.scenario]

    def barrier_grad(self, X):
        return self._compiled(X, True).grad

    def barrier_hess(self, X):
        return self._compiled(X, True).hess

    def barrier_all(self, X):
        """(h, grad, hess) in one compiled pass."""
        return self._compiled(X, True)

    @geo.tree_trace
    def barrier_with_trace(self, X):
        """(h, grad h, tr(sigma sigma^T hess h)) in one compiled pass: all the stochastic RCBF
        rows need (the noise acts on the velocity only), without the (N, 4, 4) Hessian.

        The kernel is the one generated from `barrier_geometry` (`beliefcert.geometry_kernel`;
        it computes only the velocity block of the Hessian the trace needs): ``certify`` was
        1.33x faster with it than with the hand-written trace kernel it replaced, interleaved
        in one process (faster in 38 of 40 rounds; that kernel is kept in
        ``benchmarks/bench_barrier.py`` as the comparison, ``certify_space_tree_N8000``); the
        hand-written ``_barrier_kernel`` stays as ``barrier_all``, and `check_problem`
        compares the two."""
        return _geometry_kernel.compiled_for(self).with_trace(X)

    def in_unsafe(self, X):
        out = np.zeros(X.shape[0], dtype=bool)
        for x0, x1, y0, y1 in _SCENARIOS[self.scenario]["avoid"]:
            out |= (X[:, 0] >= x0) & (X[:, 0] <= x1) & (X[:, 1] >= y0) & (X[:, 1] <= y1)
        return out

    def goal_margin(self, X):
        x0, x1, y0, y1 = _SCENARIOS[self.scenario]["goal"]
        return geo.box_margin(X[:, 0:2], np.array([x0, y0]), np.array([x1, y1]))

    def in_goal(self, X):
        return self.goal_margin(X) > 0

    # -------------------------------------------------------------- initial belief
    def train_config(self):
        """BCLF training (`beliefcert.spec`): both scenarios share one BCLF (``bclf_model``),
        so both train with these settings; a smaller replay memory (8000-dimensional
        observations), 300-step episodes, sparse evaluations."""
        from ..learning.train import TrainConfig

        return TrainConfig(steps=100_000, buffer_size=50_000, eval_every=20_000, eval_episodes=4,
                           n_steps=3, target_update_interval=500, exploration_fraction=0.15,
                           max_episode_steps=300)

    def sample_initial(self, N, rng):
        x0, x1, y0, y1 = _SCENARIOS[self.scenario]["init"]
        P = uniform_box(N, [x0, y0], [x1, y1], rng)
        V = np.clip(self.init_speed_std * rng.standard_normal((N, 2)), -0.5, 0.5)
        return np.hstack([P, V])

    def initial_state(self, rng):
        return self.sample_initial(1, rng)[0]


#: the registry entries (`beliefcert.spec.EnvSpec`; registered in `beliefcert.problems`)
SPEC = EnvSpec("space", SpacePlatform,
               "Space platform, narrow-corridor repair station (Fig. SpaceExperiment)")
GOAL_SPEC = EnvSpec("space-goal", lambda: SpacePlatform(name="space-goal", scenario="goal_avoid"),
                    "Space platform, goal and avoid region (Fig. FirstPage)")
