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
look-ahead time; ``dh/dv = tau * w * grad h_p(p + tau v)`` gives the input authority, and since
``smin <= min``, ``h <= h_p(p) <= exact signed distance``: {h >= 0} is inside the safe set.
With |u| <= a_max, braking from speed s needs s^2 / (2 a_max) <= tau s for s <= 2 a_max tau.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import geometry as geo
from ..errors import InvalidParameterError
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


@dataclass(frozen=True, eq=False)
class SpacePlatform:
    name: str = "space"
    scenario: str = "corridor"
    n: int = 4
    m: int = 2
    dt: float = 0.02
    meas_period: float = 0.1
    ig_period: float = 0.1
    horizon: float = 60.0
    n_particles: int = 8000
    width: float = 3.5
    height: float = 2.5
    velocity_noise: float = 0.01        #: diffusion on the velocity (acceleration disturbance)
    mocap_noise: float = 0.02           #: std of the motion-capture velocity measurement [m/s]
    init_speed_std: float = 0.005
    contact_tol: float = 0.01
    p_false: float = 0.01
    a_max: float = 0.2                  #: acceleration bound per axis [m/s^2]
    lookahead: float = 2.0              #: tau of the look-ahead barrier [s]
    smooth_k: float = 30.0
    eps: float = 0.12
    delta_l: float = 0.01
    delta_a_bar: float = 0.01
    kp: float = 0.08                    #: reference PD gains
    kd: float = 0.6
    u_low: np.ndarray = field(default_factory=lambda: arr(-0.2, -0.2))
    u_high: np.ndarray = field(default_factory=lambda: arr(0.2, 0.2))
    bounds: np.ndarray = field(default_factory=lambda: const([[0, 3.5], [0, 2.5], [-0.5, 0.5], [-0.5, 0.5]]))
    loc_dims: tuple = (0, 1)
    goal_center: np.ndarray = field(default_factory=lambda: arr(3.05, 1.3))
    ig_actions: np.ndarray = field(default_factory=lambda: eight_directions(0.2))

    def __post_init__(self):
        if self.scenario not in _SCENARIOS:
            raise InvalidParameterError(
                f"space: unknown scenario {self.scenario!r}; valid: {', '.join(_SCENARIOS)}")
        a = self.a_max
        object.__setattr__(self, "u_low", arr(-a, -a))
        object.__setattr__(self, "u_high", arr(a, a))
        object.__setattr__(self, "ig_actions", const(eight_directions(a)))
        object.__setattr__(self, "bounds", const([[0, self.width], [0, self.height], [-0.5, 0.5], [-0.5, 0.5]]))
        g = _SCENARIOS[self.scenario]["goal"]
        object.__setattr__(self, "goal_center", arr(0.5 * (g[0] + g[1]), 0.5 * (g[2] + g[3])))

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
        f = np.zeros_like(X)
        f[:, 0:2] = X[:, 2:4]
        return f

    def input_matrix(self, X):
        return np.broadcast_to(self.G, (X.shape[0], 4, 2)).copy()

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
        ll = binary_loglik(float(z[0]), self.bump(X), self.p_false)
        ll = ll + gaussian_loglik(z[1], X[:, 2], self.mocap_noise)
        return ll + gaussian_loglik(z[2], X[:, 3], self.mocap_noise)

    # -------------------------------------------------------------- sets
    def _position_field(self, P):
        k = self.smooth_k
        boxes = []
        for x0, x1, y0, y1 in _SCENARIOS[self.scenario]["avoid"]:
            faces = [geo.affine(P, np.array([-1.0, 0.0]), x0), geo.affine(P, np.array([1.0, 0.0]), -x1),
                     geo.affine(P, np.array([0.0, -1.0]), y0), geo.affine(P, np.array([0.0, 1.0]), -y1)]
            boxes.append(geo.smooth_max(faces, k))
        return boxes[0] if len(boxes) == 1 else geo.smooth_min(boxes, k)

    def _position_h(self, P):
        k = self.smooth_k
        hs = []
        for x0, x1, y0, y1 in _SCENARIOS[self.scenario]["avoid"]:
            F = np.stack([x0 - P[:, 0], P[:, 0] - x1, y0 - P[:, 1], P[:, 1] - y1], axis=1)
            hs.append(np.logaddexp.reduce(k * F, axis=1) / k - np.log(4.0) / k)
        if len(hs) == 1:
            return hs[0]
        return -np.logaddexp.reduce(-k * np.stack(hs, axis=1), axis=1) / k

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
        return geo.smooth_min([now, ahead], self.smooth_k)

    def barrier(self, X):
        k = self.smooth_k
        a = self._position_h(X[:, 0:2])
        b = self._position_h(X[:, 0:2] + self.lookahead * X[:, 2:4])
        return -np.logaddexp(-k * a, -k * b) / k

    def barrier_grad(self, X):
        return self._field(X).grad

    def barrier_hess(self, X):
        return self._field(X).hess

    def barrier_all(self, X):
        return self._field(X)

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
    def sample_initial(self, N, rng):
        x0, x1, y0, y1 = _SCENARIOS[self.scenario]["init"]
        P = uniform_box(N, [x0, y0], [x1, y1], rng)
        V = np.clip(self.init_speed_std * rng.standard_normal((N, 2)), -0.5, 0.5)
        return np.hstack([P, V])

    def initial_state(self, rng):
        return self.sample_initial(1, rng)[0]
