"""Constrained POMCPOW (CPOMCPOW; Jamgochian, Corso & Kochenderfer, ICAPS 2023).

POMCPOW (Sunberg & Kochenderfer 2018) with a cost value Qc next to the reward value Q in
every action node, UCB on ``Q - lambda Qc`` and dual ascent on lambda after every simulation
(see `beliefcert.planners.tree`).  One simulation from a state s sampled from the root belief:

1. pick a with UCB (the full discrete action set; no action widening);
2. generate ``s' ~ T(s, a)``, ``z ~ Z(s')``, ``r, c = R(s, a, s'), C(s, a, s')``; a terminal
   transition (the stop action, the Antenna goal) ends the simulation with ``(r, c)``;
3. observation progressive widening: while ``#children(ha) <= k_o N(ha)^alpha_o`` the
   observation z opens a new child ``hao`` whose weighted particle belief starts with
   ``(s', p(z | s'))``; the simulation then ends with the leaf estimate at s';
4. otherwise an existing child is chosen (uniformly: each continuous observation is counted
   once), ``(s', p(z_hao | s'))`` is appended to its belief, a state is resampled from the
   node's weights, the reward and cost are recomputed for it and the search descends.

Values back up as discounted (reward, cost) returns; the final action is drawn uniformly
among the root actions whose ``Q - lambda Qc`` is within ``final_tol`` (0.1) of the best.
Node beliefs are linked lists in one preallocated particle pool; nothing is a Python object.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from ..control.options import CPOMCPOWOptions
from .generative import GenerativeModel, loglik, observe, propagate, transition
from .policy import make_stack
from .tree import (LEAF_CODES, PlanInfo, SearchConfig, action_arrays, backup, begin_search,
                   dual_update, leaf_value, path_arrays, plan_info, root_best, run_chunks,
                   tolerant_choice, ucb_select)


@numba.njit(cache=True)
def _init_node(h, A, node_N, node_phead, node_wsum, node_next,
               an_N, an_Q, an_Qc, an_C, an_nchild, an_head):
    node_N[h] = 0
    node_phead[h] = -1
    node_wsum[h] = 0.0
    node_next[h] = -1
    for a in range(h * A, h * A + A):
        an_N[a] = 0
        an_Q[a] = 0.0
        an_Qc[a] = 0.0
        an_C[a] = 0.0
        an_nchild[a] = 0
        an_head[a] = -1


@numba.njit(cache=True)
def _run(kind, P, U, stop, rootX, rng, nq, depth, c_ucb, k_obs, a_obs, step, tau, lam_max,
         gamma, leaf, lam, cnt, node_N, node_z, node_phead, node_wsum, node_next,
         an_N, an_Q, an_Qc, an_C, an_nchild, an_head, p_X, p_w, p_next,
         path_a, path_r, path_c, s, sp, s2, z, b1, b2, b3):
    """``nq`` simulations; the tree persists in the arrays (cnt = [nodes, particles, sims])."""
    A = U.shape[0]
    Nr = rootX.shape[0]
    n = rootX.shape[1]
    if cnt[0] == 0:
        _init_node(0, A, node_N, node_phead, node_wsum, node_next,
                   an_N, an_Q, an_Qc, an_C, an_nchild, an_head)
        cnt[0] = 1
    for _ in range(nq):
        j = rng.integers(0, Nr)
        for i in range(n):
            s[i] = rootX[j, i]
        h = 0
        L = 0
        tail_r = 0.0
        tail_c = 0.0
        while L < depth:
            base = h * A
            a = ucb_select(an_N, an_Q, an_Qc, base, A, node_N[h], lam, c_ucb)
            aid = base + a
            path_a[L] = aid
            propagate(kind, P, U, s, a, rng, sp)
            r, c, term = transition(kind, P, U, s, a, sp)
            if term:
                path_r[L] = r
                path_c[L] = c
                L += 1
                break
            observe(kind, P, sp, rng, z)
            nc = an_nchild[aid]
            if nc <= k_obs * an_N[aid] ** a_obs:
                o = cnt[0]
                cnt[0] += 1
                _init_node(o, A, node_N, node_phead, node_wsum, node_next,
                           an_N, an_Q, an_Qc, an_C, an_nchild, an_head)
                for i in range(z.shape[0]):
                    node_z[o, i] = z[i]
                node_next[o] = an_head[aid]
                an_head[aid] = o
                an_nchild[aid] = nc + 1
                w = math.exp(loglik(kind, P, z, sp))
                pid = cnt[1]
                cnt[1] += 1
                for i in range(n):
                    p_X[pid, i] = sp[i]
                p_w[pid] = w
                p_next[pid] = -1
                node_phead[o] = pid
                node_wsum[o] = w
                path_r[L] = r
                path_c[L] = c
                L += 1
                tail_r, tail_c = leaf_value(kind, P, U, stop, sp, depth - L, gamma, leaf,
                                            rng, b1, b2, b3)
                break
            # an existing observation child, uniformly
            k = rng.integers(0, nc)
            o = an_head[aid]
            for _k in range(k):
                o = node_next[o]
            w = math.exp(loglik(kind, P, node_z[o], sp))
            pid = cnt[1]
            cnt[1] += 1
            for i in range(n):
                p_X[pid, i] = sp[i]
            p_w[pid] = w
            p_next[pid] = node_phead[o]
            node_phead[o] = pid
            node_wsum[o] += w
            # resample a state of the node's weighted belief
            u = rng.random() * node_wsum[o]
            q = node_phead[o]
            acc = p_w[q]
            while acc < u and p_next[q] >= 0:
                q = p_next[q]
                acc += p_w[q]
            if node_wsum[o] <= 0.0:          # every weight underflowed: uniform choice
                q = pid
            for i in range(n):
                s2[i] = p_X[q, i]
            r, c, term = transition(kind, P, U, s, a, s2)
            path_r[L] = r
            path_c[L] = c
            L += 1
            for i in range(n):
                s[i] = s2[i]
            h = o
        # back up the discounted (reward, cost) returns
        backup(path_a, path_r, path_c, L, tail_r, tail_c, gamma, an_N, an_Q, an_Qc, an_C, node_N, A)
        b = root_best(an_N, an_Q, an_Qc, A, lam)
        lam = dual_update(lam, step, an_Qc[b], tau, lam_max)
        cnt[2] += 1
    return lam


def plan_cpomcpow(model: GenerativeModel, particles: np.ndarray, rng: np.random.Generator,
                  config: SearchConfig, tau: float | None = None, *,
                  keep_tree: bool = False) -> PlanInfo:
    """One CPOMCPOW planning call from the equally weighted root particles (N, n)."""
    t0, X, tau, depth, lam_max = begin_search(model, particles, config, tau)
    A, n, Qn = model.n_actions, model.n, int(config.queries)
    cap = Qn + 1
    node_N = np.empty(cap, np.int64)
    node_z = np.empty((cap, model.dz))
    node_phead = np.empty(cap, np.int64)
    node_wsum = np.empty(cap)
    node_next = np.empty(cap, np.int64)
    an = action_arrays(cap, A)
    an_N, an_Q, an_Qc, an_C, an_nchild, an_head = an
    pcap = Qn * depth + 1
    p_X, p_w, p_next = np.empty((pcap, n)), np.empty(pcap), np.empty(pcap, np.int64)
    path_a, path_r, path_c = path_arrays(depth)
    s, sp, s2, b1, b2, b3 = (np.empty(n) for _ in range(6))
    z = np.empty(model.dz)
    cnt = np.zeros(3, np.int64)
    leaf = LEAF_CODES[config.leaf]

    def step(nq, lam):
        return _run(model.kernel_kind, P, model.actions, model.stop, X, rng, nq, depth,
                    float(config.ucb_c), float(config.k_obs), float(config.alpha_obs),
                    float(config.dual_step), tau, lam_max, model.gamma, leaf, lam, cnt,
                    node_N, node_z, node_phead, node_wsum, node_next,
                    an_N, an_Q, an_Qc, an_C, an_nchild, an_head, p_X, p_w, p_next,
                    path_a, path_r, path_c, s, sp, s2, z, b1, b2, b3)

    with model.kernel_params(rng) as P:     # the generic model: its live-call token
        lam, trace = run_chunks(step, Qn, cnt, config, t0)
    action = tolerant_choice(an_N, an_Q, an_Qc, A, lam, float(config.final_tol), rng)
    nn = int(cnt[0])
    tree = dict(an_N=an_N[:nn * A], an_nchild=an_nchild[:nn * A], an_Q=an_Q[:nn * A],
                an_Qc=an_Qc[:nn * A], node_N=node_N[:nn], node_z=node_z[:nn]) if keep_tree else None
    return plan_info(action, lam, lam_max, tau, cnt, depth, t0, an, A, trace, tree)


def make_cpomcpow(problem, options: CPOMCPOWOptions | dict | None = None, /, **values):
    """ControlStack running CPOMCPOW every ``dt`` seconds on the outer particle filter.

    ``options``: a `CPOMCPOWOptions` (or a dict), and/or its fields as keywords (validated)."""
    return make_stack("cpomcpow", plan_cpomcpow, problem, CPOMCPOWOptions.build(options, **values))
