"""The RL problem on the belief dynamics whose value function is the BCLF (Eq. RL, Eq. reward).

One step of `BeliefEnv` is one step of the discrete-time belief system
Eq. discretebeliefdyn, ``b_{k+1} = Delta(b_bar_{k+1}, z_{k+1}) = F(b_k, u_k, w_k)``:

* the action selects one of the problem's discrete BCLF inputs ``ig_actions`` and holds it for
  one information-gathering period;
* the true state and every particle take the fine Euler-Maruyama steps of the simulator
  (``dt``, then the walls' ``constrain``), and at each measurement instant the belief is
  conditioned on a measurement of the true state (weighting + systematic resampling): the
  simulator's own closed-loop step, `beliefcert.closed_loop.ClosedLoop`, with u held;
* the reward is ``r(b_k, u_k) = -1 - R_eps(b_k)`` (Eq. reward), computed on the belief the
  action is taken in; since ``R_eps(b_k) > 0`` outside the goal set, ``r <= R_max = -1 < 0``
  as Theorems BCLF_value / FBCLF_value require;
* the goal set is ``{b : R_eps(b) <= 0}`` (Def. BCLF: the BCLF renders *localisation*
  attractive; reaching S_g is the reference controller's job, which is what makes the BCLF
  reusable across reach tasks).  It is absorbing with zero reward, so an episode
  *terminates* there; it is *truncated* (time limit, values still bootstrap) at the problem
  horizon.

Observation: a random subset of ``obs_particles`` particles (without replacement, a fresh
subset every step), normalised to [-1, 1] by the workspace ``bounds``, shape
(obs_particles, n), float32.  The max-pooling network is permutation invariant, so a subset is
a (noisy) view of the same belief; training on subsets keeps the replay memory small
(DESIGN notes: 1000 particles x 100k transitions would be ~3 GB) while the controller acts on
all particles.  The belief itself has ``n_particles`` particles (default
``min(problem.n_particles, 1000)``: the space platform acts on 8000 but trains on 1000).
"""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from ..belief import ParticleBelief
from ..conformal import min_samples
from ..errors import InvalidParameterError
from ..closed_loop import ClosedLoop
from ..problem import ReachAvoidProblem, rate_steps
from .network import Normaliser

DEFAULT_TRAIN_PARTICLES = 1000
DEFAULT_OBS_PARTICLES = 128


def bclf_reward(R_eps: float) -> float:
    """r(b, u) = -1 - R_eps(b) (Eq. reward); the same for every input u."""
    return -1.0 - float(R_eps)


class BeliefEnv(gym.Env):
    """Gymnasium environment of the belief MDP of a `ReachAvoidProblem` (see module doc)."""

    metadata = {"render_modes": []}

    def __init__(self, problem: ReachAvoidProblem, *, n_particles: int | None = None,
                 obs_particles: int = DEFAULT_OBS_PARTICLES, max_steps: int | None = None):
        self.problem = problem
        N = int(n_particles or min(problem.n_particles, DEFAULT_TRAIN_PARTICLES))
        need = min_samples(problem.delta_l)
        if N < need:
            raise InvalidParameterError(
                f"{problem.name}: {N} particles cannot certify delta_l={problem.delta_l} "
                f"(R_eps would be +inf); need at least {need}")
        if not 1 <= int(obs_particles) <= N:
            raise InvalidParameterError(f"obs_particles must lie in [1, {N}], got {obs_particles}")
        self.n_particles = N
        self.obs_particles = int(obs_particles)
        self.actions = np.asarray(problem.ig_actions, dtype=float)
        self.k_step = rate_steps(problem.ig_period, problem.dt, "ig_period")
        self.k_meas = rate_steps(problem.meas_period, problem.dt, "meas_period")
        self.max_steps = int(max_steps or math.ceil(problem.horizon / problem.ig_period - 1e-9))
        self.normalise = Normaliser(problem.bounds)
        self.action_space = gym.spaces.Discrete(len(self.actions))
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.obs_particles, problem.n),
                                                dtype=np.float32)
        self.belief: ParticleBelief | None = None
        self.x = None
        self.R = math.inf
        self.k = 0
        self.fine = 0

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        p = self.problem
        self.x = np.asarray(p.initial_state(rng), dtype=float)
        self.belief = ParticleBelief(p, p.sample_initial(self.n_particles, rng), rng,
                                     track_history=False)
        self.R = self.belief.uncertainty()
        self.k = 0
        self.fine = 0
        return self._observe(), self._info()

    def step(self, action):
        if self.belief is None:
            raise RuntimeError("call reset() before step()")
        u = self.actions[int(action)]
        reward = bclf_reward(self.R)
        # the simulator's closed-loop step with u held for one IG period; one generator (the
        # gym API's seed) for the motion, the belief and the sensor.  Built from the state
        # fields at every step, so a restored resume state (learning.resume_state) carries on
        rng = self.np_random
        loop = ClosedLoop(self.problem, self.x, self.belief, rng, rng, fine=self.fine)
        loop.hold(u, self.k_step)
        self.x, self.fine = loop.x, loop.fine
        self.k += 1
        self.R = self.belief.uncertainty()
        terminated = bool(self.R <= 0.0)
        truncated = bool(not terminated and self.k >= self.max_steps)
        return self._observe(), reward, terminated, truncated, self._info()

    # ------------------------------------------------------------------ helpers
    def _observe(self) -> np.ndarray:
        X = self.belief.X
        if self.obs_particles < X.shape[0]:
            X = X[self.np_random.choice(X.shape[0], self.obs_particles, replace=False)]
        return self.normalise(X)

    def _info(self) -> dict:
        return {"R_eps": float(self.R), "localized": bool(self.R <= 0.0)}
