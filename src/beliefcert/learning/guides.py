"""Guided exploration for BCLF training: heuristic information-gathering policies.

DQN explores with uniformly random actions (epsilon-greedy, and a random warm-up).  Where a
random walk almost never reaches the belief goal set, the replay memory holds almost no
rewarding transitions and Q-learning has nothing to propagate.  A *guide* replaces a fraction
``guide_prob`` of those exploratory actions by a cheap heuristic's choice.  DQN is off-policy,
so the targets are still the greedy Bellman targets of the reward -1 - R_eps: the guide changes
which transitions are seen, not the value being learnt (the learnt BCLF may do better or worse
than the guide; the greedy evaluations during training are of the network alone).

A guide is ``guide(env) -> action index`` on a `BeliefEnv` (it sees the belief, never the true
state).
"""
from __future__ import annotations

from typing import Callable

import gymnasium as gym
import numpy as np

from ..errors import UnknownNameError


def range_descent(env) -> int:
    """Range sensors (Antenna): the input that minimises the mean particle range to the beacon
    after one decision period.  The range noise grows with the range, so getting closer is
    getting more informative; 97.5 % of 40 Antenna episodes localise (eps = 0.1, 50 Hz)."""
    p = env.problem
    beacon = np.array([p.antenna_x, p.antenna_y], dtype=float)
    X = env.belief.X[:, :2]
    T = env.k_step * p.dt
    D = X[None, :, :] + T * env.actions[:, None, :2] - beacon
    return int(np.argmin(np.sqrt(np.einsum("kni,kni->kn", D, D)).mean(axis=1)))


GUIDES: dict[str, Callable] = {"range-descent": range_descent}


def get_guide(name: str) -> Callable:
    try:
        return GUIDES[name]
    except KeyError:
        raise UnknownNameError("guide", name, list(GUIDES)) from None


class GuidedDiscrete(gym.spaces.Discrete):
    """A `Discrete` space whose ``sample()`` asks the guide with probability ``prob``.

    SB3 draws every exploratory action (warm-up and epsilon-greedy) from the model's
    ``action_space.sample()``; installing this space guides exactly those.  It pickles as a
    plain `Discrete` (the saved model does not carry the environment).
    """

    def __init__(self, n: int, env, guide: Callable, prob: float, seed: int = 0):
        super().__init__(int(n), seed=int(seed))
        self.env, self.guide, self.prob = env, guide, float(prob)
        self._rng = np.random.default_rng(seed)

    def sample(self, mask=None, probability=None):
        if self._rng.random() < self.prob and getattr(self.env, "belief", None) is not None:
            return np.int64(self.guide(self.env))
        return super().sample(mask=mask, probability=probability)

    def __reduce__(self):
        return (gym.spaces.Discrete, (int(self.n),))
