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
    ``action_space.sample()``; installing this space guides exactly those.  A training resume
    state stores its two generators (the space's ``np_random`` and the guide's coin,
    `state_dict`) as JSON; it pickles as a plain `Discrete` (never with the environment).
    """

    def __init__(self, n: int, env, guide: Callable, prob: float, seed: int = 0):
        super().__init__(int(n), seed=int(seed))
        self.env, self.guide, self.prob = env, guide, float(prob)
        self._rng = np.random.default_rng(seed)

    def sample(self, mask=None, probability=None):
        if self._rng.random() < self.prob and getattr(self.env, "belief", None) is not None:
            return np.int64(self.guide(self.env))
        return super().sample(mask=mask, probability=probability)

    def state_dict(self) -> dict:
        """The guide's coin generator state (plain JSON types: what a resume state stores;
        the space's own ``np_random`` is saved like any action space's)."""
        s = self._rng.bit_generator.state
        return {"bit_generator": str(s["bit_generator"]),
                "state": {k: int(v) for k, v in s["state"].items()},
                "has_uint32": int(s["has_uint32"]), "uinteger": int(s["uinteger"])}

    def load_state_dict(self, state: dict) -> None:
        """Restore the coin generator from `state_dict` (numpy validates the state)."""
        if not isinstance(state, dict) or state.get("bit_generator") != type(self._rng.bit_generator).__name__:
            raise ValueError(f"not a {type(self._rng.bit_generator).__name__} state")
        self._rng.bit_generator.state = state

    def __reduce__(self):
        return (gym.spaces.Discrete, (int(self.n),))


class VecGuidedDiscrete(GuidedDiscrete):
    """`GuidedDiscrete` for a `BatchedBeliefEnv` of B episodes.

    SB3 draws the exploratory actions of a vectorised environment as B consecutive
    ``sample()`` calls, one per sub-environment in order (warm-up and epsilon-greedy alike);
    call ``j`` asks the guide about sub-environment ``j mod B`` (`BatchedBeliefEnv.view`, which
    shows the guide what a `BeliefEnv` shows it: the problem, the particles, the action set).
    The position in that cycle is part of `state_dict` (it is 0 at every rollout boundary)."""

    def __init__(self, n: int, venv, guide: Callable, prob: float, seed: int = 0):
        super().__init__(n, venv, guide, prob, seed=seed)
        self.n_envs = int(venv.num_envs)
        self._next = 0

    def sample(self, mask=None, probability=None):
        i = self._next
        self._next = (i + 1) % self.n_envs
        if self._rng.random() < self.prob and self.env.started:
            return np.int64(self.guide(self.env.view(i)))
        return gym.spaces.Discrete.sample(self, mask=mask, probability=probability)

    def state_dict(self) -> dict:
        d = super().state_dict()
        d["next"] = int(self._next)
        return d

    def load_state_dict(self, state: dict) -> None:
        if not isinstance(state, dict) or type(state.get("next")) is not int \
                or not 0 <= state["next"] < self.n_envs:
            raise ValueError(f"not a guide state of {self.n_envs} environments (entry 'next')")
        state = dict(state)
        self._next = state.pop("next")
        super().load_state_dict(state)
