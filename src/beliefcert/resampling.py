"""Resampling schemes as pure functions of weights and a generator.

`systematic` is the low-variance resampler of Thrun et al. (Probabilistic Robotics, Table 4.4)
that the paper uses ("we perform low-variance resampling"): one uniform offset, N evenly spaced
pointers into the cumulative weights.  It is unbiased: the expected number of copies of
particle i is exactly N w_i, and the realised count is floor(N w_i) or ceil(N w_i).
"""
from __future__ import annotations

import numba
import numpy as np

from .normals import standard_normal


@numba.njit(cache=True, inline="always")
def _scan_start(w: np.ndarray, u0: float, M: int):
    """The state of the systematic scan before its first pointer: ``(pos, step, c, j)`` with
    the pointer spacing ``step = total / M`` (weights summed in index order), the first
    pointer ``u0 * step`` and particle 0's cumulative weight."""
    total = 0.0
    for i in range(w.shape[0]):
        total += w[i]
    step = total / M
    return u0 * step, step, w[0], 0


@numba.njit(cache=True, inline="always")
def _scan_to(w: np.ndarray, pos: float, c: float, j: int):
    """Advance the scan to the particle that holds the pointer ``pos``: the first ``j`` (from
    the current one) whose cumulative weight ``c`` reaches ``pos``, or the last particle.
    Returns ``(c, j)``."""
    N = w.shape[0]
    while pos > c and j < N - 1:
        j += 1
        c += w[j]
    return c, j


@numba.njit(cache=True)
def _systematic_kernel(w: np.ndarray, u0: float, out: np.ndarray) -> None:
    """``out[i]`` = the particle holding pointer ``i`` (`_scan_start`, `_scan_to`: the one
    copy of the arithmetic, shared with `_systematic_gather_kernel` and the batched training
    environment's resampling, so their indices agree bit for bit)."""
    M = out.shape[0]
    pos, step, c, j = _scan_start(w, u0, M)
    for i in range(M):
        c, j = _scan_to(w, pos, c, j)
        out[i] = j
        pos += step


@numba.njit(cache=True)
def _systematic_gather_kernel(w, u0, X, h, Xout, hout, xiout):
    """`_systematic_kernel`'s indices (the same scan), with the rows of X and entries of h
    copied as they are found: Xout = X[idx], hout = xiout = h[idx].  (Indices first, then the
    copy, made the space platform's 8000-particle update about 5 us slower in
    ``pf_step_space_N8000``, six alternating runs.)"""
    M = Xout.shape[0]
    n = X.shape[1]
    pos, step, c, j = _scan_start(w, u0, M)
    for i in range(M):
        c, j = _scan_to(w, pos, c, j)
        for d in range(n):
            Xout[i, d] = X[j, d]
        hout[i] = h[j]
        xiout[i] = h[j]
        pos += step


def systematic_gather(weights: np.ndarray, rng: np.random.Generator, X: np.ndarray,
                      h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(X[idx], h[idx], h[idx].copy())`` for ``idx = systematic(weights, rng)`` in one pass:
    the same draw from ``rng`` and the same indices, without materialising them (the
    particle filter's resampling of the particles and of their barrier values; 8000 x 4
    float64 ``X``, (N,) ``h``)."""
    w = np.ascontiguousarray(weights, dtype=np.float64)
    X = np.ascontiguousarray(X, dtype=np.float64)
    h = np.ascontiguousarray(h, dtype=np.float64)
    M = w.shape[0]
    Xout = np.empty((M, X.shape[1]))
    hout = np.empty(M)
    xiout = np.empty(M)
    _systematic_gather_kernel(w, float(rng.random()), X, h, Xout, hout, xiout)
    return Xout, hout, xiout


def systematic(weights: np.ndarray, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Indices of a systematic (low-variance) resample of ``n`` (default len(weights)) draws.

    ``weights`` need not be normalised; they must be non-negative with a positive sum.
    """
    w = np.ascontiguousarray(weights, dtype=np.float64)
    M = w.shape[0] if n is None else int(n)
    out = np.empty(M, dtype=np.int64)
    _systematic_kernel(w, float(rng.random()), out)
    return out


def multinomial(weights: np.ndarray, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Indices of i.i.d. draws proportional to the weights (reference scheme for tests)."""
    w = np.asarray(weights, dtype=float)
    M = w.shape[0] if n is None else int(n)
    return rng.choice(w.shape[0], size=M, p=w / w.sum())


def normalized_weights(loglik: np.ndarray) -> np.ndarray:
    """exp(loglik - max) normalised; the caller handles the all -inf case."""
    w = np.exp(loglik - loglik.max())
    return w / w.sum()


def rpf_bandwidth(n_particles: int, dim: int) -> float:
    """The optimal bandwidth of a Gaussian kernel for N samples of a d-dimensional Gaussian,
    ``h_opt = (4 / (d + 2))^(1 / (d + 4)) N^(-1 / (d + 4))`` (Silverman 1986; the regularised
    particle filter of Musso, Oudjane & Le Gland 2001, Eq. 2.3), in units of the sample's
    standard deviation: 0.266 for N = 1000, d = 1."""
    d = int(dim)
    return (4.0 / (d + 2)) ** (1.0 / (d + 4)) * float(n_particles) ** (-1.0 / (d + 4))


def roughen(X: np.ndarray, scale: float, rng: np.random.Generator) -> np.ndarray:
    """Roughening of a resampled particle set (Gordon, Salmond & Smith 1993, Sec. 4): every
    particle moves by an independent Gaussian jitter whose standard deviation, per coordinate
    j, is ``scale * rpf_bandwidth(N, n) * sd_j``, sd_j being the particles' own standard
    deviation along j (the regularised particle filter's kernel with a diagonal bandwidth,
    Musso et al. 2001; ``scale = 1``: the optimal bandwidth).

    The jitter has mean zero, so the mean of the set is kept in expectation, and it spreads
    the copies of a resampled particle apart: a set depleted to a few distinct values becomes
    a cloud again, and a cloud that measurements pull towards its edge can move past it.  The
    variance grows by the factor ``1 + (scale * h_opt)^2`` per call; a coordinate on which all
    particles agree (sd_j = 0) is left alone.  ``scale = 0`` returns X itself, drawing nothing.
    Returns a new (N, n) array (X is not modified)."""
    if not scale > 0.0:
        return X
    N, n = X.shape
    sd = X.std(axis=0)
    width = float(scale) * rpf_bandwidth(N, n) * sd
    return X + standard_normal(rng, X.shape) * width
