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

The loop steps the generator's state where numpy keeps it (numpy's ``pcg64_state``: a
pointer to the 128-bit state and increment, low words first; about 1 us per call), under the
bit generator's lock; where that layout cannot be confirmed (another numpy series, or the
words read back differ from ``bit_generator.state``) the state goes in and out through
``bit_generator.state`` instead (a dict of Python ints, about 6 us per call).  Anything else falls back to numpy itself: another bit generator
(``Philox``, ``MT19937``, a subclass), a non-contiguous ``out``, fewer than `MIN_COMPILED`
numbers (where numpy's call is cheaper than the state round trip; the stream is the same
either way), or an installation where the first compiled draw in the process does not
reproduce numpy's numbers (`compiled_available` checks 20,000 of them once; numba's tables
are a private module, so a future numba could move them).

Measured on the shared 2-core machine, 2026-12-22: 16,000 normals (8000 particles x 2
channels) 0.072 ms against numpy's 0.19 ms, 2000 (a training belief) 10 us against 25 us; 20,000,000 draws from one seed equal to numpy's
bit for bit, the generator's next output equal too (``tests/test_normals.py``).
"""
from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["MIN_COMPILED", "compiled_available", "standard_normal"]

#: below this many numbers numpy's own call is used (same stream; at 64 the two take the same
#: 1.6 us here, at 2000 the compiled path 10 us against numpy's 25 us)
MIN_COMPILED = 64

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
        """PCG64's next output: state = state * M + inc (mod 2^128), then XSL-RR of it.
        ``st`` = (state low, state high, inc low, inc high): numpy's own memory order."""
        s_lo, s_hi = st[0], st[1]
        hi, lo = _mul_128(s_lo, _MUL_LO)
        hi = hi + s_lo * _MUL_HI + s_hi * _MUL_LO
        lo2 = lo + st[2]
        hi = hi + st[3] + (np.uint64(1) if lo2 < lo else np.uint64(0))
        st[0] = lo2
        st[1] = hi
        x = hi ^ lo2
        rot = hi >> np.uint64(58)
        return (x >> rot) | (x << ((np.uint64(64) - rot) & np.uint64(63)))

    @intrinsic
    def _u64_ptr(typingctx, addr):
        """The integer address ``addr`` as a ``uint64*``."""
        sig = _types.CPointer(_types.uint64)(_types.intp)

        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], context.get_value_type(signature.return_type))
        return sig, codegen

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


    @numba.njit(cache=True)
    def _fill_in_place(state_address, out, ki, wi, fi, r_tail, inv_r):
        """`_fill` on the generator's own state: numpy's ``pcg64_state`` at ``state_address``
        starts with a pointer to the (state, inc) pair of 128-bit words, low word first."""
        pcg = _u64_ptr(state_address)[0]
        _fill(numba.carray(_u64_ptr(numba.intp(pcg)), (4,)), out, ki, wi, fi, r_tail, inv_r)


def _fill_via_state(rng: np.random.Generator, flat: np.ndarray) -> None:
    """`_fill` through ``bit_generator.state`` (a dict of Python ints: ~6 us per call)."""
    bg = rng.bit_generator
    with bg.lock:
        state = bg.state
        pcg = state["state"]
        st = np.array([pcg["state"] & _MASK64, pcg["state"] >> 64,
                       pcg["inc"] & _MASK64, pcg["inc"] >> 64], dtype=np.uint64)
        _fill(st, flat, _KI, _WI, _FI, _R, _INV_R)
        pcg["state"] = (int(st[1]) << 64) | int(st[0])
        bg.state = state


def _fill_direct(rng: np.random.Generator, flat: np.ndarray) -> None:
    """`_fill` on the state in the generator's memory (~1 us per call)."""
    bg = rng.bit_generator
    with bg.lock:
        _fill_in_place(bg.ctypes.state_address, flat, _KI, _WI, _FI, _R, _INV_R)


def _state_words(bg) -> tuple[int, int] | None:
    """(state, inc) read from ``bg``'s memory as `_fill_in_place` reads them, or None where
    that memory is not laid out so (checked before the compiled code ever touches it)."""
    import ctypes

    try:
        pcg = ctypes.c_void_p.from_address(bg.ctypes.state_address).value
        if not pcg:
            return None
        w = (ctypes.c_uint64 * 4).from_address(pcg)
        return (int(w[1]) << 64) | int(w[0]), (int(w[3]) << 64) | int(w[2])
    except Exception:                          # pragma: no cover - no ctypes interface
        return None


def _direct_layout_ok() -> bool:
    """Whether numpy keeps PCG64's state as `_fill_in_place` expects: the numpy series whose
    ``pcg64_state`` is known (1.17-2.x), and the words read from memory equal
    ``bit_generator.state`` for two generators."""
    if int(np.__version__.split(".")[0]) not in (1, 2):
        return False
    for seed in (1, 2**100 + 3):
        bg = np.random.PCG64(seed)
        st = bg.state["state"]
        if _state_words(bg) != (st["state"], st["inc"]):
            return False
    return True


_compiled_fill = _fill_via_state


_CHECKED: bool | None = None


def compiled_available() -> bool:
    """True when the compiled path reproduces numpy here (checked once per process: 20,000
    draws and the generator's next output from a fixed seed)."""
    global _CHECKED, _compiled_fill
    if _CHECKED is None:
        ok = False
        if _TABLES:
            fills = ([_fill_direct] if _direct_layout_ok() else []) + [_fill_via_state]
            for fill in fills:                 # the in-place state first, the dict second
                if _reproduces_numpy(fill):
                    _compiled_fill, ok = fill, True
                    break
        _CHECKED = ok
    return _CHECKED


def _reproduces_numpy(fill) -> bool:
    try:
        a, b = np.random.default_rng(20261222), np.random.default_rng(20261222)
        want = a.standard_normal(20_000)
        got = np.empty(20_000)
        fill(b, got)
        return bool(np.array_equal(want, got)) and a.random() == b.random()
    except Exception:                          # pragma: no cover - a numba that cannot build it
        return False


def standard_normal(rng: np.random.Generator, size=None, *, out: np.ndarray | None = None):
    """``rng.standard_normal(size)`` (or into ``out``, float64): the same numbers, the same
    generator state afterwards, compiled for numpy's default ``PCG64`` (module docstring)."""
    n = out.size if out is not None else math.prod(np.atleast_1d(size)) if size is not None else 1
    if (n < MIN_COMPILED or type(getattr(rng, "bit_generator", None)) is not np.random.PCG64
            or (out is not None and (out.dtype != np.float64 or not out.flags.c_contiguous))
            or not compiled_available()):
        return rng.standard_normal(size) if out is None else rng.standard_normal(out=out)
    res = np.empty(size) if out is None else out
    _compiled_fill(rng, res.reshape(-1))
    return res
