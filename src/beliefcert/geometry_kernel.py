"""Compile a geometry tree (`beliefcert.geometry.Node`) into one numba kernel for all particles.

The kernel is generated from the tree's *structure* (node kinds, dimensions, the sparsity of
the affine normals and of the ``At`` matrices, and, for the trace, the sparsity of
``sigma sigma^T``) as straight-line scalar code per particle: each node contributes a few
lines for its value, its gradient entries and only the Hessian entries its parent needs
(structurally zero entries are not computed at all).  All numbers (normals, offsets, centres,
radii, sharpness k, look-ahead tau, ...) are read from a parameter vector at run time, so trees
that differ only in their numbers share one compiled kernel.

Three kernels per structure, compiled on first use:

* ``value``  -> h (what the belief's history state needs at every propagation step);
* ``trace``  -> h, grad h and ``T = tr(sigma sigma^T hess h)`` (what the BCBF rows need;
  Def. RCBF: the Ito term is ``1/2 T``), without building the (N, n, n) Hessian;
* ``hess``   -> h, grad h and the full Hessian (``barrier_all``).

Each has a serial loop and a ``numba.prange`` loop; the latter is used from `PARALLEL_MIN`
particles on (as the space platform's hand-written kernel; below it the thread start costs
more than it saves), and numba's thread count is the one the process allows (the evaluation
workers set ``NUMBA_NUM_THREADS=1``, `beliefcert.executors`), so no oversubscription.

The operations mirror the numpy reference (`beliefcert.geometry`) term by term, so the two
agree to rounding (about 1e-15 relative; `check_problem` requires 1e-10).

Compiled code is cached on disk by numba (``cache=True``): the generated source is written
once to ``$BELIEFCERT_KERNEL_CACHE`` (default ``~/.cache/beliefcert/kernels``; ``off``
disables the disk cache) under a name that is the hash of its text, and imported from there,
so a new process (a CLI call, a spawned worker) loads the machine code instead of compiling
(about 1 s per kernel).  Where the folder cannot be written the kernel is compiled in memory.
"""
from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import threading
import weakref
from dataclasses import is_dataclass
from pathlib import Path

import numpy as np

from . import geometry as geo
from .errors import InvalidParameterError

__all__ = ["CompiledField", "LARGE_KERNEL_LINES", "LargeKernelWarning", "PARALLEL_MIN", "compiled_for",
           "kernel_source"]

#: particle count from which the kernels run on all the cores numba is allowed
PARALLEL_MIN = 32768
#: a two-operand log-sum-exp skips exp and log where the exponents differ by more than this
#: (the smaller weight is then below exp(-40) = 4e-18, and 1 + it rounds to 1)
SKIP = 40.0

_LOCK = threading.Lock()
_MODULES: dict = {}          # (structure, mode, S pattern) -> loaded module (serial, parallel)


def _f(v: float) -> str:
    """A float literal that reads back to the same double."""
    return repr(float(v))


class _Emitter:
    def __init__(self):
        self.pre: list[str] = []
        self.body: list[str] = []
        self.n_params = 0
        self.n_vars = 0
        self.depth = 2

    def param(self) -> str:
        name = f"c{self.n_params}"
        self.pre.append(f"    {name} = p[{self.n_params}]")
        self.n_params += 1
        return name

    def const(self, expr: str) -> str:
        """A value computed once before the loop (from parameters only)."""
        name = f"k{len(self.pre)}"
        self.pre.append(f"    {name} = {expr}")
        return name

    def v(self, expr: str) -> str:
        name = f"v{self.n_vars}"
        self.n_vars += 1
        self.line(f"{name} = {expr}")
        return name

    def fresh(self) -> str:
        name = f"v{self.n_vars}"
        self.n_vars += 1
        return name

    def line(self, s: str) -> None:
        self.body.append("    " * self.depth + s)


def _sum(terms: list[str]) -> str | None:
    return None if not terms else (terms[0] if len(terms) == 1 else "(" + " + ".join(terms) + ")")


def _key(a: int, b: int) -> tuple:
    return (a, b) if a <= b else (b, a)


def _emit(node, em: _Emitter, xs: list, level: int, need: frozenset):
    """Code for ``node`` at the input variables ``xs``: (h, grad [str | None], {(a, b): str})."""
    kind = node.structure()[0]
    return _EMITTERS[kind](node, em, xs, level, need)


def _emit_affine(node, em, xs, level, need):
    c = em.param()
    a = {j: em.param() for j in range(node.dim) if node.a[j] != 0.0}
    terms = [f"{xs[j]} * {a[j]}" for j in sorted(a)]
    h = em.v(f"{_sum(terms)} + {c}") if terms else c
    return h, [a.get(j) for j in range(node.dim)], {}


def _emit_disc(node, em, xs, level, need):
    cs = [em.param() for _ in range(node.dim)]
    R = em.param()
    D = [em.v(f"{xs[j]} - {cs[j]}") for j in range(node.dim)]
    r2 = em.v(_sum([f"{d} * {d}" for d in D]))
    r = em.v(f"max(sqrt({r2}), 1e-12)")
    h = em.v(f"{r} - {R}")
    if level == 0:
        return h, None, {}
    nrm = [em.v(f"{d} / {r}") for d in D]
    H = {}
    if level == 2:
        for a, b in sorted(need):
            H[(a, b)] = em.v(f"({'1.0' if a == b else '0.0'} - {nrm[a]} * {nrm[b]}) / {r}")
    return h, nrm, H


def _pow(x: str, e: int) -> str:
    """x^e for a small integer e >= 0 by multiplications (numba's ``**`` calls pow, ~20 ns)."""
    return "1.0" if e == 0 else "(" + " * ".join([x] * e) + ")"


def _emit_superellipse(node, em, xs, level, need):
    d, P = node.dim, node.power
    k = float(P)
    cs = [em.param() for _ in range(d)]
    ha = [em.param() for _ in range(d)]
    scale = em.param()
    D = [em.v(f"({xs[j]} - {cs[j]}) / {ha[j]}") for j in range(d)]
    S = em.v(f"max({_sum([_pow(x, P) for x in D])}, 1e-300)")
    s = em.v(f"{S} ** {_f(1.0 / k)}")
    h = em.v(f"{scale} * ({s} - 1.0)")
    if level == 0:
        return h, None, {}
    dS = [em.v(f"{_f(k)} * {_pow(D[j], P - 1)} / {ha[j]}") for j in range(d)]
    c1 = em.v(f"{_f(1.0 / k)} * {S} ** {_f(1.0 / k - 1.0)}")
    g = [em.v(f"{scale} * ({c1} * {dS[j]})") for j in range(d)]
    H = {}
    if level == 2 and need:
        c2 = em.v(f"{_f((1.0 / k) * (1.0 / k - 1.0))} * {S} ** {_f(1.0 / k - 2.0)}")
        for a, b in sorted(need):
            t = f"{c2} * {dS[a]} * {dS[b]}"
            if a == b:
                d2 = f"{_f(k * (k - 1))} * {_pow(D[a], P - 2)} / ({ha[a]} * {ha[a]})"
                t = f"{t} + {c1} * ({d2})"
            H[(a, b)] = em.v(f"{scale} * ({t})")
    return h, g, H


def _emit_lse(node, em, xs, level, need):
    kk = em.param()
    shift = em.param() if node.sign > 0 else None
    kids = [_emit(c, em, xs, level, need) for c in node.children]
    sk = em.const(f"{_f(node.sign)} * {kk}")
    z = [em.v(f"{sk} * {hj}") for hj, _, _ in kids]
    J = len(z)
    e = [em.fresh() for _ in range(J)]
    zm = em.fresh()
    se = em.fresh()
    lse = em.fresh()
    if J == 2:
        # exp(0) = 1 exactly: one exp instead of two, same numbers as the reference.  Where
        # the smaller exponent is below -SKIP the other weight e < 4e-18 is dropped: 1 + e
        # rounds to 1 there anyway (log(1) = 0 exactly), so only the weight's contribution
        # to the gradient (< 4e-18 relative) is lost, and the exp and the log are saved.
        for first, (j0, j1) in (("if", (0, 1)), ("else", (1, 0))):
            em.line(f"if {z[0]} >= {z[1]}:" if first == "if" else "else:")
            em.line(f"    {zm} = {z[j0]}")
            em.line(f"    {e[j0]} = 1.0")
            em.line(f"    if {z[j1]} - {z[j0]} < {_f(-SKIP)}:")
            em.line(f"        {e[j1]} = 0.0")
            em.line(f"        {se} = 1.0")
            em.line(f"        {lse} = 0.0")
            em.line("    else:")
            em.line(f"        {e[j1]} = exp({z[j1]} - {z[j0]})")
            em.line(f"        {se} = {e[0]} + {e[1]}")
            em.line(f"        {lse} = log({se})")
    else:
        em.line(f"{zm} = max({', '.join(z)})")
        for j in range(J):
            em.line(f"{e[j]} = exp({z[j]} - {zm})")
        em.line(f"{se} = {' + '.join(e)}")
        em.line(f"{lse} = log({se})")
    h = em.v(f"({_f(node.sign)} * ({lse} + {zm})) / {kk}")
    if shift is not None:
        h = em.v(f"{h} - {shift}")
    if level == 0:
        return h, None, {}
    w = [em.v(f"{e[j]} / {se}") for j in range(J)]
    g = []
    for dd in range(node.dim):
        t = _sum([f"{w[j]} * {kids[j][1][dd]}" for j in range(J) if kids[j][1][dd] is not None])
        g.append(None if t is None else em.v(t))
    H = {}
    if level == 2:
        for a, b in sorted(need):
            hw = _sum([f"{w[j]} * {kids[j][2][(a, b)]}" for j in range(J) if (a, b) in kids[j][2]])
            o = _sum([f"{w[j]} * {kids[j][1][a]} * {kids[j][1][b]}" for j in range(J)
                      if kids[j][1][a] is not None and kids[j][1][b] is not None])
            gg = f"{g[a]} * {g[b]}" if g[a] is not None and g[b] is not None else None
            if o is None and hw is None and gg is None:
                continue
            if gg is None:
                outer = o if o is not None else "0.0"
            else:
                outer = f"({o} - {gg})" if o is not None else f"(0.0 - {gg})"
            t = f"{sk} * {outer}"
            H[(a, b)] = em.v(f"{hw} + {t}" if hw is not None else t)
    return h, g, H


def _neg_field(em, f):
    h, g, H = f
    return (em.v(f"-{h}"), None if g is None else [None if x is None else em.v(f"-{x}") for x in g],
            {key: em.v(f"-{x}") for key, x in H.items()})


def _poly_min_code(em, a, b, kk, level, need, dim):
    """`poly_smooth_min` of two emitted fields.  Outside the band (|a - b| >= k) it is the
    exact min and the kernel takes the smaller operand as it is (as the space platform's
    hand-written kernel; the reference's formula gives the same to rounding), inside the
    band the formula of `beliefcert.geometry.poly_smooth_min` term by term."""
    ha, ga, Ha = a
    hb, gb, Hb = b
    d = em.v(f"{ha} - {hb}")
    ad = em.v(f"abs({d})")
    h = em.fresh()
    g = [None] * dim if level == 0 else [None if ga[j] is None and gb[j] is None else em.fresh()
                                          for j in range(dim)]
    keys = set()
    if level == 2:
        keys = {key for key in need if key in Ha or key in Hb
                or (g[key[0]] is not None and g[key[1]] is not None)}
    H = {key: em.fresh() for key in sorted(keys)}
    em.line(f"if {ad} >= {kk}:")
    for cond, (hs, gs, Hs) in (("if", a), ("else", b)):
        em.depth += 1
        em.line(f"if {d} < 0.0:" if cond == "if" else "else:")
        em.depth += 1
        em.line(f"{h} = {hs}")
        for j in range(dim):
            if g[j] is not None:
                em.line(f"{g[j]} = {gs[j] or '0.0'}")
        for key, name in H.items():
            em.line(f"{name} = {Hs.get(key, '0.0')}")
        em.depth -= 2
    em.line("else:")
    em.depth += 1
    hh = em.v(f"({kk} - {ad}) / {kk}")
    k6 = em.const(f"{kk} / 6.0")
    em.line(f"{h} = 0.5 * ({ha} + {hb}) - (0.5 * {ad} + {k6} * ({hh} * {hh} * {hh}))")
    if level >= 1:
        sg = em.v(f"1.0 if {d} > 0.0 else (-1.0 if {d} < 0.0 else 0.0)")
        p1 = em.v(f"{sg} * 0.5 * (1.0 - {hh} * {hh})")
        gd = []
        for j in range(dim):
            if g[j] is None:
                gd.append(None)
                continue
            xs, ys = ga[j] or "0.0", gb[j] or "0.0"
            gd.append(em.v(f"{xs} - {ys}"))
            em.line(f"{g[j]} = 0.5 * ({xs} + {ys}) - {p1} * {gd[-1]}")
        if H:
            p2 = em.v(f"{hh} / {kk}")
        for key, name in H.items():
            x, y = Ha.get(key), Hb.get(key)
            i, j = key
            t = None
            if x is not None or y is not None:
                xs, ys = x or "0.0", y or "0.0"
                t = f"(0.5 * ({xs} + {ys}) - {p1} * ({xs} - {ys}))"
            if gd[i] is not None and gd[j] is not None:
                q = f"{p2} * {gd[i]} * {gd[j]}"
                t = f"{t} - {q}" if t is not None else f"-({q})"
            em.line(f"{name} = {t}")
    em.depth -= 1
    return h, (None if level == 0 else g), H


def _emit_poly_min(node, em, xs, level, need):
    kk = em.param()
    a, b = (_emit(c, em, xs, level, need) for c in node.children)
    return _poly_min_code(em, a, b, kk, level, need, node.dim)


def _emit_poly_max(node, em, xs, level, need):
    kk = em.param()
    a, b = (_emit(c, em, xs, level, need) for c in node.children)
    m = _poly_min_code(em, _neg_field(em, a), _neg_field(em, b), kk, level, need, node.dim)
    h, g, H = _neg_field(em, m)
    k6 = em.const(f"{kk} / 6.0")
    return em.v(f"{h} - {k6}"), g, H


def _emit_at(node, em, xs, level, need):
    m, n = node.J.shape
    Jv = {}
    for i in range(m):
        for j in range(n):
            if node.J[i, j] != 0.0:
                Jv[(i, j)] = em.param()
    off = [em.param() for _ in range(m)] if node.offset is not None else None
    qs = []
    for i in range(m):
        t = _sum([f"{xs[j]} * {Jv[(i, j)]}" for j in range(n) if (i, j) in Jv])
        if off is not None:
            t = f"{t} + {off[i]}" if t is not None else off[i]
        qs.append(em.v(t) if t is not None else "0.0")
    col = {j: [i for i in range(m) if (i, j) in Jv] for j in range(n)}
    child_need = frozenset(_key(i, k) for a, b in need for i in col[a] for k in col[b])
    h, gc, Hc = _emit(node.children[0], em, qs, level, child_need)
    if level == 0:
        return h, None, {}
    g = []
    for j in range(n):
        t = _sum([f"{gc[i]} * {Jv[(i, j)]}" for i in col[j] if gc[i] is not None])
        g.append(None if t is None else em.v(t))
    H = {}
    if level == 2:
        for a, b in sorted(need):
            t = _sum([f"{Jv[(i, a)]} * {Hc[_key(i, k)]} * {Jv[(k, b)]}" for i in col[a] for k in col[b]
                      if _key(i, k) in Hc])
            if t is not None:
                H[(a, b)] = em.v(t)
    return h, g, H


_EMITTERS = {
    "affine": _emit_affine,
    "disc": _emit_disc,
    "superellipse": _emit_superellipse,
    "lse_min": _emit_lse,
    "lse_max": _emit_lse,
    "poly_min": _emit_poly_min,
    "poly_max": _emit_poly_max,
    "at": _emit_at,
}

_ARGS = {"value": "X, p, H", "trace": "X, p, Sv, H, G, T", "hess": "X, p, H, G, HH"}


def kernel_parts(expr, mode: str, S_nz: tuple = ()):
    """The per-particle code of ``expr``'s ``mode`` kernel, for embedding in another kernel.

    Returns ``(pre, loads, body, h, g, T, H)``: ``pre`` the lines run once before the particle
    loop (parameters ``c*`` read from ``p``, constants ``k*``, and for 'trace' the entries
    ``s*`` of ``Sv``), ``loads`` the lines ``x{j} = X[i, j]``, ``body`` the straight-line code
    for particle ``i`` (indented for a loop body, 8 spaces), ``h`` the name of the value,
    ``g`` the gradient entries (names or ``'0.0'``, structurally zero ones), ``T`` the
    expression of ``tr(sigma sigma^T hess h)`` (mode 'trace'), ``H`` the emitted Hessian
    entries.  `kernel_source` writes exactly these lines, so a kernel that embeds them
    computes the same numbers (the BCBF rows kernel, `beliefcert.control.barrier`).
    The names used are ``X, p, Sv, i, x*, c*, k*, s*, v*``."""
    n = expr.dim
    em = _Emitter()
    xs = [f"x{j}" for j in range(n)]
    if mode == "value":
        level, need = 0, frozenset()
    elif mode == "trace":
        level, need = 2, frozenset(S_nz)
    elif mode == "hess":
        level, need = 2, frozenset((a, b) for a in range(n) for b in range(a, n))
    else:
        raise InvalidParameterError(f"unknown kernel mode {mode!r}")
    h, g, H = _emit(expr, em, xs, level, need)
    if em.n_params != len(expr.params()):   # the emitters and Node._params must agree
        raise AssertionError(f"geometry kernel: {em.n_params} parameters emitted, "
                             f"{len(expr.params())} in the tree")
    gs = None if g is None else [x if x is not None else "0.0" for x in g]
    T = None
    pre = list(em.pre)
    if mode == "trace":
        pre += [f"    s{e} = Sv[{e}]" for e in range(len(S_nz))]
        terms = []
        for e, (a, b) in enumerate(S_nz):
            if (a, b) in H:
                terms.append(f"s{e} * {H[(a, b)]}" if a == b else f"2.0 * s{e} * {H[(a, b)]}")
        T = " + ".join(terms) if terms else "0.0"
    loads = [f"        x{j} = X[i, {j}]" for j in range(n)]
    return pre, loads, list(em.body), h, gs, T, H


def kernel_source(expr, mode: str, S_nz: tuple = (), *, cache: bool = False) -> str:
    """The generated numba source of ``expr``'s ``mode`` kernel ('value', 'trace', 'hess').

    ``S_nz``: the (a, b), a <= b, non-zero entries of sigma sigma^T (mode 'trace')."""
    n = expr.dim
    pre, loads, body_lines, h, g, T, H = kernel_parts(expr, mode, S_nz)
    out = [f"        H[i] = {h}"]
    if mode in ("trace", "hess"):
        out += [f"        G[i, {j}] = {g[j]}" for j in range(n)]
    if mode == "trace":
        out.append(f"        T[i] = {T}")
    if mode == "hess":
        for a in range(n):
            for b in range(a, n):
                v = H.get((a, b), "0.0")
                out.append(f"        HH[i, {a}, {b}] = {v}")
                if a != b:
                    out.append(f"        HH[i, {b}, {a}] = {v}")
    src = ["# generated by beliefcert.geometry_kernel from the structure", f"# {expr.structure()!r}",
           f"# mode {mode!r}, sigma sigma^T pattern {tuple(S_nz)!r}",
           "import numba", "from math import exp, log, sqrt", ""]
    for name, rng, opts in (("serial", "range", "nogil=True"), ("parallel", "numba.prange", "parallel=True")):
        src += [f"@numba.njit(cache={cache}, {opts})", f"def {name}({_ARGS[mode]}):", *pre,
                f"    for i in {rng}(X.shape[0]):", *loads, *body_lines, *out, "", ""]
    return "\n".join(src)


# ------------------------------------------------------------------ loading (disk cache)
def _cache_dir() -> Path | None:
    env = os.environ.get("BELIEFCERT_KERNEL_CACHE")
    if env is not None and env.strip().lower() in ("off", "0", "no", "none", ""):
        return None
    if env:
        d = Path(env).expanduser()
    else:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        d = Path(base) / "beliefcert" / "kernels"
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    return d if os.access(d, os.W_OK) else None


#: generated kernels longer than this (source lines) are announced with a `LargeKernelWarning`
#: when first written: their compilation takes tens of seconds or more (docs/barrier.md)
LARGE_KERNEL_LINES = 2000


class LargeKernelWarning(UserWarning):
    """A geometry tree produced a kernel whose first compilation will be slow."""


def _warn_if_large(src: str, mode: str) -> None:
    n = src.count("\n")
    if n > LARGE_KERNEL_LINES:
        import warnings

        warnings.warn(f"the {mode!r} kernel of this barrier tree has {n} lines of generated code; "
                      f"compiling it takes tens of seconds to minutes (once per machine with the "
                      f"disk cache). The code grows with the number of nodes, and At / lookahead "
                      f"repeat their subtree; see docs/barrier.md", LargeKernelWarning, stacklevel=4)


def load_source(make_source, names: tuple, label: str, prefix: str = "geo"):
    """Compile generated numba source, through the disk cache where it can be written.

    ``make_source(cache: bool) -> str`` gives the module text with ``cache=True`` or ``False``
    in its decorators; ``names`` are the functions returned (a tuple, in that order).  The
    text is written once to the cache folder under the hash of its text and imported from
    there (numba then loads the machine code on later runs); else it is compiled in memory."""
    d = _cache_dir()
    if d is not None:
        src = make_source(True)
        digest = hashlib.sha256(src.encode()).hexdigest()[:24]
        path = d / f"{prefix}_{digest}.py"
        try:
            if not path.exists():
                _warn_if_large(src, label)
            if not path.exists() or path.read_text() != src:
                from .io import atomic_write_text

                atomic_write_text(path, src)
            name = f"beliefcert_{prefix}_{digest}"
            spec = importlib.util.spec_from_file_location(name, path)
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            sys.modules.setdefault(name, mod)
            return tuple(getattr(mod, n) for n in names)
        except OSError:
            pass
    src = make_source(False)
    _warn_if_large(src, label)
    ns: dict = {}
    exec(compile(src, f"<beliefcert generated kernel {label}>", "exec"), ns)
    return tuple(ns[n] for n in names)


def _load(expr, mode: str, S_nz: tuple):
    return load_source(lambda cache: kernel_source(expr, mode, S_nz, cache=cache),
                       ("serial", "parallel"), mode)


def _kernels(expr, mode: str, S_nz: tuple = ()):
    key = (expr.structure(), mode, S_nz)
    k = _MODULES.get(key)
    if k is None:
        with _LOCK:
            k = _MODULES.get(key)
            if k is None:
                k = _MODULES[key] = _load(expr, mode, S_nz)
    return k


# ------------------------------------------------------------------ the compiled field
class CompiledField:
    """The compiled kernels of a geometry tree (see the module doc); same results as
    ``expr.field`` to rounding.  ``sigma`` (dim, q) is needed for `with_trace` only."""

    def __init__(self, expr, sigma=None):
        if not isinstance(expr, geo.Node):
            raise InvalidParameterError(f"compile_field needs a geometry node, got {expr!r}")
        self.expr = expr
        self.dim = expr.dim
        self.p = np.ascontiguousarray(expr.params(), dtype=float)
        if sigma is None:
            self.S_nz, self.Sv = None, None
        else:
            sigma = np.asarray(sigma, dtype=float)
            if sigma.ndim != 2 or sigma.shape[0] != self.dim:
                raise InvalidParameterError(f"sigma must be ({self.dim}, q), got {sigma.shape}")
            S = sigma @ sigma.T
            a, b = np.nonzero(np.triu(S))
            self.S_nz = tuple((int(i), int(j)) for i, j in zip(a, b))
            self.Sv = np.ascontiguousarray(S[a, b])

    def _points(self, X) -> np.ndarray:
        X = np.ascontiguousarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != self.dim:
            raise InvalidParameterError(f"points must be (N, {self.dim}), got {X.shape}")
        return X

    def _pick(self, mode, N, S_nz=()):
        # the kernels are looked up once per mode: the lookup key is the tree's structure,
        # a walk over every node (0.15 ms per call on the space platform's tree, as much as a
        # sixth of a certify at 8000 particles); the tree is fixed once compiled (its
        # parameters were read in __init__)
        try:
            serial, parallel = self._kernels_of[(mode, S_nz)]
        except (AttributeError, KeyError):
            if not hasattr(self, "_kernels_of"):
                self._kernels_of = {}
            serial, parallel = self._kernels_of[(mode, S_nz)] = _kernels(self.expr, mode, S_nz)
        return parallel if N >= PARALLEL_MIN else serial

    def value(self, X) -> np.ndarray:
        X = self._points(X)
        h = np.empty(X.shape[0])
        self._pick("value", X.shape[0])(X, self.p, h)
        return h

    def with_trace(self, X):
        """(h (N,), grad (N, dim), tr(sigma sigma^T hess h) (N,))."""
        if self.S_nz is None:
            raise InvalidParameterError("with_trace needs the diffusion sigma (compile_field(expr, sigma))")
        X = self._points(X)
        N = X.shape[0]
        h, g, T = np.empty(N), np.empty((N, self.dim)), np.empty(N)
        self._pick("trace", N, self.S_nz)(X, self.p, self.Sv, h, g, T)
        return h, g, T

    def all(self, X) -> geo.Field:
        """(h, grad, hess) as a `beliefcert.geometry.Field`."""
        X = self._points(X)
        N = X.shape[0]
        h, g, H = np.empty(N), np.empty((N, self.dim)), np.empty((N, self.dim, self.dim))
        self._pick("hess", N)(X, self.p, h, g, H)
        return geo.Field(h, g, H)


_PER_PROBLEM: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _frozen(obj) -> bool:
    params = getattr(type(obj), "__dataclass_params__", None)
    return is_dataclass(obj) and params is not None and bool(params.frozen)


def compiled_for(problem) -> CompiledField:
    """The `CompiledField` of ``problem.barrier_geometry()`` with ``problem.sigma``; cached per
    instance for frozen dataclasses (immutable), rebuilt at every call otherwise."""
    if _frozen(problem):
        try:
            cf = _PER_PROBLEM.get(problem)
        except TypeError:      # unhashable or not weak-referenceable: no cache
            cf = None
        else:
            if cf is None:
                cf = CompiledField(problem.barrier_geometry(), problem.sigma)
                try:
                    _PER_PROBLEM[problem] = cf
                except TypeError:
                    pass
            return cf
    return CompiledField(problem.barrier_geometry(), problem.sigma)
