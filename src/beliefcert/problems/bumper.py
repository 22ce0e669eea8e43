"""Constrained Bumper: localise by bumping into walls (Section "Simulation Setup").

The paper gives the dynamics (as Antenna: ``dx = u dt + 0.04 dW``), the sensor (binary
contact, wrong with probability 0.01), walls that stop the robot, a circular avoid region with
``h = ||x - O|| - r_O``, 5 Hz measurements and a 10 s timeout; the geometry is not published.
Our map, chosen so that the paper's qualitative behaviour holds (anchors note):

* room [0, 4] x [0, 3] m with a solid notch [3.2, 4] x [0, 1.2] in the lower-right corner, so
  the "right wall" is at x = 4 above y = 1.2 and at x = 3.2 below it: a right-wall bump from a
  vertically uncertain belief leaves a bimodal belief (Fig. ConflictRes);
* initial belief uniform over [0.4, 2.4] x [0.4, 2.0] (the true state is drawn from it);
* goal disc centre (3.5, 2.55), radius 0.5, near the top wall, so the robot can localise
  horizontally on the left wall and vertically on the top wall on its way (Fig. ComparisonSC);
* avoid disc O = (2.9, 1.8), r_O = 0.35, next to the straight line from the initial belief
  to the goal, so the filter must act from the start (per-interval safety 0.9, the paper's
  choice "because the robot would not move otherwise");
* contact: the position lies within ``contact_tol`` of a wall (walls clip the motion, so a
  robot pushing into a wall stays in contact); speed 1 m/s (paths of 3-8 m in 10 s).
* eps = 0.3 (the ball must fit the goal disc), delta_l = 0.01, N = 1000, dt = 0.02.  With the
  paper's process noise 0.04, a belief localised to eps = 0.15 at 99 % spreads out of the
  ball within about 1.5 s of motion, so a BCLF trained for eps = 0.15 kept returning to the
  bottom-left corner to re-localise and never reached the goal (0 of 100 episodes); with eps =
  0.3 and the goal radius 0.5 the localisation survives the way to the goal (measured below).
* ``ig_hysteresis = 0.15`` m (`beliefcert.control.lyapunov.RelocalizationGate`): after
  localisation the BCLF constraint stays off until the conformal radius exceeds eps + 0.15 =
  0.45 m (about 8 s of diffusion).  Even at eps = 0.3 the radius leaves the ball on the way
  from the informative walls to the goal, and the per-step rule of Eq. LyapControl sends the
  robot back to a wall: 30 episodes (seed 1000) of ``ours`` (eta = 1) succeeded in 0.63 with
  margin 0, 0.77 with 0.05, 1.00 with 0.15 and 0.3; ``sc`` 1.00 with 0.15.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import geometry as geo
from ..spec import EnvSpec
from ..problem import (derived, finish_parameters, fixed, identity, init_parameters,
                       int_param, nonnegative, positive, probability, real_param, require)
from ._common import arr, binary_loglik, const, eight_directions, uniform_box


@dataclass(frozen=True, eq=False)
class Bumper(geo.GeometricBarrier):
    """Constrained Bumper.  Every field's valid values are declared with it (`Param`);
    ``u_low``, ``u_high``, ``ig_actions`` are derived from ``speed``, ``bounds`` from
    ``width``, ``height`` and ``goal_center`` from ``goal_x``, ``goal_y`` (overrides of
    derived fields are refused naming those)."""

    name: str = identity("bumper")
    n: int = fixed(2)
    m: int = fixed(2)
    dt: float = positive(0.02)
    meas_period: float = positive(0.2)
    ig_period: float = positive(0.2)
    horizon: float = positive(10.0)
    n_particles: int = int_param(1000, 1)
    process_noise: float = nonnegative(0.04)
    width: float = positive(4.0)              #: the room is [0, width] x [0, height]
    height: float = positive(3.0)
    notch_x: float = positive(3.2)            #: the notch occupies [notch_x, width] x [0, notch_y]
    notch_y: float = positive(1.2)            #: (0 < notch_x < width, 0 < notch_y < height)
    contact_tol: float = nonnegative(0.01)
    p_false: float = probability(0.01, closed_low=True)   #: probability of a wrong bump reading, [0, 1)
    obstacle_x: float = real_param(2.9)
    obstacle_y: float = real_param(1.8)
    obstacle_r: float = positive(0.35)
    goal_x: float = real_param(3.5)
    goal_y: float = real_param(2.55)
    goal_radius: float = positive(0.5)
    init_x0: float = real_param(0.4)          #: initial belief box [init_x0, init_x1] x [init_y0, init_y1]
    init_x1: float = real_param(2.4)          #: inside the room
    init_y0: float = real_param(0.4)
    init_y1: float = real_param(2.0)
    eps: float = positive(0.3)
    delta_l: float = probability(0.01)
    delta_a_bar: float = probability(0.1)     #: per-interval safety 0.9 (paper)
    ig_hysteresis: float = nonnegative(0.15, inf_ok=True)   #: BCLF relocalisation margin (m), module doc
    speed: float = positive(1.0)              #: input bound per axis (m/s)
    ref_gain: float = nonnegative(1.0)
    #: (-speed, -speed) -- derived from speed
    u_low: np.ndarray = derived(lambda: arr(-1.0, -1.0), "speed")
    #: (speed, speed) -- derived from speed
    u_high: np.ndarray = derived(lambda: arr(1.0, 1.0), "speed")
    #: [[0, width], [0, height]] -- derived from width, height
    bounds: np.ndarray = derived(lambda: const([[0.0, 4.0], [0.0, 3.0]]), "width", "height")
    loc_dims: tuple = fixed((0, 1))
    #: (goal_x, goal_y) -- derived from goal_x, goal_y
    goal_center: np.ndarray = derived(lambda: arr(3.5, 2.55), "goal_x", "goal_y")
    #: standing still and the 8 compass moves at speed -- derived from speed
    ig_actions: np.ndarray = derived(lambda: eight_directions(1.0), "speed")

    def __post_init__(self):
        init_parameters(self)
        s = self.speed
        object.__setattr__(self, "u_low", arr(-s, -s))
        object.__setattr__(self, "u_high", arr(s, s))
        object.__setattr__(self, "bounds", const([[0.0, self.width], [0.0, self.height]]))
        object.__setattr__(self, "goal_center", arr(self.goal_x, self.goal_y))
        object.__setattr__(self, "ig_actions", const(eight_directions(s)))
        finish_parameters(self, self._relations)

    def _relations(self):
        require(self, self.notch_x < self.width, "notch_x", self.notch_x, f"< width ({self.width})")
        require(self, self.notch_y < self.height, "notch_y", self.notch_y, f"< height ({self.height})")
        require(self, 0 <= self.init_x0 < self.init_x1 <= self.width, "[init_x0, init_x1]",
                [self.init_x0, self.init_x1], f"an interval inside [0, width = {self.width}]")
        require(self, 0 <= self.init_y0 < self.init_y1 <= self.height, "[init_y0, init_y1]",
                [self.init_y0, self.init_y1], f"an interval inside [0, height = {self.height}]")

    @property
    def sigma(self):
        return self.process_noise * np.eye(2)

    @property
    def G(self):
        return np.eye(2)

    @property
    def obstacle(self) -> np.ndarray:
        return np.array([self.obstacle_x, self.obstacle_y])

    def drift(self, X):
        return np.zeros_like(X)

    def drift_matrix(self):
        """No drift (``F = 0``; `beliefcert.problem.DriftMatrix`)."""
        return np.zeros((self.n, self.n))

    def input_matrix(self, X):
        return np.broadcast_to(np.eye(2), (X.shape[0], 2, 2)).copy()

    def wall_distance(self, X) -> np.ndarray:
        """Distance to the nearest wall (outer walls and the notch faces)."""
        x, y = X[:, 0], X[:, 1]
        d = np.minimum(np.minimum(x, self.width - x), np.minimum(y, self.height - y))
        # notch faces: left face x = notch_x for y < notch_y, top face y = notch_y for x > notch_x
        dl = np.where(y <= self.notch_y, np.abs(self.notch_x - x), np.hypot(self.notch_x - x, y - self.notch_y))
        dt = np.where(x >= self.notch_x, np.abs(y - self.notch_y), np.hypot(self.notch_x - x, y - self.notch_y))
        return np.minimum(d, np.minimum(dl, dt))

    def contact(self, X) -> np.ndarray:
        return self.wall_distance(X) <= self.contact_tol

    def measure(self, X, rng):
        hit = self.contact(X)
        flip = rng.random(X.shape[0]) < self.p_false
        return (hit ^ flip).astype(float)[:, None]

    def log_likelihood(self, z, X):
        return binary_loglik(float(z[0]), self.contact(X), self.p_false)

    def barrier_geometry(self) -> geo.Node:
        """``h = ||x - O|| - r_O`` (the paper's Bumper barrier) as a geometry tree
        (`GeometricBarrier`: compiled barrier and BCBF fast paths, numpy reference)."""
        return geo.Disc(self.obstacle, self.obstacle_r)

    def in_goal(self, X):
        return self.goal_margin(X) > 0

    def goal_margin(self, X):
        return geo.disc_margin(X, self.goal_center, self.goal_radius)

    def in_unsafe(self, X):
        return self.barrier(X) < 0

    def constrain(self, X):
        """Walls stop the robot: clip into the room, then push out of the notch."""
        X = np.clip(X, [0.0, 0.0], [self.width, self.height])
        x, y = X[:, 0], X[:, 1]
        inside = (x > self.notch_x) & (y < self.notch_y)
        if inside.any():
            pen_x = x - self.notch_x           # push left by this much
            pen_y = self.notch_y - y           # or push up by this much
            left = inside & (pen_x <= pen_y)
            up = inside & ~left
            X = X.copy()
            X[left, 0] = self.notch_x
            X[up, 1] = self.notch_y
        return X

    def sample_initial(self, N, rng):
        return uniform_box(N, [self.init_x0, self.init_y0], [self.init_x1, self.init_y1], rng)

    # ------------------------------------------------------------------ declarations (beliefcert.spec)
    def train_config(self):
        """BCLF training: long horizon, so 3-step returns and 500-step target syncs (as Antenna)."""
        from ..learning.train import TrainConfig

        return TrainConfig(steps=120_000, n_steps=3, target_update_interval=500,
                           exploration_fraction=0.15)

    def map_decorations(self):
        from ..spec import Block

        return (Block(float(self.notch_x), 0.0, float(self.width - self.notch_x),
                      float(self.notch_y), "solid notch (wall)"),)

    def initial_state(self, rng):
        return self.sample_initial(1, rng)[0]


#: the registry entry (`beliefcert.spec.EnvSpec`; registered in `beliefcert.problems`)
SPEC = EnvSpec("bumper", Bumper,
               "Constrained Bumper: 2-D room, binary bump sensor (1% wrong), avoid disc")
