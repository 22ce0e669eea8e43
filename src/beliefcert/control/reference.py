"""State-based reference controller acting on the mean of the belief (design choice 1).

The law is chosen from the structure of the problem, never from its name:

* single integrators (n == m, G = I): ``u = k (x_goal - mean)`` with ``k = problem.ref_gain``;
* double integrators (n == 2m, position then velocity): the PD law
  ``u = kp (p_goal - mean_p) - kd mean_v`` with ``problem.kp``, ``problem.kd``.

Both are saturated at the input bounds.  The reference is the controller that "would reach
S_g if the estimation error were within the eps-ball"; it ignores the uncertainty.
"""
from __future__ import annotations

import numpy as np

from ..errors import InvalidParameterError


def reference_input(problem, mean: np.ndarray) -> np.ndarray:
    """u_ref(mean) for the problem, saturated at [u_low, u_high]."""
    mean = np.asarray(mean, dtype=float).ravel()
    n, m = problem.n, problem.m
    goal = np.asarray(problem.goal_center, dtype=float)
    if n == m:
        err = np.zeros(n)
        err[list(problem.loc_dims)] = goal - mean[list(problem.loc_dims)]
        u = problem.ref_gain * err
    elif n == 2 * m:
        p, v = mean[:m], mean[m:]
        u = problem.kp * (goal - p) - problem.kd * v
    else:
        raise InvalidParameterError(
            f"{problem.name}: no reference law for n={n}, m={m} (needs n == m or n == 2m)")
    return np.clip(u, problem.u_low, problem.u_high)
