"""Standard normal variates: numpy's exact numbers, about 2.5x faster.

The Euler-Maruyama step of every particle (Eq. BeliefDynamics) draws ``N x q`` standard
normals per fine step; at the space platform's 8000 particles that was ~0.18 ms of a 0.5 ms
propagation (numpy's ``Generator.standard_normal``).  `standard_normal` gives **the same
numbers and leaves the generator in the same state** as ``rng.standard_normal(size)`` does,
so every seeded episode, table and test is unchanged, but draws them in one compiled loop:

* the ``PCG64`` bit generator (numpy's default, XSL-RR output of a 128-bit LCG) stepped
  inline, its 64 x 64 -> 128-bit product one machine multiply (an LLVM ``i128`` intrinsic);
* numpy's 256-layer ziggurat (``random_standard_normal`` of numpy's ``distributions.c``)
  with its tables (numba's port of them), its tail (``idx == 0``) and wedge rejections, and
  the sign applied without a branch (a multiply by +-1, exact).

The state goes in and out through ``bit_generator.state`` (about 3 us per call), under the
bit generator's lock.  Anything else falls back to numpy itself: another bit generator
(``Philox``, ``MT19937``, a subclass), a non-contiguous ``out``, fewer than `MIN_COMPILED`
numbers (where numpy's call is cheaper than the state round trip; the stream is the same
either way), or an installation where the first compiled draw in the process does not
reproduce numpy's numbers (`compiled_available` checks 20,000 of them once; numba's tables
are a private module, so a future numba could move them).

Measured on the shared 2-core machine, 2026-12-22: 16,000 normals (8000 particles x 2
channels) 0.075 ms against numpy's 0.18 ms; 20,000,000 draws from one seed equal to numpy's
bit for bit, the generator's next output equal too (``tests/test_normals.py``).
"""
from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["MIN_COMPILED", "compiled_available", "standard_normal"]

#: below this many numbers numpy's own call is used (same stream; the compiled path's state
#: round trip costs ~3 us, numpy's per-call overhead ~1 us)
MIN_COMPILED = 256

_MASK64 = (1 << 64) - 1
_MUL_HI = np.uint64(2549297995355413924)      # PCG_DEFAULT_MULTIPLIER_128, high and low words
_MUL_LO = np.uint64(4865540595714422341)

try:                                           # numba's port of numpy's ziggurat tables
    from numba.np.random import _constants as _zc
    _KI = np.ascontiguousarray(_zc.ki_double, dtype=np.uint64)
    _WI = np.ascontiguousarray(_zc.wi_double, dtype=np.float64)
    _FI = np.ascontiguousarray(_zc.fi_double, dtype=np.float64)
    _R = float(_zc.ziggurat_nor_r)
    _INV_R = float(_zc.ziggurat_nor_inv_r)
    _TABLES = _KI.shape == (256,) and _WI.shape == (256,) and _FI.shape == (256,)
except Exception:                              # pragma: no cover - numba without the tables
    _KI = np.zeros(256, np.uint64)
    _WI = _FI = np.zeros(256)
    _R = _INV_R = 1.0
    _TABLES = False

if _TABLES:
    from llvmlite import ir as _ir
    from numba.core import types as _types
    from numba.extending import intrinsic

    @intrinsic
    def _mul_128(typingctx, a, b):
        """(high, low) 64-bit words of the full product of two uint64 (one ``mul``)."""
        sig = _types.UniTuple(_types.uint64, 2)(_types.uint64, _types.uint64)

        def codegen(context, builder, signature, args):
            i128 = _ir.IntType(128)
            p = builder.mul(builder.zext(args[0], i128), builder.zext(args[1], i128))
            hi = builder.trunc(builder.lshr(p, _ir.Constant(i128, 64)), _ir.IntType(64))
            lo = builder.trunc(p, _ir.IntType(64))
            return context.make_tuple(builder, signature.return_type, (hi, lo))
        return sig, codegen

    @numba.njit(cache=True, inline="always")
    def _next64(st):
        """PCG64's next output: state = state * M + inc (mod 2^128), then XSL-RR of it."""
        s_hi, s_lo = st[0], st[1]
        hi, lo = _mul_128(s_lo, _MUL_LO)
        hi = hi + s_lo * _MUL_HI + s_hi * _MUL_LO
        lo2 = lo + st[3]
        hi = hi + st[2] + (np.uint64(1) if lo2 < lo else np.uint64(0))
        st[0] = hi
        st[1] = lo2
        x = hi ^ lo2
        rot = hi >> np.uint64(58)
        return (x >> rot) | (x << ((np.uint64(64) - rot) & np.uint64(63)))

    @numba.njit(cache=True, inline="always")
    def _next_double(st):
        return np.float64(_next64(st) >> np.uint64(11)) * (1.0 / 9007199254740992.0)

    @numba.njit(cache=True)
    def _fill(st, out, ki, wi, fi, r_tail, inv_r):
        """numpy's ``random_standard_normal`` into every element of ``out`` (1-D), in order."""
        for i in range(out.shape[0]):
            while True:
                r = _next64(st)
                idx = r & np.uint64(0xFF)
                r >>= np.uint64(8)
                sign = r & np.uint64(1)
                rabs = (r >> np.uint64(1)) & np.uint64(0x000FFFFFFFFFFFFF)
                x = np.float64(rabs) * wi[idx] * (1.0 - 2.0 * np.float64(sign))
                if rabs < ki[idx]:
                    out[i] = x                     # 99.3% of the draws
                    break
                if idx == 0:                       # the tail beyond r (Marsaglia)
                    while True:
                        xx = -inv_r * math.log1p(-_next_double(st))
                        yy = -math.log1p(-_next_double(st))
                        if yy + yy > xx * xx:
                            out[i] = -(r_tail + xx) if (rabs >> np.uint64(8)) & np.uint64(1) else r_tail + xx
                            break
                    break
                if (fi[idx - 1] - fi[idx]) * _next_double(st) + fi[idx] < math.exp(-0.5 * x * x):
                    out[i] = x                     # the wedge
                    break


def _compiled_fill(rng: np.random.Generator, flat: np.ndarray) -> None:
    bg = rng.bit_generator
    with bg.lock:
        state = bg.state
        pcg = state["state"]
        st = np.array([pcg["state"] >> 64, pcg["state"] & _MASK64,
                       pcg["inc"] >> 64, pcg["inc"] & _MASK64], dtype=np.uint64)
        _fill(st, flat, _KI, _WI, _FI, _R, _INV_R)
        pcg["state"] = (int(st[0]) << 64) | int(st[1])
        bg.state = state


_CHECKED: bool | None = None


def compiled_available() -> bool:
    """True when the compiled path reproduces numpy here (checked once per process: 20,000
    draws and the generator's next output from a fixed seed)."""
    global _CHECKED
    if _CHECKED is None:
        ok = _TABLES
        if ok:
            try:
                a, b = np.random.default_rng(20261222), np.random.default_rng(20261222)
                want = a.standard_normal(20_000)
                got = np.empty(20_000)
                _compiled_fill(b, got)
                ok = bool(np.array_equal(want, got)) and a.random() == b.random()
            except Exception:                  # pragma: no cover - a numba that cannot build it
                ok = False
        _CHECKED = ok
    return _CHECKED


def standard_normal(rng: np.random.Generator, size=None, *, out: np.ndarray | None = None):
    """``rng.standard_normal(size)`` (or into ``out``, float64): the same numbers, the same
    generator state afterwards, compiled for numpy's default ``PCG64`` (module docstring)."""
    if out is None:
        n = 1 if size is None else math.prod((size,) if np.isscalar(size) else size)
        if (n < MIN_COMPILED or type(getattr(rng, "bit_generator", None)) is not np.random.PCG64
                or not compiled_available()):
            return rng.standard_normal(size)
        res = np.empty(size if size is not None else ())
        _compiled_fill(rng, res.reshape(-1))
        return res if size is not None else float(res)
    if (out.size < MIN_COMPILED or out.dtype != np.float64 or not out.flags.c_contiguous
            or type(getattr(rng, "bit_generator", None)) is not np.random.PCG64
            or not compiled_available()):
        return rng.standard_normal(out=out)
    _compiled_fill(rng, out.reshape(-1))
    return out
