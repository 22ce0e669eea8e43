"""Compiled per-column summaries of a particle set, bitwise equal to the numpy expressions.

The simulator summarises the belief at every measurement (mean, standard deviation, the
conformal localisation radius of Lemma 1) and the controllers read the mean again.  For an
(N, n) array with a small n, numpy's reduction over axis 0 runs its inner loop over only n
entries per row, so ``X.mean(axis=0)`` on 8000 x 4 particles took 0.13 ms and
``X.std(axis=0)`` 0.32 ms, more than the barrier kernels (`benchmarks/bench_cycle.py`).

These kernels compute the *same numbers*: for a C-contiguous float64 array with n >= 2
columns numpy's axis-0 reduction adds the rows in order (``s_j = ((x_0j + x_1j) + x_2j) +
...``, then ``/ N``); `column_mean` / `column_std` do exactly that, and the localisation
scores repeat ``sqrt(einsum("ni,ni->n", D, D))`` term by term (with the mean of the selected
columns taken by numpy itself: ``X[:, dims]`` is a column-major copy whose columns numpy
sums pairwise).  For anything else (one column,
where numpy sums pairwise; another dtype or layout; non-finite entries) the functions return
numpy's own result, so a caller never sees a difference (the tests compare bit patterns on
random arrays).
"""
from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _column_sum(X, out):
    N, n = X.shape
    for j in range(n):
        out[j] = 0.0
    for i in range(N):
        for j in range(n):
            out[j] += X[i, j]


@numba.njit(cache=True, nogil=True)
def _mean_std(X, mean, std):
    N, n = X.shape
    acc = np.zeros(n)
    for i in range(N):
        for j in range(n):
            acc[j] += X[i, j]
    for j in range(n):
        mean[j] = acc[j] / N
        acc[j] = 0.0
    for i in range(N):
        for j in range(n):
            d = X[i, j] - mean[j]
            acc[j] += d * d
    for j in range(n):
        std[j] = math.sqrt(acc[j] / N)


@numba.njit(cache=True, nogil=True)
def _scores(X, dims, mean, out):
    """Distances to ``mean`` over the columns ``dims`` (2 or 3 of them)."""
    N = X.shape[0]
    a, m0, m1 = dims[0], mean[0], mean[1]
    b = dims[1]
    if dims.shape[0] == 2:
        for i in range(N):
            e0 = X[i, a] - m0
            e1 = X[i, b] - m1
            out[i] = math.sqrt(0.0 + e0 * e0 + e1 * e1)
    else:
        c, m2 = dims[2], mean[2]
        for i in range(N):
            e0 = X[i, a] - m0
            e1 = X[i, b] - m1
            e2 = X[i, c] - m2
            out[i] = math.sqrt(0.0 + e0 * e0 + e1 * e1 + e2 * e2)


def _compiled_ok(X) -> bool:
    """Where the kernels reproduce numpy: a C-contiguous float64 (N, n) array, N >= 1, n >= 2."""
    return (type(X) is np.ndarray and X.dtype == np.float64 and X.ndim == 2
            and X.shape[1] >= 2 and X.shape[0] >= 1 and X.flags.c_contiguous)


def column_mean(X: np.ndarray) -> np.ndarray:
    """``X.mean(axis=0)``, bit for bit (compiled for C-contiguous float64 with n >= 2)."""
    if not _compiled_ok(X):
        return X.mean(axis=0)
    out = np.empty(X.shape[1])
    _column_sum(X, out)
    out /= X.shape[0]
    return out


def column_std(X: np.ndarray) -> np.ndarray:
    """``X.std(axis=0)`` (population, ddof = 0), bit for bit (compiled where `column_mean` is)."""
    if not _compiled_ok(X):
        return X.std(axis=0)
    mean = np.empty(X.shape[1])
    std = np.empty(X.shape[1])
    _mean_std(X, mean, std)
    return std


def compiled_dims(dims, n: int) -> np.ndarray | None:
    """``dims`` (a problem's ``loc_dims``) as the int64 column indices in [0, n) that
    `_scores` takes, or None where the kernels do not apply and numpy's path is taken: no
    dims, not 2 or 3 of them, not integers (a boolean mask or floats: numpy's indexing
    rules), or out of range."""
    if dims is None:
        return None
    idx = np.asarray(dims).ravel()
    if idx.dtype.kind not in "iu":
        return None
    if not 2 <= idx.shape[0] <= 3 or idx.min() < -n or idx.max() >= n:
        return None
    return np.ascontiguousarray(idx.astype(np.int64) % n)


def localization_scores(X: np.ndarray, dims) -> np.ndarray | None:
    """``sqrt(einsum("ni,ni->n", D, D))`` with ``D = X[:, dims] - X[:, dims].mean(axis=0)``
    for 2 or 3 ``dims``, or None where it cannot be done the same way (fewer or more
    coordinates, another layout, a non-finite entry anywhere in X): the caller then takes the
    numpy path, which also raises the error for non-finite particles."""
    if not _compiled_ok(X):
        return None
    idx = compiled_dims(dims, X.shape[1])
    if idx is None or not np.isfinite(X).all():
        return None
    # the mean exactly as numpy takes it: ``X[:, dims]`` is a column-major copy, so each
    # column is summed pairwise along its length; numpy's own reduction of each strided column
    # does the same (without the copy)
    N = X.shape[0]
    mean = np.array([np.add.reduce(X[:, c]) for c in idx.tolist()]) / N
    out = np.empty(N)
    _scores(X, idx, mean, out)
    return out
