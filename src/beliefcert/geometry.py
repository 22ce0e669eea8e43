"""Smooth barrier building blocks with exact gradients and Hessians, vectorised over points.

Every primitive returns a `Field` ``(h, grad, hess)`` of shapes ``(N,), (N, d), (N, d, d)``.
Combinators implement the smooth min / max operators of Molnar & Ames ("Composing control
barrier functions for complex safety specifications", 2023) that the paper uses for the
Antenna barrier:

* ``smooth_min(a, b, k) = -1/k log(e^{-k a} + e^{-k b})``  (always <= min(a, b))
* ``smooth_max(a, b, k) =  1/k log(e^{k a} + e^{k b}) - log(2)/k``  (always <= max(a, b))

Both under-estimate the exact min/max, so ``h_smooth <= h_exact``: the smoothed safe set is
inside the exact one, i.e. the unsafe set is *over*-approximated, which is the safe side.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Field(NamedTuple):
    h: np.ndarray      # (N,)
    grad: np.ndarray   # (N, d)
    hess: np.ndarray   # (N, d, d)


def affine(P: np.ndarray, a: np.ndarray, c: float) -> Field:
    """h = a . p + c."""
    N, d = P.shape
    return Field(P @ a + c, np.broadcast_to(a, (N, d)).copy(), np.zeros((N, d, d)))


def disc_distance(P: np.ndarray, center: np.ndarray, radius: float) -> Field:
    """h = ||p - c|| - r (the paper's Bumper barrier); smooth away from the centre."""
    D = P - center
    r = np.sqrt(np.einsum("ni,ni->n", D, D))
    r = np.maximum(r, 1e-12)
    n = D / r[:, None]
    d = P.shape[1]
    H = (np.eye(d)[None] - n[:, :, None] * n[:, None, :]) / r[:, None, None]
    return Field(r - radius, n, H)


def superellipse(P: np.ndarray, center: np.ndarray, half: np.ndarray, power: int = 4) -> Field:
    """h = ((p-c)/a)^k summed over axes, then  h^(1/k) - 1  scaled by min(a).

    Zero on the superellipse ``sum |(p_i - c_i)/a_i|^k = 1``, positive outside; roughly a
    distance (exact on the axes).  For a box with half-widths ``w`` use ``a = w * d^(1/k)``
    (the corners lie on the curve) to get a smooth over-approximation of the box.
    """
    D = (P - center) / half
    k = float(power)
    Dk = D ** power
    S = Dk.sum(axis=1)
    S = np.maximum(S, 1e-300)
    s = S ** (1.0 / k)
    scale = float(np.min(half))
    # dS/dp_i = k D_i^(k-1) / a_i ; d2S/dp_i^2 = k (k-1) D_i^(k-2) / a_i^2
    dS = k * D ** (power - 1) / half
    d2S = k * (k - 1) * D ** (power - 2) / half ** 2
    # s = S^(1/k): ds = (1/k) S^(1/k - 1) dS ; d2s = (1/k)(1/k-1) S^(1/k-2) dS dS^T + (1/k) S^(1/k-1) d2S
    c1 = (1.0 / k) * S ** (1.0 / k - 1.0)
    c2 = (1.0 / k) * (1.0 / k - 1.0) * S ** (1.0 / k - 2.0)
    grad = c1[:, None] * dS
    hess = c2[:, None, None] * dS[:, :, None] * dS[:, None, :]
    idx = np.arange(P.shape[1])
    hess[:, idx, idx] += c1[:, None] * d2S
    return Field(scale * (s - 1.0), scale * grad, scale * hess)


def _combine(fields: list[Field], k: float, sign: float) -> Field:
    """Log-sum-exp combination; sign=-1 smooth min, sign=+1 smooth max (unshifted)."""
    Hs = np.stack([f.h for f in fields], axis=1)               # (N, J)
    Z = sign * k * Hs
    Zmax = Z.max(axis=1, keepdims=True)
    E = np.exp(Z - Zmax)
    W = E / E.sum(axis=1, keepdims=True)                        # softmax weights (N, J)
    h = sign * (np.log(E.sum(axis=1)) + Zmax[:, 0]) / k
    G = np.stack([f.grad for f in fields], axis=1)              # (N, J, d)
    grad = np.einsum("nj,njd->nd", W, G)
    Hm = np.stack([f.hess for f in fields], axis=1)             # (N, J, d, d)
    hess = np.einsum("nj,njab->nab", W, Hm)
    # derivative of the weights: sign * k * (sum_j w_j g_j g_j^T - grad grad^T)
    outer = np.einsum("nj,nja,njb->nab", W, G, G) - grad[:, :, None] * grad[:, None, :]
    hess = hess + sign * k * outer
    return Field(h, grad, hess)


def smooth_min(fields: list[Field], k: float) -> Field:
    """Smooth minimum (<= exact min; equal within log(J)/k)."""
    return _combine(fields, k, -1.0)


def smooth_max(fields: list[Field], k: float) -> Field:
    """Smooth maximum shifted by -log(J)/k so that it never exceeds the exact max."""
    f = _combine(fields, k, +1.0)
    return Field(f.h - np.log(len(fields)) / k, f.grad, f.hess)


def lift(field: Field, dims: tuple, n: int) -> Field:
    """Embed a field over coordinates ``dims`` into the full n-dimensional state."""
    N = field.h.shape[0]
    grad = np.zeros((N, n))
    grad[:, list(dims)] = field.grad
    hess = np.zeros((N, n, n))
    ix = np.ix_(range(N), dims, dims)
    hess[ix] = field.hess
    return Field(field.h, grad, hess)


def box_margin(P: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Signed distance-like margin to an axis-aligned box (positive inside): min over faces."""
    return np.minimum(P - lo, hi - P).min(axis=1)


def disc_margin(P: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """r - ||p - c||: positive inside the disc."""
    return radius - np.linalg.norm(P - center, axis=1)


# ----------------------------------------------------------------------------------------
# Polynomial (C^2) smooth min / max: no transcendental functions, exact min/max outside a
# blending band |a - b| < k.  With d = a - b, hh = max(k - |d|, 0) / k:
#     smin(a, b) = (a + b)/2 - psi(d),   psi(d) = |d|/2 + (k/6) hh^3   (<= min(a, b))
#     psi'(d) = sign(d) (1 - hh^2)/2,    psi''(d) = hh / k
# The conservative smooth max is  smax(a, b) = -smin(-a, -b) - k/6  (<= max(a, b)).
# ----------------------------------------------------------------------------------------
def poly_smooth_min(a: Field, b: Field, k: float) -> Field:
    d = a.h - b.h
    ad = np.abs(d)
    hh = np.maximum(k - ad, 0.0) / k
    psi = 0.5 * ad + (k / 6.0) * hh ** 3
    psi1 = np.sign(d) * 0.5 * (1.0 - hh ** 2)
    psi2 = hh / k
    gd = a.grad - b.grad
    h = 0.5 * (a.h + b.h) - psi
    grad = 0.5 * (a.grad + b.grad) - psi1[:, None] * gd
    hess = (0.5 * (a.hess + b.hess) - psi1[:, None, None] * (a.hess - b.hess)
            - psi2[:, None, None] * gd[:, :, None] * gd[:, None, :])
    return Field(h, grad, hess)


def _neg(f: Field) -> Field:
    return Field(-f.h, -f.grad, -f.hess)


def poly_smooth_max(a: Field, b: Field, k: float) -> Field:
    """Conservative polynomial smooth max (never above the exact max)."""
    f = _neg(poly_smooth_min(_neg(a), _neg(b), k))
    return Field(f.h - k / 6.0, f.grad, f.hess)
