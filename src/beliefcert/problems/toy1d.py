"""Example 1 of the paper: a 1-D robot with a binary sensing region (Fig. UQ).

``dx = u dt + 0.3 dW``, the robot moves right at u = 0.1 (the reference saturates at the input
bound 0.1), a perfect binary sensor reads ``z = 1`` iff ``|x| <= 0.1``, ``x0 ~ U(-1, 1)``,
N = 2000 particles, R_0.1 with 95 % confidence (delta_l = 0.05).

Example 1 has no reach-avoid task; to fit the contract we add (documented choices): a goal
interval [0.5, 1.1] (centre 0.8) to the right, an avoid set x >= 2 with h = 2 - x, 10 Hz
measurements, dt = 0.01, horizon 8 s, and by default the true initial state x0 = -0.5 so that
the robot enters the sensing region at about 4 s as in the figure (``x0_true = nan`` draws it
from the initial belief instead).  A perfect sensor can contradict every particle; the
belief then skips the update and counts a recovery (see `beliefcert.belief`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import geometry as geo
from ..spec import EnvSpec
from ..problem import (array_param, derived, finish_parameters, fixed, identity, init_parameters,
                       int_param, nonnegative, positive, probability, real_param, require)
from ._common import arr, const, uniform_box


@dataclass(frozen=True, eq=False)
class Toy1D(geo.GeometricBarrier):
    """Example 1.  Every field's valid values are declared with it (`Param`); ``u_low``,
    ``u_high``, ``ig_actions`` are derived from ``speed`` and ``goal_center`` from ``goal_lo``,
    ``goal_hi`` (overrides of derived fields are refused naming those)."""

    name: str = identity("toy1d")
    n: int = fixed(1)
    m: int = fixed(1)
    dt: float = positive(0.01)
    meas_period: float = positive(0.1)
    ig_period: float = positive(0.1)
    horizon: float = positive(8.0)
    n_particles: int = int_param(2000, 1)
    process_noise: float = nonnegative(0.3)
    sensing_half_width: float = nonnegative(0.1)
    speed: float = positive(0.1)              #: input bound |u| <= speed
    goal_lo: float = real_param(0.5)          #: goal interval [goal_lo, goal_hi], goal_lo < goal_hi
    goal_hi: float = real_param(1.1)
    unsafe_at: float = real_param(2.0)
    eps: float = positive(0.1)
    delta_l: float = probability(0.05)
    delta_a_bar: float = probability(0.05)
    ref_gain: float = nonnegative(10.0)
    x0_true: float = real_param(-0.5, nan_ok=True)   #: true initial state; nan: drawn from the belief
    #: (-speed,) -- derived from speed
    u_low: np.ndarray = derived(lambda: arr(-0.1), "speed")
    #: (speed,) -- derived from speed
    u_high: np.ndarray = derived(lambda: arr(0.1), "speed")
    #: (1, 2) workspace box (contains the initial belief [-1, 1])
    bounds: np.ndarray = array_param(lambda: const([[-2.5, 2.5]]), ("n", 2))
    loc_dims: tuple = fixed((0,))
    #: midpoint of the goal interval -- derived from goal_lo, goal_hi
    goal_center: np.ndarray = derived(lambda: arr(0.8), "goal_lo", "goal_hi")
    #: (-speed, 0, speed) -- derived from speed
    ig_actions: np.ndarray = derived(lambda: const([[-0.1], [0.0], [0.1]]), "speed")

    def __post_init__(self):
        init_parameters(self)
        s = self.speed
        object.__setattr__(self, "u_low", arr(-s))
        object.__setattr__(self, "u_high", arr(s))
        object.__setattr__(self, "goal_center", arr(0.5 * (self.goal_lo + self.goal_hi)))
        object.__setattr__(self, "ig_actions", const([[-s], [0.0], [s]]))
        finish_parameters(self, self._relations)

    def _relations(self):
        require(self, self.goal_lo < self.goal_hi, "goal_lo", self.goal_lo, f"< goal_hi ({self.goal_hi})")
        b = self.bounds[0]
        require(self, b[0] <= -1.0 and b[1] >= 1.0, "bounds", self.bounds.tolist(),
                "a box containing the initial belief [-1, 1]")

    @property
    def sigma(self):
        return np.array([[self.process_noise]])

    @property
    def G(self):
        return np.eye(1)

    def drift(self, X):
        return np.zeros_like(X)

    def drift_matrix(self):
        """No drift (``F = 0``; `beliefcert.problem.DriftMatrix`)."""
        return np.zeros((self.n, self.n))

    def input_matrix(self, X):
        return np.ones((X.shape[0], 1, 1))

    def sensed(self, X):
        return np.abs(X[:, 0]) <= self.sensing_half_width

    def measure(self, X, rng):
        return self.sensed(X).astype(float)[:, None]

    def log_likelihood(self, z, X):
        return np.where(self.sensed(X) == (float(z[0]) > 0.5), 0.0, -np.inf)

    def barrier_geometry(self) -> geo.Node:
        """``h = unsafe_at - x`` as a geometry tree (`GeometricBarrier`)."""
        return geo.Affine([-1.0], self.unsafe_at)

    def goal_margin(self, X):
        return np.minimum(X[:, 0] - self.goal_lo, self.goal_hi - X[:, 0])

    def in_goal(self, X):
        return self.goal_margin(X) > 0

    def in_unsafe(self, X):
        return X[:, 0] >= self.unsafe_at

    def constrain(self, X):
        return X

    def sample_initial(self, N, rng):
        return uniform_box(N, [-1.0], [1.0], rng)

    def initial_state(self, rng):
        if math.isnan(self.x0_true):
            return self.sample_initial(1, rng)[0]
        return np.array([self.x0_true])


#: the registry entry (`beliefcert.spec.EnvSpec`; registered in `beliefcert.problems`)
SPEC = EnvSpec("toy1d", Toy1D, "Example 1: 1-D robot, binary sensing region |x| <= 0.1 (Fig. UQ)")
