"""Helpers shared by the environment modules (pure functions, no state)."""
from __future__ import annotations

import math

import numpy as np


def gaussian_loglik(z: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """log N(z; mean, std^2) elementwise (the constant -log sqrt(2 pi) dropped)."""
    r = (z - mean) / std
    return -0.5 * r * r - np.log(std)


def binary_loglik(z: float, hit: np.ndarray, p_false: float) -> np.ndarray:
    """log p(z | hit) of a binary sensor that reads wrong with probability ``p_false``."""
    lp_true, lp_false = math.log1p(-p_false), math.log(p_false) if p_false > 0 else -math.inf
    agree = hit == (z > 0.5)
    return np.where(agree, lp_true, lp_false)


def eight_directions(speed: float) -> np.ndarray:
    """The 9 BCLF actions of the 2-D environments: standing still plus 8 compass moves."""
    ang = np.arange(8) * (math.pi / 4)
    moves = speed * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    moves[np.abs(moves) < 1e-12] = 0.0
    return np.vstack([np.zeros((1, 2)), moves])


def uniform_box(N: int, lo, hi, rng: np.random.Generator) -> np.ndarray:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return lo + (hi - lo) * rng.random((N, lo.size))


def arr(*values) -> np.ndarray:
    """A read-only float array (frozen dataclasses hold only immutable data)."""
    a = np.array(values, dtype=float)
    a.setflags(write=False)
    return a


def const(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a
