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
* ``ig_hysteresis = 0.5`` m (`beliefcert.control.lyapunov.RelocalizationGate`): after
  localisation the BCLF constraint stays off until ``R_eps > 0.5``, i.e. until the conformal
  radius exceeds eps + 0.5 = 1 m = the goal radius, where the eps-ball could not fit the goal
  even with the mean at its centre.  Why: in the dark (observation std 7 m at the goal) the
  99 % radius of a localised belief is set by its outermost ~10 particles and wanders around
  eps under resampling (measured: up to R_eps = +0.3 after the first localisation in 1 % of
  episodes), so under the per-step rule (margin 0) a fluctuation of a few centimetres on the
  way to the goal, or while the mean settles to ``|mean| <= eps``, sent the robot back to the
  light and the episode timed out.  Tuning seeds 6000, 6100, 6200, 6300 (400 episodes of
  ``ours``): success 0.9725 at margin 0, 0.99 at 0.3, 0.995 at 0.5 and at inf (the two
  failures left are avoid failures before the first localisation); docs/bclf.md.
* ``roughening = 0.25`` (`beliefcert.resampling.roughen`, applied by `ParticleBelief.update`
  after every resampling): each particle is jittered by N(0, (0.25 h_opt sd)^2), sd the
  particles' spread and h_opt = 0.266 the regularised particle filter's optimal bandwidth for
  N = 1000 in 1-D (Musso et al. 2001), i.e. 6.7 % of the spread.  Why: with process noise
  0.01 m / sqrt(s) the copies of a resampled particle stay together, the bootstrap filter
  loses the posterior's tails (a measurement far in its tail, e.g. -3.7 sd at the first one,
  leaves no particle within 0.9 m of the true state), cannot regrow them, and then
  "localises" next to the light metres from the true state: every one of the 9 filter
  failures of 1400 tuning episodes (seeds 6000-6900).  Against a 50,000-particle reference
  filter on the same 200 logged episodes the median spread ratio was 0.996 (p10 0.90) without
  roughening, 1.02 (p10 0.97) at 0.25, 1.07 (p10 1.02) at 0.5; closed loop ``ours``, the
  same 1400 episodes: success 0.9929 without, 0.9986 with 0.25 (docs/bclf.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import geometry as geo
from ..spec import EnvSpec
from ..problem import (array_param, derived, finish_parameters, fixed, identity, init_parameters,
                       int_param, nonnegative, positive, probability, real_param, require)
from ._common import arr, const, gaussian_loglik, uniform_box


@dataclass(frozen=True, eq=False)
class Lightdark(geo.GeometricBarrier):
    """Constrained Lightdark.  Every field's valid values are declared with it (`Param`,
    `beliefcert.problem`) and checked on construction and override; ``u_low``, ``u_high`` and
    ``ig_actions`` are derived from ``u_max`` (an override is refused: set ``u_max``)."""

    name: str = identity("lightdark")
    n: int = fixed(1)
    m: int = fixed(1)
    dt: float = positive(0.02)
    meas_period: float = positive(0.2)
    ig_period: float = positive(0.2)
    horizon: float = positive(10.0)
    n_particles: int = int_param(1000, 1)
    process_noise: float = nonnegative(0.01)   #: diffusion of dx = u dt + s dW, >= 0
    light: float = real_param(10.0)            #: where measurements are exact (and the unsafe boundary)
    noise_floor: float = positive(1e-4)        #: > 0: the observation std at x = light
    goal_radius: float = positive(1.0)
    eps: float = positive(0.5)
    delta_l: float = probability(0.01)
    delta_a_bar: float = probability(0.01)     #: per-interval safety 0.99 (paper)
    ig_hysteresis: float = nonnegative(0.5, inf_ok=True)   #: BCLF relocalisation margin (m; inf: never), module doc
    roughening: float = nonnegative(0.25)      #: filter roughening after resampling (x the optimal bandwidth), module doc
    u_max: float = positive(10.0)              #: input bound |u| <= u_max (> 0)
    ref_gain: float = nonnegative(1.0)
    init_low: float = real_param(-10.0)        #: initial belief U(init_low, init_high) inside bounds
    init_high: float = real_param(10.0)
    #: (-u_max,) -- derived from u_max
    u_low: np.ndarray = derived(lambda: arr(-10.0), "u_max")
    #: (u_max,) -- derived from u_max
    u_high: np.ndarray = derived(lambda: arr(10.0), "u_max")
    #: (1, 2) workspace box used for normalisation and plots, lower < upper
    bounds: np.ndarray = array_param(lambda: const([[-15.0, 15.0]]), ("n", 2))
    loc_dims: tuple = fixed((0,))
    #: (1,) target of the reference controller
    goal_center: np.ndarray = array_param(lambda: arr(0.0), ("L",))
    #: 7 inputs evenly spaced in [-u_max, u_max] -- derived from u_max
    ig_actions: np.ndarray = derived(lambda: const(np.linspace(-10, 10, 7)[:, None]), "u_max")

    def __post_init__(self):
        init_parameters(self)
        object.__setattr__(self, "u_low", arr(-self.u_max))
        object.__setattr__(self, "u_high", arr(self.u_max))
        object.__setattr__(self, "ig_actions", const(np.linspace(-self.u_max, self.u_max, 7)[:, None]))
        finish_parameters(self, self._relations)

    def _relations(self):
        b = self.bounds[0]
        require(self, self.init_low < self.init_high, "init_low", self.init_low,
                f"< init_high ({self.init_high})")
        require(self, b[0] <= self.init_low and self.init_high <= b[1], "[init_low, init_high]",
                [self.init_low, self.init_high], f"inside bounds {b.tolist()}")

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

    def drift_matrix(self):
        """No drift (``F = 0``; `beliefcert.problem.DriftMatrix`)."""
        return np.zeros((self.n, self.n))

    def input_matrix(self, X):
        return np.ones((X.shape[0], 1, 1))

    def measure(self, X, rng):
        return (X[:, 0] + self.obs_std(X) * rng.standard_normal(X.shape[0]))[:, None]

    def log_likelihood(self, z, X):
        return gaussian_loglik(float(z[0]), X[:, 0], self.obs_std(X))

    def barrier_geometry(self) -> geo.Node:
        """``h = light - x`` (a half-line) as a geometry tree (`GeometricBarrier`)."""
        return geo.Affine([-1.0], self.light)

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

    # ------------------------------------------------------------------ declarations (beliefcert.spec)
    def train_config(self):
        """BCLF training (Section "Simulation Setup": a 3 x 128 Q head for Lightdark)."""
        from ..learning.train import TrainConfig

        return TrainConfig(head_hidden=(128, 128, 128), steps=120_000)

    def map_decorations(self):
        """The measurement noise std sigma(x) over the line (where the light is)."""
        from ..spec import Curve1D

        return (Curve1D(self.obs_std, "measurement noise std sigma(x)", "sigma(x) [m]"),)

    # ------------------------------------------------------------------ MCTS baselines
    def planner_settings(self):
        """The paper's MCTS comparison (Jamgochian et al.'s Lightdark; `beliefcert.planners`):
        moves {-10, -5, -1, 0, 1, 5, 10} with 0 the stop action, -1 per move, gamma 0.95,
        budget 0.5, 1e4 queries of depth 10 on a 1000-particle outer filter."""
        from ..planners.settings import PlannerSettings

        return PlannerSettings(
            actions=const([[-10.0], [-5.0], [-1.0], [0.0], [1.0], [5.0], [10.0]]), stop=3,
            step_penalty=1.0, w_dist=1.0, r_goal=100.0, r_fail=-100.0, goal_terminal=False,
            gamma=0.95, budget=0.5, queries=10_000, depth=10, n_particles=1000,
            leaf={"cpomcpow": "true-cost", "cpft-dpw": "heuristic"})

    def planner_kernel(self):
        """The compiled Lightdark generative model (agrees with the generic one; tests)."""
        from ..planners.generative import KIND_LIGHTDARK
        from ..planners.settings import PlannerKernel

        return PlannerKernel(KIND_LIGHTDARK, float(self.process_noise),
                             (float(self.light), float(self.noise_floor), float(self.goal_radius)))


#: the registry entry (`beliefcert.spec.EnvSpec`; registered in `beliefcert.problems`)
SPEC = EnvSpec("lightdark", Lightdark,
               "Constrained Lightdark: 1-D, noise grows away from x = 10, unsafe x >= 10")
