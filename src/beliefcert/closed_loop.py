"""The closed-loop step, written once: hold u, step the true state and the belief, measure.

One fine step of the loop (Eq. SDE, Eq. BeliefDynamics, DESIGN.md's data flow):

1. the true state takes an Euler-Maruyama step of the SDE under u (`em_step`: the problem's
   ``fused_step`` when it declares one, then the walls' ``constrain``) with its own noise;
2. every particle of the belief takes the same step under the same u (its own noise);
3. at every ``meas_period`` (counted in fine steps since the loop started) the sensor measures
   the true state and the belief is conditioned on the measurement (weighting + resampling).

`ClosedLoop` holds that state (true state, belief, fine-step counter, the generators of the
motion and of the measurement noise).  `beliefcert.simulate` calls `ClosedLoop.step` once per
fine step (the safety filter may change u at every fine step); `BeliefEnv` (the BCLF's RL
environment) calls `ClosedLoop.hold` with one BCLF input for a whole IG period.  The planners'
generic generative model has no belief and one observation per planning step; it shares the
held-input motion, `hold_state`.

The order of the random draws (motion, then the belief's propagation, then the measurement)
is part of the contract of a seed: the same seed gives the same episode.
"""
from __future__ import annotations

import numpy as np

from .problem import em_step, rate_steps


def hold_state(problem, X: np.ndarray, u: np.ndarray, n_fine: int,
               rng: np.random.Generator) -> np.ndarray:
    """``n_fine`` Euler-Maruyama steps of every row of X (N, n) under the held input u (the
    problem's fine ``dt``, walls after every step); a new array."""
    dt = problem.dt
    for _ in range(int(n_fine)):
        X = em_step(problem, X, u, dt, rng)
    return X


class ClosedLoop:
    """The true state and the belief of one episode, advanced together (see the module doc).

    ``rng_motion`` drives the true state's noise, ``rng_meas`` the sensor's (the belief draws
    from its own generator); the simulator passes two independent streams, `BeliefEnv` one
    generator for all three.  ``fine`` counts the fine steps taken so far."""

    def __init__(self, problem, x: np.ndarray, belief, rng_motion: np.random.Generator,
                 rng_meas: np.random.Generator, *, fine: int = 0):
        self.problem = problem
        self.x = np.asarray(x, dtype=float)
        self.belief = belief
        self.rng_motion = rng_motion
        self.rng_meas = rng_meas
        self.fine = int(fine)
        self.dt = float(problem.dt)
        self.k_meas = rate_steps(problem.meas_period, problem.dt, "meas_period")

    def step(self, u: np.ndarray) -> np.ndarray | None:
        """One fine step under u; returns the measurement when one was taken, else None."""
        p = self.problem
        self.x = em_step(p, self.x[None], u, self.dt, self.rng_motion)[0]
        self.belief.propagate(u, self.dt)
        self.fine += 1
        if self.fine % self.k_meas == 0:
            z = p.measure(self.x[None], self.rng_meas)[0]
            self.belief.update(z)
            return z
        return None

    def hold(self, u: np.ndarray, n_fine: int) -> int:
        """``n_fine`` fine steps with u held; returns the number of measurements taken."""
        n = 0
        for _ in range(int(n_fine)):
            n += self.step(u) is not None
        return n
