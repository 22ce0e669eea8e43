"""Constrained Lightdark (Section "Simulation Setup"; constants from the authors' baselines).

1-D robot ``dx = u dt + 0.01 dW``; measurements at 5 Hz ``z ~ N(x, sigma(x)^2)`` with
``sigma(x) = |x - 10| / sqrt(2) + 1e-4`` (most accurate right at the unsafe boundary);
goal ``|x| < 1``; avoid set ``x >= 10`` with barrier ``h = 10 - x``; ``x0 ~ U(-10, 10)``.

Choices the paper leaves open (documented in the README):
* ``eps = 0.5``: the localisation ball (radius eps around the mean) must fit in the goal
  ``|x| < 1`` with slack for the mean to settle; ``delta_l = 0.01`` (1 - delta_l = 0.99).
* ``horizon = 10 s`` (50 measurements; the MCTS comparison runs 100 steps of 0.1 s), ``dt = 0.02`` (50 Hz safety filter), N = 1000
  particles (the outer filter size of the MCTS comparison).
* reference gain 1 /s (u = -mean, saturated at |u| <= 10).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ._common import arr, const, gaussian_loglik, uniform_box


@dataclass(frozen=True, eq=False)
class Lightdark:
    name: str = "lightdark"
    n: int = 1
    m: int = 1
    dt: float = 0.02
    meas_period: float = 0.2
    ig_period: float = 0.2
    horizon: float = 10.0
    n_particles: int = 1000
    process_noise: float = 0.01          #: diffusion of dx = u dt + s dW
    light: float = 10.0                  #: where measurements are exact (and the unsafe boundary)
    noise_floor: float = 1e-4
    goal_radius: float = 1.0
    eps: float = 0.5
    delta_l: float = 0.01
    delta_a_bar: float = 0.01            #: per-interval safety 0.99 (paper)
    u_max: float = 10.0
    ref_gain: float = 1.0
    init_low: float = -10.0
    init_high: float = 10.0
    u_low: np.ndarray = field(default_factory=lambda: arr(-10.0))
    u_high: np.ndarray = field(default_factory=lambda: arr(10.0))
    bounds: np.ndarray = field(default_factory=lambda: const([[-15.0, 15.0]]))
    loc_dims: tuple = (0,)
    goal_center: np.ndarray = field(default_factory=lambda: arr(0.0))
    ig_actions: np.ndarray = field(default_factory=lambda: const(np.linspace(-10, 10, 7)[:, None]))

    def __post_init__(self):
        object.__setattr__(self, "u_low", arr(-self.u_max))
        object.__setattr__(self, "u_high", arr(self.u_max))
        object.__setattr__(self, "ig_actions", const(np.linspace(-self.u_max, self.u_max, 7)[:, None]))

    @property
    def sigma(self) -> np.ndarray:
        return np.array([[self.process_noise]])

    @property
    def G(self) -> np.ndarray:
        return np.eye(1)

    def obs_std(self, X: np.ndarray) -> np.ndarray:
        return np.abs(X[:, 0] - self.light) / math.sqrt(2.0) + self.noise_floor

    def drift(self, X):
        return np.zeros_like(X)

    def input_matrix(self, X):
        return np.ones((X.shape[0], 1, 1))

    def measure(self, X, rng):
        return (X[:, 0] + self.obs_std(X) * rng.standard_normal(X.shape[0]))[:, None]

    def log_likelihood(self, z, X):
        return gaussian_loglik(float(z[0]), X[:, 0], self.obs_std(X))

    def barrier(self, X):
        return self.light - X[:, 0]

    def barrier_grad(self, X):
        return -np.ones_like(X)

    def barrier_hess(self, X):
        return np.zeros((X.shape[0], 1, 1))

    def in_goal(self, X):
        return np.abs(X[:, 0]) < self.goal_radius

    def goal_margin(self, X):
        return self.goal_radius - np.abs(X[:, 0])

    def in_unsafe(self, X):
        return X[:, 0] >= self.light

    def constrain(self, X):
        return X

    def sample_initial(self, N, rng):
        return uniform_box(N, [self.init_low], [self.init_high], rng)

    def initial_state(self, rng):
        return self.sample_initial(1, rng)[0]
