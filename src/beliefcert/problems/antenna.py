"""Constrained Antenna (Section "Simulation Setup"; constants from the authors' baselines).

2-D single integrator ``dx = u dt + 0.04 dW``; range measurement to the antenna at
``a = (0, 0.8)``: ``z ~ N(||p - a||, sigma^2)`` with ``sigma = ||p - a|| + 1e-4`` (noise grows
with distance, so the belief becomes ring-shaped and highly non-Gaussian); goal disc centre
(1.8, 0) radius 0.2; avoid set ``x >= 1 and |y| >= 0.3`` (a wall with a corridor |y| < 0.3
that leads to the goal); ``x0 ~ U([-1, 1]^2)``.

Barrier: the smooth over-approximation of the avoid set with the smooth min / max operators
of Molnar & Ames (see `beliefcert.geometry`):
``h = smax(1 - x, smin(0.3 - y, 0.3 + y))`` with sharpness k; since both operators
under-estimate the exact max/min, ``h <= h_exact`` and ``{h < 0}`` contains the avoid set.

Choices the paper leaves open: 50 Hz range measurements (``meas_period = 0.02``, one per
simulation step; information gathering still decides at 5 Hz), dt = 0.02, speed 1 m/s per
axis (the MCTS moves are steps of 0.1 per 0.1 s), eps = 0.1 (the ball must fit the goal disc
of radius 0.2), delta_l = 0.01, horizon 10 s (as the MCTS runs: 100 steps of 0.1 s), N = 1000, smooth-operator sharpness k = 40 (band of over-approximation log(2)/k = 1.7 cm: with k = 20 more than 1 % of the initial particles fell in the band, so the first interval could not be certified).

Why 50 Hz: the range noise equals the range (100 % relative noise), so one measurement carries
Fisher information 3 / r^2 about r and nothing about the bearing.  At 5 Hz an oracle that
drives straight to the antenna localised (eps = 0.1) in only 42 % of 10-s episodes and a greedy
belief policy in 12 %; at 50 Hz the oracle localises in 100 % (6 IG steps on average) and the
greedy policy in 97.5 % (40 episodes each, `BeliefEnv`).  Three DQN runs at 5 Hz learnt nothing.

Why ``ig_hysteresis = 0.3``: the goal lies in the dark (at 1.9 m from the antenna the range
noise is 1.9 m), so after localisation the conformal radius only grows, as
``sqrt(eps^2 + (3.03 * 0.04)^2 T)``: about 0.2 m on arrival at the goal 2 s later and 0.35 m
after 8 s.  With the per-step rule of Eq. LyapControl (``R_eps > 0`` => gather information)
the robot turns back to the antenna as soon as it leaves it, for ever.  The
controllers therefore keep following the reference after localisation until the radius exceeds
``eps + 0.3`` = 0.4 m (`beliefcert.control.lyapunov.RelocalizationGate`; ``--opt relocalize=0``
restores the per-step rule).

Why ``departure_slack = 0.5`` and ``ref_gain = 3`` (issue 10 item 7): at the goal the range
noise is 1.9 m, so after localising a parked robot's error across the antenna-goal direction
grows as ``0.04 sqrt(t)`` unobserved and the true state drifts out of the 0.2 m disc before
t = 10 s (`ours` 0.80-0.86 with a first localisation at about 3 s).  Next to the antenna a
moving robot keeps both coordinates observed, so the BCLF controllers *hold*
(`beliefcert.control.lyapunov.DepartureRule`: the greedy BCLF input until ``t + tau + 0.5 s``
reaches the horizon, tau the reference's noise-free travel time) and then drive to the goal;
a reference with gain 3 instead of 1 (still saturated at 1 m/s per axis) arrives without the
long exponential tail of gain 1, which shortens the unobserved time further.  Tuning seeds
6000-6400 (100 episodes each; docs/bclf.md): `ours` 0.80-0.86 without the rule; gain 3 alone
0.85; gain 1 with the rule 0.885 (slack 0.5) / 0.91 (1.5); gain 3 with the rule: slack 0
0.445 (arrives at the horizon), 0.25 0.985, **0.5 0.9825 (400 episodes)**, 1.0 0.9775, 1.5
0.955; gain 2 / 5 at 0.5: 0.99 / 0.995.  The gain is the reference controller's, so `u_ref`,
`u_ref+BCBF` and `u_ref+BCLF` use it too (the table cells were recomputed).

Why ``cbf_gamma = 8000`` (the BCBF's ``alpha_3(h) = gamma h``): the reciprocal-CBF row lets
h fall at most at ``gamma h^3`` (plus the Ito terms), so full speed (1 m/s) is allowed down to
``h = (1 / gamma)^(1/3)``.  With the library default gamma = 10 that distance is 0.46 m, wider
than the corridor half-width 0.3 m: every particle in or near the corridor throttled the
input, the initial belief (which touches the wall at x = 1) froze (the filter passed
(-0.27, 0.01) for a northward IG input) and 0 of 20 episodes of ``ours`` reached the goal.
gamma = 8000 puts that distance at 5 cm; ours reaches 0.65 / 0.85 of 20 episodes at gamma =
1000 / 10000 with avoid 1.00.  The guarantee (Theorem BCBFQP) holds for any class-kappa alpha_3.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import geometry as geo
from ..spec import EnvSpec
from ..problem import (array_param, derived, finish_parameters, fixed, identity, init_parameters,
                       int_param, nonnegative, positive, probability, real_param, require)
from ._common import arr, const, eight_directions, gaussian_loglik, uniform_box


@dataclass(frozen=True, eq=False)
class Antenna(geo.GeometricBarrier):
    """Constrained Antenna.  Every field's valid values are declared with it (`Param`);
    ``u_low``, ``u_high``, ``ig_actions`` are derived from ``speed`` and ``goal_center`` from
    ``goal_x``, ``goal_y`` (overrides of derived fields are refused naming those)."""

    name: str = identity("antenna")
    n: int = fixed(2)
    m: int = fixed(2)
    dt: float = positive(0.02)
    meas_period: float = positive(0.02)       #: 50 Hz range sensor (see the module doc)
    ig_period: float = positive(0.2)
    horizon: float = positive(10.0)
    n_particles: int = int_param(1000, 1)
    process_noise: float = nonnegative(0.04)
    antenna_x: float = real_param(0.0)
    antenna_y: float = real_param(0.8)
    noise_floor: float = positive(1e-4)       #: > 0: the range noise std at the antenna
    wall_x: float = real_param(1.0)           #: the avoid set starts at x >= wall_x ...
    corridor_half: float = positive(0.3)      #: ... outside the corridor |y| < corridor_half
    goal_x: float = real_param(1.8)
    goal_y: float = real_param(0.0)
    goal_radius: float = positive(0.2)
    smooth_k: float = positive(40.0)          #: sharpness of the smooth min / max (1/m), > 0
    eps: float = positive(0.1)
    delta_l: float = probability(0.01)
    delta_a_bar: float = probability(0.01)
    cbf_gamma: float = positive(8000.0)       #: alpha_3(h) = cbf_gamma h of the BCBF (see the module doc)
    ig_hysteresis: float = nonnegative(0.3, inf_ok=True)   #: BCLF relocalisation margin (m; inf: never), module doc
    departure_slack: float = nonnegative(0.5, inf_ok=True)   #: DepartureRule slack (s; inf: off), module doc
    speed: float = positive(1.0)              #: input bound per axis (m/s)
    ref_gain: float = nonnegative(3.0)         #: u_ref = 3 (goal - mean), saturated; module doc
    #: (-speed, -speed) -- derived from speed
    u_low: np.ndarray = derived(lambda: arr(-1.0, -1.0), "speed")
    #: (speed, speed) -- derived from speed
    u_high: np.ndarray = derived(lambda: arr(1.0, 1.0), "speed")
    #: (2, 2) workspace box used for normalisation and plots, lower < upper
    bounds: np.ndarray = array_param(lambda: const([[-1.5, 2.5], [-1.5, 1.5]]), ("n", 2))
    loc_dims: tuple = fixed((0, 1))
    #: (goal_x, goal_y) -- derived from goal_x, goal_y
    goal_center: np.ndarray = derived(lambda: arr(1.8, 0.0), "goal_x", "goal_y")
    #: standing still and the 8 compass moves at speed -- derived from speed
    ig_actions: np.ndarray = derived(lambda: eight_directions(1.0), "speed")

    def __post_init__(self):
        init_parameters(self)
        s = self.speed
        object.__setattr__(self, "u_low", arr(-s, -s))
        object.__setattr__(self, "u_high", arr(s, s))
        object.__setattr__(self, "goal_center", arr(self.goal_x, self.goal_y))
        object.__setattr__(self, "ig_actions", const(eight_directions(s)))
        finish_parameters(self, self._relations)

    def _relations(self):
        b = self.bounds
        require(self, bool(np.all(b[:, 0] <= -1.0) and np.all(b[:, 1] >= 1.0)), "bounds", b.tolist(),
                "a box containing the initial belief [-1, 1]^2")

    @property
    def sigma(self):
        return self.process_noise * np.eye(2)

    @property
    def G(self):
        return np.eye(2)

    def _range(self, X):
        return np.hypot(X[:, 0] - self.antenna_x, X[:, 1] - self.antenna_y)

    def drift(self, X):
        return np.zeros_like(X)

    def drift_matrix(self):
        """No drift (``F = 0``; `beliefcert.problem.DriftMatrix`)."""
        return np.zeros((self.n, self.n))

    def input_matrix(self, X):
        return np.broadcast_to(np.eye(2), (X.shape[0], 2, 2)).copy()

    def measure(self, X, rng):
        r = self._range(X)
        return (r + (r + self.noise_floor) * rng.standard_normal(X.shape[0]))[:, None]

    def log_likelihood(self, z, X):
        r = self._range(X)
        return gaussian_loglik(float(z[0]), r, r + self.noise_floor)

    def measure_batch(self, X, rngs):
        """`measure` of each row X[b] with its own generator rngs[b] (`problem.MeasureBatch`,
        the batched training environment's B episodes): one range computation for all rows and
        one normal per generator, the numbers of the one-row calls."""
        r = self._range(X)
        w = np.array([g.standard_normal() for g in rngs], dtype=float)
        return (r + (r + self.noise_floor) * w)[:, None]

    def log_likelihood_batch(self, Z, X):
        """`log_likelihood` of each belief X[b] (X (B, N, 2)) of its measurement Z[b]
        (`problem.LogLikelihoodBatch`): the same elementwise numpy on the stacked particles,
        so the per-belief numbers bit for bit, in one pass (with `measure_batch`, 16 beliefs
        of 1000 particles: 0.45 instead of 0.68 ms of CPU per measurement instant; ``np.hypot``
        is most of what is left)."""
        r = np.hypot(X[..., 0] - self.antenna_x, X[..., 1] - self.antenna_y)
        return gaussian_loglik(np.asarray(Z, dtype=float)[:, :1], r, r + self.noise_floor)

    def barrier_geometry(self) -> geo.Node:
        """``smax(1 - x, smin(0.3 - y, 0.3 + y))`` as a geometry tree: `GeometricBarrier` gives
        the compiled ``barrier``, ``barrier_with_trace``, ``barrier_all`` and the numpy
        ``barrier_grad`` / ``barrier_hess`` (the reference) from it."""
        k = self.smooth_k
        wall = geo.Affine([-1.0, 0.0], self.wall_x)               # wall_x - x
        up = geo.Affine([0.0, -1.0], self.corridor_half)          # 0.3 - y
        down = geo.Affine([0.0, 1.0], self.corridor_half)         # 0.3 + y
        return geo.SmoothMax([wall, geo.SmoothMin([up, down], k)], k)

    def in_goal(self, X):
        return self.goal_margin(X) > 0

    def goal_margin(self, X):
        return geo.disc_margin(X, self.goal_center, self.goal_radius)

    def in_unsafe(self, X):
        return (X[:, 0] >= self.wall_x) & (np.abs(X[:, 1]) >= self.corridor_half)

    def constrain(self, X):
        return X

    def sample_initial(self, N, rng):
        return uniform_box(N, [-1.0, -1.0], [1.0, 1.0], rng)

    def initial_state(self, rng):
        return self.sample_initial(1, rng)[0]

    # ------------------------------------------------------------------ declarations (beliefcert.spec)
    def train_config(self):
        """BCLF training: a long-horizon problem (episodes rarely terminate early), so 3-step
        returns and more frequent target syncs propagate values ~5x faster per step (1-step
        targets with a 1000-step sync contract the value error by only gamma = 0.99 per sync;
        antenna v1 did not learn in 60k steps); random exploration localises in ~10 % of the
        episodes and three unguided runs (5 Hz) learnt nothing, so half of the exploratory
        actions follow the range-descent guide (`beliefcert.learning.guides`)."""
        from ..learning.train import TrainConfig

        return TrainConfig(steps=120_000, n_steps=3, target_update_interval=500,
                           exploration_fraction=0.15, guide="range-descent")

    def map_decorations(self):
        from ..spec import Marker

        return (Marker(float(self.antenna_x), float(self.antenna_y), "antenna"),)

    # ------------------------------------------------------------------ MCTS baselines
    def planner_settings(self):
        """The paper's MCTS comparison (Jamgochian et al.'s Antenna; `beliefcert.planners`):
        moves {-1, 0, 1}^2 x speed with (0, 0) the stop action, -10 per move, +100 on entering
        the goal, gamma 0.99, budget 0, 1e3 queries of depth 20 on a 10000-particle outer
        filter, random rollouts."""
        from ..planners.settings import PlannerSettings

        grid = np.array([(i, j) for i in (-1.0, 0.0, 1.0) for j in (-1.0, 0.0, 1.0)]) * float(self.speed)
        return PlannerSettings(
            actions=const(grid), stop=4, step_penalty=10.0, w_dist=1.0, r_goal=100.0,
            r_fail=-100.0, goal_terminal=True, gamma=0.99, budget=0.0, queries=1_000, depth=20,
            n_particles=10_000, leaf={"cpomcpow": "random", "cpft-dpw": "random"})

    def unsafe_depth(self, X):
        """Penetration depth into the (exact) avoid set, for the planners' ``cost="depth"``."""
        d = np.minimum(X[:, 0] - self.wall_x, np.abs(X[:, 1]) - self.corridor_half)
        return np.maximum(d, 0.0)

    def planner_kernel(self):
        """The compiled Antenna generative model (agrees with the generic one; tests)."""
        from ..planners.generative import KIND_ANTENNA
        from ..planners.settings import PlannerKernel

        return PlannerKernel(KIND_ANTENNA, float(self.process_noise), (
            float(self.antenna_x), float(self.antenna_y), float(self.noise_floor),
            float(self.wall_x), float(self.corridor_half), float(self.goal_x),
            float(self.goal_y), float(self.goal_radius)))


#: the registry entry (`beliefcert.spec.EnvSpec`; registered in `beliefcert.problems`)
SPEC = EnvSpec("antenna", Antenna,
               "Constrained Antenna: 2-D, range to an antenna, wall with a corridor")
