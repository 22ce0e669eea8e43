"""Is the BCLF's decrease test right?  Prediction against Monte Carlo (docs/bclf.md).

The controller decides whether an input u is admissible at a belief b (Def. BCLF / Def.
FTBCLF) from the Bellman shortcut ``E{W_b(F(b, u))} = (r(b, u) - Q(b, u)) / gamma`` without
propagating the belief (`beliefcert.control.lyapunov`).  This module measures how often that
verdict agrees with the verdict computed from a Monte Carlo estimate of the same expectation:

1. **Beliefs** from closed-loop ``ours`` episodes (`beliefcert.sim.simulate`, episode seeds
   spawned from ``seed``): every IG decision at which the BCLF constraint applies
   (``Decision.mode`` not ``ref``) joins a pool, together with its ``u_ref``; ``beliefs`` of
   them are drawn from the pool at random.
2. **Monte Carlo** for each belief b and each discrete input u: ``mc`` next beliefs, each
   stepped exactly as `BeliefEnv.step` steps (through that very method: a true state drawn
   from b's equally weighted particles, the input held for one IG period of fine
   Euler-Maruyama steps, a measurement at each measurement instant, weighting + systematic
   resampling), on b's own particles (all of them, as the controller holds them).  A next
   belief in the BCLF goal set ``R_eps <= 0`` counts as ``W_b = 0`` (``terminal_zero``, the
   terminal target of the training; otherwise the network's value there).  MC estimate
   ``m = mean W_b(b')`` and its standard error ``se = std / sqrt(mc)``.
3. **Views.**  The next beliefs are shared by every compared *view* of the network (common
   random numbers): ``subsets`` = 0 is one pass on all particles, K > 0 the mean over K
   random training-size subsets (`LearnedBCLF`).  Each view is judged on its own W_b: the
   prediction ``(r - Q(b,u)) / gamma``, the threshold (``c W_b(b)``, or
   ``W_b(b) - min(W_b(b), eta)``) and the Monte Carlo of ``W_b(b')`` all use that view.
4. **Clear-cut pairs**: ``|m - threshold| > z se`` (default z = 3: the Monte Carlo verdict is
   itself wrong with probability about 0.1 % on such a pair).  Over the clear-cut pairs:
   ``false_admit_rate`` = share predicted admissible while Monte Carlo says not,
   ``false_reject_rate`` = share predicted inadmissible while Monte Carlo says admissible.
   ``input_change_rate``: share of the clear-cut decisions (`decision_clear_cut`: every input
   the minimum-deviation law consults under the Monte Carlo verdicts is a clear-cut pair)
   where the minimum-deviation input (Eq. LyapControl, `min_deviation`, with the decision's
   ``u_ref``) from the predicted verdicts differs from the one from the Monte Carlo verdicts
   and estimates; ``input_change_rate_all`` is the same share over every sampled belief
   (near-threshold pairs included, so partly Monte Carlo noise).

Only the decrease test is judged, not the conflict monitor or the relocalisation gate (the
beliefs are taken where the gate applies the constraint).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import InvalidParameterError
from ..io import json_safe, nonfinite_as_text
from .. import validate

DEFAULT_BELIEFS = 40
DEFAULT_MC = 32
DEFAULT_Z = 3.0


# --------------------------------------------------------------------------- beliefs
@dataclass
class BeliefSample:
    """One closed-loop belief at an IG decision where the BCLF constraint applied."""

    X: np.ndarray          #: (N, n) particles
    u_ref: np.ndarray      #: (m,) the reference input of that decision
    episode: int           #: episode seed
    t: float               #: time of the decision [s]
    mode: str              #: the controller's Decision.mode there


def collect_beliefs(problem, n: int, *, seed: int = 0, episodes: int | None = None,
                    controller_options: dict | None = None, progress: bool = False,
                    rng: np.random.Generator | None = None) -> list[BeliefSample]:
    """``n`` beliefs drawn at random from the constrained IG decisions of closed-loop ``ours``
    episodes (``episodes`` of them, default ``max(2, ceil(n / 10))``; episode seeds spawned
    from ``seed``).  Fewer than ``n`` only when the episodes hold fewer such decisions."""
    from ..control import registry
    from ..sim import simulate

    n = validate.count("beliefs", n)
    episodes = max(2, math.ceil(n / 10)) if episodes is None else validate.count("episodes", episodes)
    seeds = [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(int(seed)).spawn(episodes)]
    pool: list[BeliefSample] = []
    bar = _bar(progress, episodes, f"{problem.name}: ours episodes", "ep")
    for s in seeds:
        stack = registry.make("ours", problem, **(controller_options or {}))
        act = stack.ig.act

        def recording_act(belief, u_ref, t, _act=act, _s=s):
            d = _act(belief, u_ref, t)
            if d.mode != "ref":
                pool.append(BeliefSample(belief.X.copy(), np.array(u_ref, float), _s, float(t),
                                         str(d.mode)))
            return d

        stack.ig.act = recording_act
        simulate(problem, stack, seed=s)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    rng = np.random.default_rng([int(seed), 1]) if rng is None else rng
    pick = rng.choice(len(pool), min(n, len(pool)), replace=False) if pool else []
    return [pool[i] for i in sorted(pick)]


def _check_memory(problem, beliefs: int, mc: int, episodes: int | None) -> None:
    """Refuse, before any episode, a test whose beliefs cannot be held: `collect_beliefs`
    keeps a copy of the particles at every constrained IG decision of its episodes (at most
    horizon / ig_period per episode), and `next_beliefs` holds ``mc`` next beliefs at once
    (with the network's features of them, counted twice more).  Without this guard
    ``--beliefs 100000000`` ran ten million episodes while the pool grew towards terabytes,
    to end in an out-of-memory kill that loses the run."""
    from .. import resources

    N, n = int(problem.n_particles), int(problem.n)
    belief = N * n * 8
    runs = max(2, math.ceil(beliefs / 10)) if episodes is None else int(episodes)
    decisions = resources.ig_decisions(problem)
    pool = runs * decisions * belief
    resources.require_memory(pool + 3 * mc * belief,
                             f"a decrease test of {beliefs:,} beliefs ({runs:,} episodes of up "
                             f"to {decisions:,} decisions of {N:,} particles) with {mc:,} Monte "
                             f"Carlo next beliefs", hint="use fewer --beliefs or --mc")


# --------------------------------------------------------------------------- Monte Carlo
def next_beliefs(env, X: np.ndarray, action: int, M: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """M samples of F(b, u): ``(X' (M, N, n), R_eps' (M,))``, each by `BeliefEnv.step` from
    the belief X with a true state drawn from its (equally weighted) particles.

    ``env`` is a `BeliefEnv` of the problem with ``n_particles = obs_particles = N``; its
    state (belief, true state, counters, generator) is set here before every step."""
    from ..belief import ParticleBelief

    X = np.asarray(X, float)
    N = X.shape[0]
    out = np.empty((M,) + X.shape)
    R = np.empty(M)
    for j in range(M):
        env.np_random = rng
        env.belief = ParticleBelief(env.problem, X, rng, track_history=False)
        env.x = X[int(rng.integers(N))].copy()
        env.R = math.inf
        env.k = env.fine = 0
        _, _, _, _, info = env.step(action)
        out[j] = env.belief.X
        R[j] = info["R_eps"]
    return out, R


@dataclass
class ViewResult:
    """Prediction and Monte Carlo of one view at every (belief, input) pair."""

    name: str
    subsets: int
    W: np.ndarray          #: (B,) W_b(b)
    threshold: np.ndarray  #: (B,) right-hand side of the decrease condition
    pred: np.ndarray       #: (B, K) (r - Q) / gamma
    mc: np.ndarray         #: (B, K) Monte Carlo mean of W_b(F(b, u))
    se: np.ndarray         #: (B, K) its standard error
    u_pred: np.ndarray     #: (B, m) minimum-deviation input from the predicted verdicts
    u_true: np.ndarray     #: (B, m) ... from the Monte Carlo verdicts
    decision_s: float = math.nan  #: median wall time of one evaluation at b [s]
    summary: dict = field(default_factory=dict)


def _threshold(W: np.ndarray, condition: str, c: float, eta: float) -> np.ndarray:
    W = np.asarray(W, float)
    if condition == "asymptotic":
        return c * W
    return W - np.minimum(W, eta)


def classify(pred: np.ndarray, mc: np.ndarray, se: np.ndarray, threshold: np.ndarray, *,
             z: float = DEFAULT_Z) -> dict:
    """The rates of the module doc from the per-pair arrays ((B, K); threshold (B,))."""
    pred, mc, se = (np.asarray(a, float) for a in (pred, mc, se))
    thr = np.asarray(threshold, float)[:, None]
    clear = np.abs(mc - thr) > z * se
    truth, verdict = mc <= thr, pred <= thr
    n = int(clear.sum())
    fa = int((clear & verdict & ~truth).sum())
    fr = int((clear & ~verdict & truth).sum())
    n_ok, n_bad = int((clear & truth).sum()), int((clear & ~truth).sum())
    err = pred - mc
    return {
        "pairs": int(pred.size), "clear_pairs": n,
        "false_admit_rate": fa / n if n else math.nan,
        "false_reject_rate": fr / n if n else math.nan,
        "false_admits": fa, "false_rejects": fr,
        "false_admit_given_inadmissible": fa / n_bad if n_bad else math.nan,
        "false_reject_given_admissible": fr / n_ok if n_ok else math.nan,
        "admitted_predicted": int((clear & verdict).sum()), "admitted_true": n_ok,
        "bias": float(err.mean()), "mean_abs_error": float(np.abs(err).mean()),
        "pessimistic_share": float((err > 0).mean()),
        "mc_se_mean": float(se.mean()),
    }


def decision_clear_cut(actions: np.ndarray, u_ref: np.ndarray, mc: np.ndarray, se: np.ndarray,
                       threshold: float, z: float = DEFAULT_Z) -> bool:
    """True when every input the minimum-deviation law consults under the Monte Carlo
    verdicts is a clear-cut pair: the inputs in order of distance to ``u_ref`` up to and
    including the first admissible one; when none is admissible (steepest descent), all of
    them, and the Monte Carlo minimum lies below every other input's estimate by more than
    ``z`` times the standard error of the difference."""
    mc, se = np.asarray(mc, float), np.asarray(se, float)
    d = np.linalg.norm(np.asarray(actions, float) - np.asarray(u_ref, float), axis=1)
    clear = np.abs(mc - threshold) > z * se
    for j in np.argsort(d, kind="stable"):
        if not clear[j]:
            return False
        if mc[j] <= threshold:
            return True
    # none admissible: steepest descent, clear when the Monte Carlo minimum is clear
    j = int(np.argmin(mc))
    others = np.arange(mc.size) != j
    return bool(np.all(mc[others] - mc[j] > z * np.hypot(se[others], se[j])))


def _rate(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.3f}"


def _bar(progress: bool, total: int, desc: str, unit: str):
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit=unit)


@dataclass
class DecreaseTestResult:
    env: str
    config: dict
    views: list[ViewResult]
    beliefs: list[BeliefSample]
    wall_time: float

    def to_json(self) -> dict:
        """Plain JSON (NaN, e.g. a rate over no clear-cut pair, becomes null)."""
        first = self.views[0].summary
        return json_safe({
            "env": self.env, **self.config,
            "n_beliefs": len(self.beliefs),
            "view": self.views[0].name,
            "false_admit_rate": first["false_admit_rate"],
            "false_reject_rate": first["false_reject_rate"],
            "input_change_rate": first["input_change_rate"],
            "views": [{"name": v.name, "subsets": v.subsets, **v.summary,
                       "per_pair": {"W": v.W.tolist(), "threshold": v.threshold.tolist(),
                                    "pred": v.pred.tolist(), "mc": v.mc.tolist(),
                                    "se": v.se.tolist()}} for v in self.views],
            "belief_sources": [{"episode": b.episode, "t": b.t, "mode": b.mode} for b in self.beliefs],
            "wall_time_s": self.wall_time,
        })

    def markdown(self) -> str:
        c = self.config
        cond = (f"finite-time, eta = {c['eta']}" if c["condition"] == "finite"
                else f"asymptotic, c = {c['c']}")
        lines = [f"decrease test on {self.env}: {len(self.beliefs)} closed-loop beliefs, "
                 f"{c['mc']} Monte Carlo next beliefs per (belief, input), {cond}, clear-cut: "
                 f"|MC - threshold| > {c['z']} SE, seed {c['seed']}", "",
                 "| view | clear-cut pairs | false admit | false reject | admitted pred / true "
                 "| input change (clear decisions) | bias (pred - MC) | mean abs error | per decision |",
                 "|---|---|---|---|---|---|---|---|---|"]
        for v in self.views:
            s = v.summary
            lines.append(
                f"| {v.name} | {s['clear_pairs']} / {s['pairs']} | {_rate(s['false_admit_rate'])} | "
                f"{_rate(s['false_reject_rate'])} | {s['admitted_predicted']} / {s['admitted_true']} | "
                f"{_rate(s['input_change_rate'])} ({s['clear_decisions']}) | {s['bias']:+.3f} | "
                f"{s['mean_abs_error']:.3f} | {1e3 * v.decision_s:.2f} ms |")
        return "\n".join(lines)


def decrease_test(env, *, beliefs: int = DEFAULT_BELIEFS, mc: int = DEFAULT_MC, seed: int = 0,
                  subsets=(0,), condition: str = "finite", eta: float = 1.5, c: float = 0.95,
                  model: str | None = None, z: float = DEFAULT_Z, terminal_zero: bool = True,
                  episodes: int | None = None, collect_options: dict | None = None,
                  progress: bool = False, json_path=None) -> DecreaseTestResult:
    """Measure the decrease test of the BCLF of ``env`` against Monte Carlo (module doc).

    ``subsets``: the views to compare (0 = all particles, K = K training-size subsets); the
    first is the headline of the JSON.  ``collect_options``: options of the ``ours``
    controller whose closed-loop runs supply the beliefs (default: its defaults, with
    ``model``).  ``json_path``: write `DecreaseTestResult.to_json` there (atomically).
    """
    import torch

    from .. import problems
    from ..control.lyapunov import CONDITIONS, LearnedBCLF, min_deviation
    from ..io import atomic_write_json
    from .belief_env import BeliefEnv

    problem = problems.make(env) if isinstance(env, str) else env
    beliefs = validate.count("beliefs", beliefs)
    mc = validate.count("mc", mc, lo=2)
    seed = validate.seed(seed)
    if condition not in CONDITIONS:
        raise InvalidParameterError(f"condition must be one of {', '.join(CONDITIONS)}, got {condition!r}")
    eta = validate.real("eta", eta, lo=0.0, lo_open=True)
    c = validate.real("c", c, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    z = validate.real("z", z, lo=0.0)
    subsets = [validate.integer("subsets", k, lo=0) for k in subsets]
    if not subsets:
        raise InvalidParameterError("subsets: name at least one view (0 = all particles)")
    _check_memory(problem, beliefs, mc, episodes)
    t0 = time.perf_counter()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        opts = dict(collect_options or {})
        # the beliefs of Eq. LyapControl's decisions: without the horizon-aware hold (its
        # greedy decisions are not decrease-test decisions) unless the caller asks for it
        opts.setdefault("depart", math.inf)
        if model is not None:
            opts.setdefault("model", model)
        root = np.random.SeedSequence([int(seed), 0xDEC])
        s_pick, s_mc, *s_views = root.spawn(2 + len(subsets))
        samples = collect_beliefs(problem, beliefs, seed=seed, episodes=episodes,
                                  controller_options=opts, progress=progress,
                                  rng=np.random.default_rng(s_pick))
        if not samples:
            raise InvalidParameterError(
                f"{problem.name}: the ours episodes never applied the BCLF constraint "
                "(no belief to test); try more --episodes or another --seed")
        bclfs = []
        for k, ss in zip(subsets, s_views):
            f = LearnedBCLF.for_problem(problem, model, subsets=k)
            f.rng = np.random.default_rng(ss)
            bclfs.append(f)
        A = bclfs[0].actions
        B, K = len(samples), A.shape[0]
        N = samples[0].X.shape[0]
        benv = BeliefEnv(problem, n_particles=N, obs_particles=N)
        rng = np.random.default_rng(s_mc)
        store = [{"W": np.empty(B), "thr": np.empty(B), "pred": np.empty((B, K)),
                  "mc": np.empty((B, K)), "se": np.empty((B, K)), "t": []} for _ in bclfs]
        bar = _bar(progress, B, f"{problem.name}: Monte Carlo", "belief")
        for i, smp in enumerate(samples):
            from ..belief import ParticleBelief

            b = ParticleBelief(problem, smp.X, np.random.default_rng(0), track_history=False)
            for f, st in zip(bclfs, store):
                tic = time.perf_counter()
                ev = f.evaluate(b)
                st["t"].append(time.perf_counter() - tic)
                st["W"][i] = ev.W
                st["thr"][i] = _threshold(ev.W, condition, c, eta)
                st["pred"][i] = ev.expected_next
            for a in range(K):
                Xn, Rn = next_beliefs(benv, smp.X, a, mc, rng)
                done = Rn <= 0.0
                for f, st in zip(bclfs, store):
                    W = f.reduce(f.view_q_many(Xn))[1]
                    if terminal_zero:
                        W = np.where(done, 0.0, W)
                    st["mc"][i, a] = W.mean()
                    st["se"][i, a] = W.std(ddof=1) / math.sqrt(mc)
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
    finally:
        torch.set_num_threads(threads)

    views = []
    for k, f, st in zip(subsets, bclfs, store):
        u_pred, u_true = np.empty((B, A.shape[1])), np.empty((B, A.shape[1]))
        for i, smp in enumerate(samples):
            u_pred[i] = min_deviation(A, st["pred"][i] <= st["thr"][i], smp.u_ref, st["pred"][i])[0]
            u_true[i] = min_deviation(A, st["mc"][i] <= st["thr"][i], smp.u_ref, st["mc"][i])[0]
        summary = classify(st["pred"], st["mc"], st["se"], st["thr"], z=z)
        changed = np.any(u_pred != u_true, axis=1)
        sure = np.array([decision_clear_cut(A, smp.u_ref, st["mc"][i], st["se"][i], st["thr"][i], z)
                         for i, smp in enumerate(samples)], dtype=bool)
        summary["clear_decisions"] = int(sure.sum())
        summary["input_change_rate"] = float(changed[sure].mean()) if sure.any() else math.nan
        summary["input_change_rate_all"] = float(changed.mean())
        summary["descent_predicted"] = int(sum(not (st["pred"][i] <= st["thr"][i]).any() for i in range(B)))
        summary["descent_true"] = int(sum(not (st["mc"][i] <= st["thr"][i]).any() for i in range(B)))
        summary["W_mean"] = float(st["W"].mean())
        summary["relative_abs_error"] = float(summary["mean_abs_error"] / max(np.abs(st["W"]).mean(), 1e-12))
        v = ViewResult(name=f.view, subsets=k, W=st["W"], threshold=st["thr"], pred=st["pred"],
                       mc=st["mc"], se=st["se"], u_pred=u_pred, u_true=u_true,
                       decision_s=float(np.median(st["t"])), summary=summary)
        summary["bclf_eval_median_s"] = v.decision_s
        views.append(v)
    config = {"condition": condition, "eta": eta, "c": c, "beliefs": beliefs, "mc": mc,
              "seed": seed, "z": z, "terminal_zero": bool(terminal_zero),
              "subsets": subsets, "episodes": episodes or max(2, math.ceil(beliefs / 10)),
              "model": model, "collect_options": nonfinite_as_text(opts),
              "n_particles": N}
    res = DecreaseTestResult(env=problem.name, config=config, views=views, beliefs=samples,
                             wall_time=time.perf_counter() - t0)
    if json_path is not None:
        atomic_write_json(json_path, res.to_json())
    return res
