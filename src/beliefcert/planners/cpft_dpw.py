"""Constrained particle filter trees with double progressive widening (CPFT-DPW).

PFT-DPW (Sunberg & Kochenderfer 2018) plans in the *belief MDP*: every node is a particle
belief with ``n_belief`` (10) particles, and the constrained variant of Jamgochian, Corso &
Kochenderfer (ICAPS 2023) adds a cost value, UCB on ``Q - lambda Qc`` and dual ascent on
lambda (see `beliefcert.planners.tree`).  One step of a simulation from belief node b:

1. pick a with UCB over the full discrete action set (action widening off);
2. sample one state s of b; the stop action is terminal: the simulation ends with its reward
   and cost at s (a fresh sample on every visit, no child node);
3. state progressive widening: while ``#children(ba) <= k N(ba)^alpha`` (or when there is
   none) a new belief child is generated: ``s' ~ T(s, a)``, ``z ~ Z(s')``, reward and cost of
   ``(s, a, s')``, and a bootstrap-filter update of 10 particles -- the parent's particles
   propagated through T (at the root, 10 draws of the outer filter), with s' standing for the
   sampled one, weighted by ``p(z | .)`` and resampled systematically; the simulation then
   ends with the leaf estimate at one particle of the new belief;
4. otherwise an existing child is chosen uniformly with its stored reward and cost.

The final action is the root action with the best ``Q - lambda Qc``.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from ..control.options import CPFTDPWOptions
from ..resampling import _systematic_kernel
from .generative import GenerativeModel, loglik, observe, propagate, transition
from .policy import make_stack
from .tree import (LEAF_CODES, PlanInfo, SearchConfig, action_arrays, backup, begin_search,
                   dual_update, leaf_value, path_arrays, plan_info, run_chunks,
                   root_best, ucb_select)


@numba.njit(cache=True)
def _init_node(h, A, node_N, node_next, node_term, an_N, an_Q, an_Qc, an_C, an_nchild, an_head):
    node_N[h] = 0
    node_next[h] = -1
    node_term[h] = False
    for a in range(h * A, h * A + A):
        an_N[a] = 0
        an_Q[a] = 0.0
        an_Qc[a] = 0.0
        an_C[a] = 0.0
        an_nchild[a] = 0
        an_head[a] = -1


@numba.njit(cache=True)
def _bootstrap(kind, P, U, a, rootX, h, j, b_X, b_T, sp, tp, z, rng, Y, T, w, o):
    """Belief child o of node h under action a and observation z (sp: the sampled particle j)."""
    K = Y.shape[0]
    n = Y.shape[1]
    for i in range(n):
        Y[0, i] = sp[i]
    T[0] = tp
    Nr = rootX.shape[0]
    i_par = 0
    for i in range(1, K):
        if h == 0:
            x = rootX[rng.integers(0, Nr)]
            xt = False
        else:
            if i_par == j:
                i_par += 1
            x = b_X[h, i_par]
            xt = b_T[h, i_par]
            i_par += 1
        if xt:
            for d in range(n):
                Y[i, d] = x[d]
            T[i] = True
        else:
            propagate(kind, P, U, x, a, rng, Y[i])
            _r, _c, tt = transition(kind, P, U, x, a, Y[i])
            T[i] = tt
    total = 0.0
    for i in range(K):
        w[i] = math.exp(loglik(kind, P, z, Y[i]))
        total += w[i]
    if not total > 0.0:                      # every particle contradicts z: keep them as predicted
        for i in range(K):
            w[i] = 1.0
    idx = np.empty(K, np.int64)
    _systematic_kernel(w, rng.random(), idx)    # the belief's low-variance resampler
    for i in range(K):
        q = idx[i]
        for d in range(n):
            b_X[o, i, d] = Y[q, d]
        b_T[o, i] = T[q]


@numba.njit(cache=True)
def _run(kind, P, U, stop, rootX, rng, nq, depth, c_ucb, k_w, a_w, step, tau, lam_max, gamma,
         leaf, lam, cnt, node_N, node_r, node_c, node_next, node_term, b_X, b_T,
         an_N, an_Q, an_Qc, an_C, an_nchild, an_head, path_a, path_r, path_c,
         s, sp, z, Y, T, w, b1, b2, b3):
    A = U.shape[0]
    Nr = rootX.shape[0]
    n = rootX.shape[1]
    K = b_X.shape[1]
    if cnt[0] == 0:
        _init_node(0, A, node_N, node_next, node_term, an_N, an_Q, an_Qc, an_C, an_nchild, an_head)
        cnt[0] = 1
    for _ in range(nq):
        h = 0
        L = 0
        tail_r = 0.0
        tail_c = 0.0
        while L < depth:
            if h > 0 and node_term[h]:
                break
            base = h * A
            a = ucb_select(an_N, an_Q, an_Qc, base, A, node_N[h], lam, c_ucb)
            aid = base + a
            path_a[L] = aid
            if h == 0:
                j = rng.integers(0, Nr)
                for i in range(n):
                    s[i] = rootX[j, i]
                sterm = False
            else:
                j = rng.integers(0, K)
                for i in range(n):
                    s[i] = b_X[h, j, i]
                sterm = b_T[h, j]
            if a == stop:
                r = 0.0
                c = 0.0
                if not sterm:
                    r, c, _ = transition(kind, P, U, s, a, s)
                path_r[L] = r
                path_c[L] = c
                L += 1
                break
            nc = an_nchild[aid]
            if nc == 0 or nc <= k_w * an_N[aid] ** a_w:
                if sterm:
                    for i in range(n):
                        sp[i] = s[i]
                    r, c, tp = 0.0, 0.0, True
                else:
                    propagate(kind, P, U, s, a, rng, sp)
                    r, c, tp = transition(kind, P, U, s, a, sp)
                observe(kind, P, sp, rng, z)
                o = cnt[0]
                cnt[0] += 1
                _init_node(o, A, node_N, node_next, node_term, an_N, an_Q, an_Qc, an_C,
                           an_nchild, an_head)
                _bootstrap(kind, P, U, a, rootX, h, j, b_X, b_T, sp, tp, z, rng, Y, T, w, o)
                allterm = True
                for i in range(K):
                    if not b_T[o, i]:
                        allterm = False
                node_term[o] = allterm
                node_r[o] = r
                node_c[o] = c
                node_next[o] = an_head[aid]
                an_head[aid] = o
                an_nchild[aid] = nc + 1
                path_r[L] = r
                path_c[L] = c
                L += 1
                if not allterm:
                    q = rng.integers(0, K)
                    if not b_T[o, q]:
                        tail_r, tail_c = leaf_value(kind, P, U, stop, b_X[o, q], depth - L,
                                                    gamma, leaf, rng, b1, b2, b3)
                break
            k = rng.integers(0, nc)
            o = an_head[aid]
            for _k in range(k):
                o = node_next[o]
            path_r[L] = node_r[o]
            path_c[L] = node_c[o]
            L += 1
            h = o
        backup(path_a, path_r, path_c, L, tail_r, tail_c, gamma, an_N, an_Q, an_Qc, an_C, node_N, A)
        b = root_best(an_N, an_Q, an_Qc, A, lam)
        lam = dual_update(lam, step, an_Qc[b], tau, lam_max)
        cnt[2] += 1
    return lam


def plan_cpft_dpw(model: GenerativeModel, particles: np.ndarray, rng: np.random.Generator,
                  config: SearchConfig, tau: float | None = None, *,
                  keep_tree: bool = False) -> PlanInfo:
    """One CPFT-DPW planning call from the equally weighted root particles (N, n)."""
    t0, X, tau, depth, lam_max = begin_search(model, particles, config, tau)
    A, n, Qn, K = model.n_actions, model.n, int(config.queries), int(config.n_belief)
    cap = Qn + 1
    node_N, node_next = np.empty(cap, np.int64), np.empty(cap, np.int64)
    node_r, node_c = np.empty(cap), np.empty(cap)
    node_term = np.empty(cap, np.bool_)
    b_X, b_T = np.empty((cap, K, n)), np.empty((cap, K), np.bool_)
    an = action_arrays(cap, A)
    an_N, an_Q, an_Qc, an_C, an_nchild, an_head = an
    path_a, path_r, path_c = path_arrays(depth)
    s, sp, b1, b2, b3 = (np.empty(n) for _ in range(5))
    z = np.empty(model.dz)
    Y, T, w = np.empty((K, n)), np.empty(K, np.bool_), np.empty(K)
    cnt = np.zeros(3, np.int64)
    leaf = LEAF_CODES[config.leaf]

    def step(nq, lam):
        return _run(model.kernel_kind, P, model.actions, model.stop, X, rng, nq, depth,
                    float(config.ucb_c), float(config.k_obs), float(config.alpha_obs),
                    float(config.dual_step), tau, lam_max, model.gamma, leaf, lam, cnt,
                    node_N, node_r, node_c, node_next, node_term, b_X, b_T,
                    an_N, an_Q, an_Qc, an_C, an_nchild, an_head, path_a, path_r, path_c,
                    s, sp, z, Y, T, w, b1, b2, b3)

    with model.kernel_params(rng) as P:     # the generic model: its live-call token
        lam, trace = run_chunks(step, Qn, cnt, config, t0)
    best = int(root_best(an_N, an_Q, an_Qc, A, lam))
    nn = int(cnt[0])
    tree = dict(an_N=an_N[:nn * A], an_nchild=an_nchild[:nn * A], an_Q=an_Q[:nn * A],
                an_Qc=an_Qc[:nn * A], node_N=node_N[:nn], node_term=node_term[:nn],
                b_X=b_X[:nn], b_T=b_T[:nn]) if keep_tree else None
    return plan_info(max(best, 0), lam, lam_max, tau, cnt, depth, t0, an, A, trace, tree)


def make_cpft_dpw(problem, options: CPFTDPWOptions | dict | None = None, /, **values):
    """ControlStack running CPFT-DPW every ``dt`` seconds on the outer particle filter.

    ``options``: a `CPFTDPWOptions` (or a dict), and/or its fields as keywords (validated)."""
    return make_stack("cpft-dpw", plan_cpft_dpw, problem, CPFTDPWOptions.build(options, **values))
