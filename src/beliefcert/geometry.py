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

import math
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


# ========================================================================================
# Barrier expressions: a small tree of the primitives above, evaluated in numpy (the generic
# reference, `Node.field`) or compiled into one numba kernel for all particles
# (`compile_field`, `beliefcert.geometry_kernel`).  A problem declares its barrier as such a
# tree (``barrier_geometry()``, e.g. through the `GeometricBarrier` mixin) and gets the
# compiled fast path -- h, grad h and tr(sigma sigma^T hess h) in one pass -- for free.
# ========================================================================================
def _vector(v, what: str, *, dim: int | None = None, positive: bool = False) -> np.ndarray:
    from .errors import InvalidParameterError

    try:
        a = np.array(v, dtype=float).reshape(-1) if np.ndim(v) <= 1 else None
    except (TypeError, ValueError):
        a = None
    if a is None or a.size == 0:
        raise InvalidParameterError(f"{what} must be a non-empty vector of numbers, got {v!r}")
    if dim is not None and a.size != dim:
        raise InvalidParameterError(f"{what} must have {dim} entries, got {a.size}")
    if not np.isfinite(a).all():
        raise InvalidParameterError(f"{what} must be finite, got {a.tolist()}")
    if positive and np.any(a <= 0):
        raise InvalidParameterError(f"{what} must be > 0, got {a.tolist()}")
    a.setflags(write=False)
    return a


def _number(v, what: str, *, positive: bool = False) -> float:
    from .errors import InvalidParameterError

    ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
    f = float(v) if ok else math.nan
    if not math.isfinite(f) or (positive and f <= 0):
        raise InvalidParameterError(f"{what} must be a finite number{' > 0' if positive else ''}, got {v!r}")
    return f


def _node(v, what: str) -> "Node":
    from .errors import InvalidParameterError

    if not isinstance(v, Node):
        raise InvalidParameterError(f"{what} must be a geometry node (beliefcert.geometry.Node), got {v!r}")
    return v


class Node:
    """A barrier expression over ``dim`` coordinates (the leaves of `beliefcert.geometry`).

    ``field(X)`` evaluates h, grad h and hess h in numpy with the functions above (the
    generic reference); ``value(X)`` h only.  `compile_field` turns the tree into one numba
    kernel.  Nodes are immutable; ``structure()`` (node kinds, dimensions, sparsity) decides
    the compiled kernel, ``params()`` (all numbers) are passed to it at run time, so trees
    that differ only in their numbers share one compiled kernel.
    """

    dim: int
    children: tuple = ()

    def field(self, X) -> Field:
        """(h (N,), grad (N, dim), hess (N, dim, dim)) in numpy."""
        return self._eval(_points(X, self.dim), 2, None)

    def value(self, X) -> np.ndarray:
        """h (N,) in numpy."""
        return self._eval(_points(X, self.dim), 0, None).h

    def _eval(self, X, level: int, tape) -> Field:   # pragma: no cover - abstract
        raise NotImplementedError

    def structure(self) -> tuple:   # pragma: no cover - abstract
        raise NotImplementedError

    def params(self) -> list:
        """All numbers of the tree, depth first (the compiled kernel's parameter vector)."""
        out: list = []
        self._params(out)
        return out

    def _params(self, out: list) -> None:   # pragma: no cover - abstract
        raise NotImplementedError

    def walk(self):
        """The nodes of the tree, depth first (parents before children)."""
        yield self
        for c in self.children:
            yield from c.walk()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(dim={self.dim})"


def _points(X, dim: int) -> np.ndarray:
    from .errors import InvalidParameterError

    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] != dim:
        raise InvalidParameterError(f"points must be (N, {dim}) for this barrier expression, got {X.shape}")
    return X


def _h_only(h: np.ndarray) -> Field:
    return Field(h, None, None)


class Affine(Node):
    """h = a . x + c (a half-plane: h >= 0 on the side a points to)."""

    def __init__(self, a, c: float = 0.0):
        self.a = _vector(a, "the normal a of Affine")
        self.c = _number(c, "the offset c of Affine")
        self.dim = int(self.a.size)

    def _eval(self, X, level, tape):
        if level == 0:
            return _h_only(X @ self.a + self.c)
        return affine(X, self.a, self.c)

    def structure(self):
        return ("affine", self.dim, tuple(bool(v != 0.0) for v in self.a))

    def _params(self, out):
        out.append(self.c)
        out.extend(float(v) for v in self.a if v != 0.0)

    def __repr__(self):
        return f"Affine({self.a.tolist()}, {self.c!r})"


class Disc(Node):
    """h = ||x - center|| - radius (positive outside the disc / ball; the Bumper barrier)."""

    def __init__(self, center, radius: float):
        self.center = _vector(center, "the centre of Disc")
        self.radius = _number(radius, "the radius of Disc", positive=True)
        self.dim = int(self.center.size)

    def _eval(self, X, level, tape):
        if level == 0:
            D = X - self.center
            return _h_only(np.maximum(np.sqrt(np.einsum("ni,ni->n", D, D)), 1e-12) - self.radius)
        return disc_distance(X, self.center, self.radius)

    def structure(self):
        return ("disc", self.dim)

    def _params(self, out):
        out.extend(float(v) for v in self.center)
        out.append(self.radius)

    def __repr__(self):
        return f"Disc({self.center.tolist()}, {self.radius!r})"


class Superellipse(Node):
    """`superellipse`: ``min(half) (S^(1/k) - 1)`` with ``S = sum ((x - c)/half)^k``, k even;
    zero on the curve, positive outside (a smooth box for large k; see `box_superellipse`)."""

    def __init__(self, center, half, power: int = 4):
        from .errors import InvalidParameterError

        self.center = _vector(center, "the centre of Superellipse")
        self.half = _vector(half, "the half-axes of Superellipse", dim=self.center.size, positive=True)
        if isinstance(power, bool) or not isinstance(power, (int, np.integer)) or power < 2 or power % 2:
            raise InvalidParameterError(f"the power of Superellipse must be an even integer >= 2, got {power!r}")
        self.power = int(power)
        self.dim = int(self.center.size)

    def _eval(self, X, level, tape):
        f = superellipse(X, self.center, self.half, self.power)
        return _h_only(f.h) if level == 0 else f

    def structure(self):
        return ("superellipse", self.dim, self.power)

    def _params(self, out):
        out.extend(float(v) for v in self.center)
        out.extend(float(v) for v in self.half)
        out.append(float(np.min(self.half)))

    def __repr__(self):
        return f"Superellipse({self.center.tolist()}, {self.half.tolist()}, power={self.power})"


def box_superellipse(lo, hi, power: int = 4) -> Superellipse:
    """A smooth over-approximation of the box [lo, hi] (corners on the curve), positive outside."""
    lo = _vector(lo, "lo of box_superellipse")
    hi = _vector(hi, "hi of box_superellipse", dim=lo.size)
    if np.any(hi <= lo):
        from .errors import InvalidParameterError

        raise InvalidParameterError(f"box_superellipse needs lo < hi, got {lo.tolist()} and {hi.tolist()}")
    w = 0.5 * (hi - lo)
    return Superellipse(0.5 * (lo + hi), w * lo.size ** (1.0 / power), power)


def _same_dim(children, what: str) -> int:
    from .errors import InvalidParameterError

    dims = {c.dim for c in children}
    if len(dims) != 1:
        raise InvalidParameterError(f"the operands of {what} must have the same dimension, got {sorted(dims)}")
    return dims.pop()


class _LogSumExp(Node):
    sign = 0.0
    kind = ""

    def __init__(self, children, k: float):
        from .errors import InvalidParameterError

        if isinstance(children, Node) or not hasattr(children, "__iter__"):
            raise InvalidParameterError(f"{type(self).__name__} takes a list of nodes, got {children!r}")
        children = tuple(_node(c, f"an operand of {type(self).__name__}") for c in children)
        if len(children) < 2:
            raise InvalidParameterError(f"{type(self).__name__} needs at least two operands, got {len(children)}")
        self.children = children
        self.k = _number(k, f"the sharpness k of {type(self).__name__}", positive=True)
        self.dim = _same_dim(children, type(self).__name__)

    def _eval(self, X, level, tape):
        fs = [c._eval(X, level, tape) for c in self.children]
        if tape is not None:
            tape.append(np.stack([f.h for f in fs], axis=1))
        if level == 0:
            Z = self.sign * self.k * np.stack([f.h for f in fs], axis=1)
            Zmax = Z.max(axis=1, keepdims=True)
            h = self.sign * (np.log(np.exp(Z - Zmax).sum(axis=1)) + Zmax[:, 0]) / self.k
            f = _h_only(h)
        else:
            f = _combine(fs, self.k, self.sign)
        if self.sign > 0:
            f = Field(f.h - np.log(len(fs)) / self.k, f.grad, f.hess)
        return f

    def structure(self):
        return (self.kind, self.dim, tuple(c.structure() for c in self.children))

    def _params(self, out):
        out.append(self.k)
        if self.sign > 0:
            out.append(float(np.log(len(self.children)) / self.k))
        for c in self.children:
            c._params(out)

    def __repr__(self):
        return f"{type(self).__name__}({list(self.children)!r}, k={self.k!r})"


class SmoothMin(_LogSumExp):
    """`smooth_min` (log-sum-exp) of the operands: ``<= min``, within log(J)/k of it."""

    sign = -1.0
    kind = "lse_min"


class SmoothMax(_LogSumExp):
    """`smooth_max` (log-sum-exp, shifted by -log(J)/k): ``<= max``, within log(J)/k of it."""

    sign = 1.0
    kind = "lse_max"


class _Poly(Node):
    kind = ""

    def __init__(self, a, b, k: float):
        self.children = (_node(a, f"the first operand of {type(self).__name__}"),
                         _node(b, f"the second operand of {type(self).__name__}"))
        self.k = _number(k, f"the blending width k of {type(self).__name__}", positive=True)
        self.dim = _same_dim(self.children, type(self).__name__)

    def structure(self):
        return (self.kind, self.dim, tuple(c.structure() for c in self.children))

    def _params(self, out):
        out.append(self.k)
        for c in self.children:
            c._params(out)

    def __repr__(self):
        return f"{type(self).__name__}({self.children[0]!r}, {self.children[1]!r}, k={self.k!r})"

    def _eval(self, X, level, tape):
        a, b = (c._eval(X, level, tape) for c in self.children)
        if tape is not None:
            tape.append(np.stack([a.h, b.h], axis=1))
        if level == 0:
            return _h_only(self._h(a.h, b.h))
        return self._field(a, b)


def _poly_min_h(a, b, k):
    d = a - b
    ad = np.abs(d)
    hh = np.maximum(k - ad, 0.0) / k
    return 0.5 * (a + b) - (0.5 * ad + (k / 6.0) * hh ** 3)


class PolySmoothMin(_Poly):
    """`poly_smooth_min`: C^2, exact min outside the band |a - b| < k, ``<= min``."""

    kind = "poly_min"

    def _h(self, a, b):
        return _poly_min_h(a, b, self.k)

    def _field(self, a, b):
        return poly_smooth_min(a, b, self.k)


class PolySmoothMax(_Poly):
    """`poly_smooth_max`: C^2, exact max (minus k/6) outside the band, ``<= max``."""

    kind = "poly_max"

    def _h(self, a, b):
        return -_poly_min_h(-a, -b, self.k) - self.k / 6.0

    def _field(self, a, b):
        return poly_smooth_max(a, b, self.k)


class At(Node):
    """The child evaluated at ``q = J x + offset``: ``h(x) = child(J x + o)``, ``grad = J^T
    grad_q``, ``hess = J^T hess_q J`` (chain rule).  ``J`` is (child.dim, dim).  `Lift` embeds
    a field of some coordinates into the state; `lookahead` evaluates at ``p + tau v``."""

    def __init__(self, child, J, offset=None):
        from .errors import InvalidParameterError

        self.children = (_node(child, "the child of At"),)
        try:
            J = np.array(J, dtype=float)
        except (TypeError, ValueError):
            raise InvalidParameterError(f"J of At must be a matrix of numbers, got {J!r}") from None
        if J.ndim != 2 or J.shape[0] != self.children[0].dim or J.shape[1] < 1:
            raise InvalidParameterError(f"J of At must be (child.dim = {self.children[0].dim}, n), "
                                        f"got shape {J.shape}")
        if not np.isfinite(J).all():
            raise InvalidParameterError("J of At must be finite")
        J.setflags(write=False)
        self.J = J
        self.offset = None if offset is None else _vector(offset, "the offset of At", dim=J.shape[0])
        self.dim = int(J.shape[1])

    def _eval(self, X, level, tape):
        Q = X @ self.J.T
        if self.offset is not None:
            Q = Q + self.offset
        f = self.children[0]._eval(Q, level, tape)
        if level == 0:
            return f
        return Field(f.h, f.grad @ self.J, np.einsum("ai,nab,bj->nij", self.J, f.hess, self.J))

    def structure(self):
        return ("at", self.dim, tuple(map(tuple, (self.J != 0.0).tolist())), self.offset is not None,
                self.children[0].structure())

    def _params(self, out):
        out.extend(float(v) for v in self.J[self.J != 0.0])
        if self.offset is not None:
            out.extend(float(v) for v in self.offset)
        self.children[0]._params(out)

    def __repr__(self):
        return f"At({self.children[0]!r}, J={self.J.tolist()})"


def Lift(child, dims, n: int) -> At:
    """The child (a field of the coordinates ``dims``) as a field of the n-dimensional state."""
    from .errors import InvalidParameterError

    child = _node(child, "the child of Lift")
    dims = tuple(int(d) for d in dims)
    if len(dims) != child.dim or len(set(dims)) != len(dims) or not all(0 <= d < n for d in dims):
        raise InvalidParameterError(f"Lift needs {child.dim} distinct coordinates in range({n}), got {dims}")
    J = np.zeros((child.dim, int(n)))
    J[np.arange(child.dim), dims] = 1.0
    return At(child, J)


def lookahead(position, tau: float, pos_dims, vel_dims, n: int, k: float, *, poly: bool = True) -> Node:
    """The look-ahead barrier ``smin(h_p(p), h_p(p + tau v))`` for a double integrator.

    ``position`` is a barrier of the positions (dim = len(pos_dims)); the result is a field of
    the n-dimensional state whose velocity derivative ``tau w grad h_p(p + tau v)`` gives an
    acceleration input authority (relative degree 1 for the RCBF).  ``poly`` picks the
    polynomial C^2 smooth min (`PolySmoothMin`, no exp/log) or the log-sum-exp `SmoothMin`.
    Since smin <= min, ``h <= h_p(p)``: {h >= 0} lies in the position barrier's safe set.
    """
    from .errors import InvalidParameterError

    position = _node(position, "the position barrier of lookahead")
    tau = _number(tau, "the look-ahead time tau", positive=True)
    pos_dims, vel_dims = tuple(int(d) for d in pos_dims), tuple(int(d) for d in vel_dims)
    if len(pos_dims) != position.dim or len(vel_dims) != position.dim:
        raise InvalidParameterError(f"lookahead needs {position.dim} position and velocity coordinates, "
                                    f"got {pos_dims} and {vel_dims}")
    now = Lift(position, pos_dims, n)
    J = np.array(now.J)
    J[np.arange(position.dim), vel_dims] += tau
    ahead = At(position, J)
    return PolySmoothMin(now, ahead, k) if poly else SmoothMin([now, ahead], k)


def poly_min_of(nodes, k: float) -> Node:
    """Left fold of `PolySmoothMin` over several nodes (one node: itself)."""
    nodes = list(nodes)
    out = _node(nodes[0], "an operand of poly_min_of")
    for nd in nodes[1:]:
        out = PolySmoothMin(out, nd, k)
    return out


def box_outside(lo, hi, k: float, *, poly: bool = True) -> Node:
    """Smooth max over the faces of the box [lo, hi]: ``max_i max(lo_i - x_i, x_i - hi_i)``,
    negative inside the box, an under-estimate of the exact max (the space platform's avoid
    boxes, with ``poly=True``: max over the axes of the max over each axis' two faces)."""
    lo = _vector(lo, "lo of box_outside")
    hi = _vector(hi, "hi of box_outside", dim=lo.size)
    d = lo.size
    axes = []
    for i in range(d):
        e = np.zeros(d)
        e[i] = 1.0
        pair = (Affine(-e, lo[i]), Affine(e, -hi[i]))
        axes.append(PolySmoothMax(*pair, k) if poly else SmoothMax(list(pair), k))
    if len(axes) == 1:
        return axes[0]
    if not poly:
        return SmoothMax(axes, k)
    out = axes[0]
    for a in axes[1:]:
        out = PolySmoothMax(out, a, k)
    return out


# ------------------------------------------------------------------ points where it matters
def _postorder(node: Node):
    for c in node.children:
        yield from _postorder(c)
    yield node


def critical_points(expr: Node, pool, rng: np.random.Generator, n: int = 64,
                    scale: float = 1.0) -> np.ndarray:
    """States next to the zero level of ``expr`` and next to every smooth min/max switch.

    For the root and for every combinator of the tree, ``n`` segments joining two ``pool``
    states on either side (h > 0 vs h <= 0; a different dominant operand, from the numpy
    evaluation of the operands) are bisected (50 halvings) to the crossing; the crossings are
    returned with copies displaced by ``scale 10^-u`` (u uniform in [0, 8]) in a random
    direction, so that the blending bands of the smooth operators (width about 1/k) are
    crossed at every scale.  A test whose pool holds no such pair contributes nothing.
    Returns (m, dim) states (m <= 2 n (1 + number of combinators)).
    """
    pool = _points(pool, expr.dim)
    tests = [lambda Y: expr.value(Y) > 0.0]
    # in the order their operands are recorded by `_eval` (children first: post-order)
    combinators = [nd for nd in _postorder(expr) if isinstance(nd, (_LogSumExp, _Poly))]

    def dominant(j):
        nd = combinators[j]
        s = 1.0 if isinstance(nd, (SmoothMax, PolySmoothMax)) else -1.0

        def test(Y):
            tape: list = []
            expr._eval(Y, 0, tape)
            return np.argmax(s * tape[j], axis=1)
        return test

    tests += [dominant(j) for j in range(len(combinators))]
    out = [np.empty((0, expr.dim))]
    for test in tests:
        lab = test(pool)
        first = np.flatnonzero(lab == lab[0])
        other = np.flatnonzero(lab != lab[0])
        if other.size == 0:
            continue
        ia = rng.choice(first, size=n)
        ib = rng.choice(other, size=n)
        A, B = pool[ia].copy(), pool[ib].copy()
        la = lab[ia]
        for _ in range(50):
            M = 0.5 * (A + B)
            same = test(M) == la
            A[same] = M[same]
            B[~same] = M[~same]
        C = 0.5 * (A + B)
        u = rng.uniform(0.0, 8.0, size=n)
        D = rng.standard_normal((n, expr.dim))
        D /= np.maximum(np.linalg.norm(D, axis=1, keepdims=True), 1e-300)
        out += [C, C + (scale * 10.0 ** -u)[:, None] * D]
    return np.vstack(out)


# ------------------------------------------------------------------ compiled path
def compile_field(expr: Node, sigma=None):
    """The compiled kernels of ``expr`` (`beliefcert.geometry_kernel.CompiledField`):
    ``value(X)``, ``with_trace(X) -> (h, grad, tr(sigma sigma^T hess))`` (needs ``sigma``,
    (dim, q)) and ``all(X) -> (h, grad, hess)``; compiled once per tree structure."""
    from .geometry_kernel import CompiledField

    return CompiledField(expr, sigma)


def tree_trace(method):
    """Mark a problem's ``barrier_with_trace`` as exactly ``compiled_for(self).with_trace(X)``
    (the compiled trace kernel of its ``barrier_geometry()`` tree, `beliefcert.geometry_kernel`).

    The BCBF filter then embeds that tree's code in its rows kernel (one pass over the
    particles for h, grad h, the trace and the rows, no (N, n) temporaries), which computes
    the same numbers; it does so only for frozen dataclasses (the tree cannot change)."""
    method.compiled_tree_trace = True
    return method


class GeometricBarrier:
    """Mixin for a problem whose barrier is a geometry tree: define ``barrier_geometry()``.

    It supplies the whole barrier interface of the contract from that one method:
    ``barrier`` (compiled h), ``barrier_with_trace`` and ``barrier_all`` (compiled, the BCBF
    fast paths), and ``barrier_grad`` / ``barrier_hess`` from the numpy evaluation (the
    generic reference that `check_problem` compares the compiled kernels against).  The
    compiled field is cached per instance of a frozen dataclass (``sigma`` and the tree must
    then not change); other classes rebuild the tree at every call (still one kernel per
    structure per process).
    """

    def barrier_geometry(self) -> Node:   # pragma: no cover - to be defined by the problem
        raise NotImplementedError("define barrier_geometry() returning a beliefcert.geometry.Node")

    def _compiled_barrier(self):
        from .geometry_kernel import compiled_for

        return compiled_for(self)

    def barrier(self, X):
        return self._compiled_barrier().value(X)

    def barrier_grad(self, X):
        return self.barrier_geometry().field(X).grad

    def barrier_hess(self, X):
        return self.barrier_geometry().field(X).hess

    def barrier_all(self, X):
        """(h, grad, hess) in one compiled pass."""
        return self._compiled_barrier().all(X)

    @tree_trace
    def barrier_with_trace(self, X):
        """(h, grad h, tr(sigma sigma^T hess h)) in one compiled pass (the BCBF's fast path)."""
        return self._compiled_barrier().with_trace(X)
