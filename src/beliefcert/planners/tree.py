"""Pieces shared by CPOMCPOW and CPFT-DPW (Jamgochian, Corso & Kochenderfer, ICAPS 2023).

Both planners maximise the expected discounted reward subject to an expected discounted cost
budget ``E[sum gamma^t c_t] <= tau`` through the Lagrangian ``Q - lambda Qc``:

* in-tree action choice: UCB on ``Q - lambda Qc + c sqrt(ln N / n)``, unvisited actions first
  (`ucb_select`);
* dual ascent after every simulation: ``a* = argmax_a Q(a) - lambda Qc(a)`` over the root
  actions (no bonus), ``lambda <- clip(lambda + step (Qc(a*) - tau), 0, lambda_max)`` with
  ``lambda_max = (R_max - R_min) / ((1 - gamma) tau)`` (infinite when tau = 0), lambda = 0 at
  the start of every planning call (`dual_update`);
* after each real step the budget is spent: ``tau <- max(0, (tau - C(a)) / gamma) + eps`` with
  C(a) the tree's estimate of the chosen action's immediate cost (`update_budget`);
* the effective depth is ``min(max_depth, ceil(log 0.01 / log gamma))`` (`effective_depth`).

The tree itself lives in preallocated arrays indexed by node id: belief/observation node h
owns the action nodes ``h * A + a`` (the full discrete action set, no action widening), so
an action node needs no pointer.  Leaf estimators (`leaf_value`) run on one sampled state.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numba
import numpy as np

from ..errors import InvalidParameterError
from .generative import I_ENV, goal_dist, in_goal, mean_next, propagate, transition
from .generic import cb_greedy

LEAF_CODES = {"zero": 0, "true-cost": 1, "heuristic": 2, "random": 3}


@dataclass(frozen=True)
class SearchConfig:
    """Hyperparameters of one planning call (defaults: the paper's Lightdark column)."""

    queries: int = 10_000        #: simulations (CPOMCPOW tree queries / CPFT-DPW iterations)
    depth: int = 10              #: max depth (capped by the effective depth of gamma)
    ucb_c: float = 90.0          #: UCB exploration constant (option ``ucb_c``)
    k_obs: float = 5.0           #: observation (CPOMCPOW) / belief-state (CPFT-DPW) widening k
    alpha_obs: float = 1.0 / 15  #: ... and alpha: a new child while #children <= k n^alpha
    dual_step: float = 0.5       #: constant dual-ascent step size
    leaf: str = "zero"           #: leaf estimator: zero | true-cost | heuristic | random
    final_tol: float = 0.1       #: CPOMCPOW: choose uniformly among root scores within this of the best
    n_belief: int = 10           #: CPFT-DPW: particles per belief node
    time_limit: float = 0.0      #: wall-clock budget per planning call [s]; 0 = none

    def __post_init__(self):
        if int(self.queries) < 1:
            raise InvalidParameterError(f"queries must be >= 1, got {self.queries!r}")
        if int(self.depth) < 1:
            raise InvalidParameterError(f"depth must be >= 1, got {self.depth!r}")
        if self.leaf not in LEAF_CODES:
            raise InvalidParameterError(f"leaf must be one of {', '.join(LEAF_CODES)}, got {self.leaf!r}")
        if not (self.k_obs > 0 and 0 <= self.alpha_obs < 1):
            raise InvalidParameterError("widening needs k_obs > 0 and 0 <= alpha_obs < 1")
        if self.ucb_c < 0 or self.dual_step < 0 or self.final_tol < 0 or self.time_limit < 0:
            raise InvalidParameterError("ucb_c, dual_step, final_tol and time_limit must be >= 0")
        if int(self.n_belief) < 1:
            raise InvalidParameterError(f"n_belief must be >= 1, got {self.n_belief!r}")


@dataclass(frozen=True)
class PlanInfo:
    """What one planning call found (root statistics are per action index)."""

    action: int                  #: chosen action index
    lam: float                   #: final Lagrange multiplier
    lam_max: float
    tau: float                   #: cost budget the call planned with
    queries: int                 #: simulations actually run (fewer under a time limit)
    n_nodes: int                 #: belief / observation nodes in the tree (root included)
    depth: int                   #: effective depth used
    elapsed: float               #: seconds
    N: np.ndarray = field(repr=False)    #: (A,) root action visits
    Q: np.ndarray = field(repr=False)    #: (A,) reward value estimates
    Qc: np.ndarray = field(repr=False)   #: (A,) cost value estimates
    C: np.ndarray = field(repr=False)    #: (A,) immediate-cost estimates
    lam_trace: np.ndarray | None = field(default=None, repr=False)  #: lambda after each chunk
    tree: dict | None = field(default=None, repr=False)  #: raw tree arrays (keep_tree=True)

    @property
    def scores(self) -> np.ndarray:
        """Q - lambda Qc of the visited root actions (-inf for unvisited)."""
        with np.errstate(invalid="ignore"):
            s = np.where(self.Qc == 0.0, self.Q, self.Q - self.lam * self.Qc)
        return np.where(self.N > 0, s, -np.inf)

    @property
    def queries_per_s(self) -> float:
        return self.queries / self.elapsed if self.elapsed > 0 else math.inf


def effective_depth(max_depth: int, gamma: float) -> int:
    """min(max_depth, ceil(log(0.01) / log(gamma)))."""
    return int(min(int(max_depth), math.ceil(math.log(0.01) / math.log(gamma))))


def update_budget(tau: float, immediate_cost: float, gamma: float, eps: float) -> float:
    """Budget left for the next real step: max(0, (tau - C) / gamma) + eps."""
    return max(0.0, (tau - immediate_cost) / gamma) + eps


# ----------------------------------------------------------------------------- kernels
@numba.njit(cache=True)
def score(q, qc, lam):
    """Q - lambda Qc, with 0 * inf read as 0 (lambda = inf only matters where Qc > 0)."""
    if qc == 0.0:
        return q
    return q - lam * qc


@numba.njit(cache=True)
def ucb_select(an_N, an_Q, an_Qc, base, A, Nh, lam, c):
    """UCB over the A action nodes of a belief node: unvisited first (lowest index)."""
    best = -1
    best_v = -np.inf
    logN = math.log(max(Nh, 1))
    for a in range(A):
        na = an_N[base + a]
        if na == 0:
            return a
        v = score(an_Q[base + a], an_Qc[base + a], lam) + c * math.sqrt(logN / na)
        if v > best_v or best < 0:
            best_v = v
            best = a
    return best


@numba.njit(cache=True)
def backup(path_a, path_r, path_c, L, tail_r, tail_c, gamma, an_N, an_Q, an_Qc, an_C, node_N, A):
    """Back the discounted (reward, cost) returns of a simulated path up its action nodes:
    running means of Q, Qc and the immediate cost, visit counts of actions and belief nodes."""
    gr = tail_r
    gc = tail_c
    for i in range(L - 1, -1, -1):
        aid = path_a[i]
        gr = path_r[i] + gamma * gr
        gc = path_c[i] + gamma * gc
        an_N[aid] += 1
        m = an_N[aid]
        an_Q[aid] += (gr - an_Q[aid]) / m
        an_Qc[aid] += (gc - an_Qc[aid]) / m
        an_C[aid] += (path_c[i] - an_C[aid]) / m
        node_N[aid // A] += 1


@numba.njit(cache=True)
def root_best(an_N, an_Q, an_Qc, A, lam):
    """argmax over visited root actions of Q - lambda Qc (no bonus); -1 if none visited."""
    best = -1
    best_v = -np.inf
    for a in range(A):
        if an_N[a] > 0:
            v = score(an_Q[a], an_Qc[a], lam)
            if v > best_v or best < 0:
                best_v = v
                best = a
    return best


@numba.njit(cache=True)
def dual_update(lam, step, qc, tau, lam_max):
    """One dual-ascent step, clipped to [0, lam_max]."""
    lam = lam + step * (qc - tau)
    if lam < 0.0:
        return 0.0
    if lam > lam_max:
        return lam_max
    return lam


@numba.njit(cache=True)
def greedy_action(kind, P, U, stop, s, buf):
    """Stop inside the goal (if a stop exists), else the move whose mean lands closest to it."""
    if kind is None:                    # the generic model: all moves in one callback
        tok = P[I_ENV]
        with numba.objmode(g="int64"):
            g = cb_greedy(tok, s)
        return g
    if stop >= 0 and in_goal(kind, P, s):
        return stop
    best = 0
    best_d = np.inf
    for a in range(U.shape[0]):
        if a == stop:
            continue
        mean_next(kind, P, U, s, a, buf)
        d = goal_dist(kind, P, buf)
        if d < best_d:
            best_d = d
            best = a
    return best


@numba.njit(cache=True)
def leaf_value(kind, P, U, stop, s, d_rem, gamma, leaf, rng, x, xn, buf):
    """(reward, cost) estimate of the value of state s with d_rem steps left.

    zero: (0, 0).  true-cost: zero reward and the discounted cost of the greedy heuristic
    policy run from the (true, sampled) state.  heuristic: reward and cost of that rollout.
    random: a uniformly random rollout.  Rollouts stop at terminal transitions.
    """
    if leaf == 0 or d_rem <= 0:
        return 0.0, 0.0
    n = s.shape[0]
    for i in range(n):
        x[i] = s[i]
    A = U.shape[0]
    vr = 0.0
    vc = 0.0
    disc = 1.0
    for _ in range(d_rem):
        if leaf == 3:
            a = rng.integers(0, A)
        else:
            a = greedy_action(kind, P, U, stop, x, buf)
        propagate(kind, P, U, x, a, rng, xn)
        r, c, term = transition(kind, P, U, x, a, xn)
        vr += disc * r
        vc += disc * c
        if term:
            break
        disc *= gamma
        for i in range(n):
            x[i] = xn[i]
    if leaf == 1:
        return 0.0, vc
    return vr, vc


@numba.njit(cache=True)
def tolerant_choice(an_N, an_Q, an_Qc, A, lam, tol, rng):
    """Uniform choice among visited root actions whose score is within tol of the best."""
    b = root_best(an_N, an_Q, an_Qc, A, lam)
    if b < 0:
        return 0
    top = score(an_Q[b], an_Qc[b], lam)
    n_ok = 0
    for a in range(A):
        if an_N[a] > 0 and score(an_Q[a], an_Qc[a], lam) >= top - tol:
            n_ok += 1
    k = rng.integers(0, n_ok)
    for a in range(A):
        if an_N[a] > 0 and score(an_Q[a], an_Qc[a], lam) >= top - tol:
            if k == 0:
                return a
            k -= 1
    return b


def root_stats(an_N, an_Q, an_Qc, an_C, A):
    """Copies of the root action statistics."""
    return (an_N[:A].copy(), an_Q[:A].copy(), an_Qc[:A].copy(), an_C[:A].copy())


# ------------------------------------------------------------------ one planning call (driver)
def begin_search(model, particles, config, tau):
    """Common start of a planning call: (t0, root particles (N, n), tau, depth, lambda_max)."""
    t0 = time.perf_counter()
    X = np.ascontiguousarray(particles, dtype=np.float64).reshape(-1, model.n)
    tau = model.budget if tau is None else float(tau)
    return t0, X, tau, effective_depth(config.depth, model.gamma), model.lambda_max(tau)


def action_arrays(cap: int, A: int):
    """Action-node arrays for ``cap`` belief nodes: visits, Q, Qc, C, child count, first child."""
    k = cap * A
    return (np.empty(k, np.int64), np.empty(k), np.empty(k), np.empty(k),
            np.empty(k, np.int64), np.empty(k, np.int64))


def path_arrays(depth: int):
    """Per-simulation path buffers: actions, rewards, costs."""
    return np.empty(depth + 1, np.int64), np.empty(depth + 1), np.empty(depth + 1)


def run_chunks(step, queries: int, cnt, config, t0: float):
    """Call ``step(n_queries, lam) -> lam`` until ``cnt[2]`` reaches ``queries`` or the time
    limit passes (checked between chunks of 256 queries); returns (lam, lambda after each chunk)."""
    chunk = queries if config.time_limit <= 0 else max(1, min(queries, 256))
    lam, trace = 0.0, []
    while cnt[2] < queries:
        lam = step(int(min(chunk, queries - cnt[2])), lam)
        trace.append(lam)
        if config.time_limit > 0 and time.perf_counter() - t0 >= config.time_limit:
            break
    return lam, trace


def plan_info(action, lam, lam_max, tau, cnt, depth, t0, an, A, trace, tree) -> PlanInfo:
    """The `PlanInfo` of a finished call (``an`` = the `action_arrays`)."""
    N, Q, Qc, C = root_stats(an[0], an[1], an[2], an[3], A)
    return PlanInfo(action=int(action), lam=float(lam), lam_max=lam_max, tau=tau,
                    queries=int(cnt[2]), n_nodes=int(cnt[0]), depth=depth,
                    elapsed=time.perf_counter() - t0, N=N, Q=Q, Qc=Qc, C=C,
                    lam_trace=np.array(trace), tree=tree)
