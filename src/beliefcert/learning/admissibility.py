"""How much room does the decrease condition leave the reference?  (docs/bclf.md, Section
"Why minimum deviation does not shorten paths here").

The minimum-deviation law (Eq. LyapControl, `beliefcert.control.lyapunov.min_deviation`)
returns u_ref while u_ref's nearest discrete input u satisfies the decrease condition.  With
the Bellman shortcut ``E{W_b(F(b, u))} = (r(b, u) - Q(b, u)) / gamma``, ``r = -1 - R_eps(b)``
and ``W_b(b) = -max_u Q(b, u) = -Q*`` the two conditions are a bound on the input's *Q gap*
``g(u) = Q* - Q(b, u) >= 0`` (how many rewards, about IG periods, the BCLF says u costs
against the greedy input)::

    asymptotic (Def. BCLF):    g(u) <= (1 + R_eps) - (1 - gamma c) W_b          (slack_c)
    finite-time (Def. FTBCLF): g(u) <= (1 + R_eps) - (1 - gamma) W_b - gamma min(W_b, eta)

Both slacks are below ``1 + R_eps`` for every c < 1 and eta > 0: **no coefficient admits an
input that the BCLF rates more than about one IG period behind the greedy one**.  c -> 1 and
eta -> 0 only widen the slack up to that cap.  Whether "information gathering on the way to
the goal" happens therefore depends on whether the goal direction is within about one period
of the best information-gathering input, a property of the map and of the learned Q, not of
the coefficient.

`admissibility_trace` runs closed-loop episodes of a BCLF controller and records, at every IG
decision, the gap of u_ref's nearest input, the slack, the mode the controller chose and the
applied input.  The controller's own verdict is tapped (the BCLF is evaluated once per
decision, by the controller itself), so the episodes are exactly those of `simulate`; the
recorded slack is checked against that verdict at every decision.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import validate
from ..errors import InvalidParameterError
from ..io import json_safe

__all__ = ["slack", "admissibility_trace", "AdmissibilityResult"]


def slack(R_eps: float, W: float, *, condition: str, gamma: float, c: float = 0.95,
          eta: float = 1.5) -> float:
    """The largest Q gap ``Q* - Q(b, u)`` an input may have and still pass the decrease
    condition (module doc); negative: not even the greedy input passes."""
    base = (1.0 + float(R_eps))
    if condition == "asymptotic":
        return base - (1.0 - gamma * c) * W
    if condition == "finite":
        return base - (1.0 - gamma) * W - gamma * min(W, eta)
    raise InvalidParameterError(f"condition must be 'asymptotic' or 'finite', got {condition!r}")


class _Tap:
    """A view of a `LearnedBCLF` that keeps the last evaluation (nothing else changes)."""

    def __init__(self, bclf):
        object.__setattr__(self, "_bclf", bclf)
        object.__setattr__(self, "last", None)

    def evaluate(self, belief):
        ev = self._bclf.evaluate(belief)
        object.__setattr__(self, "last", ev)
        return ev

    def __getattr__(self, name):
        return getattr(self._bclf, name)

    def __setattr__(self, name, value):          # e.g. the controller's reset sets rng
        setattr(self._bclf, name, value)


@dataclass
class AdmissibilityResult:
    env: str
    controller: str
    options: dict
    seed: int
    episodes: int
    per_episode: list = field(default_factory=list)   #: outcome and per-decision rows
    summary: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-ready (non-finite numbers as None)."""
        return json_safe({"env": self.env, "controller": self.controller, "options": self.options,
                "seed": self.seed, "episodes": self.episodes, "summary": self.summary,
                "per_episode": self.per_episode})

    def markdown(self) -> str:
        s = self.summary
        lines = [f"**Admissibility of u_ref: {self.env} / {self.controller} {self.options}** "
                 f"({self.episodes} episodes, seed {self.seed})", "",
                 "| quantity | value |", "|---|---|"]
        for key, text in (("success", "success rate"), ("path_length_successful", "path length (successful) [m]"),
                          ("constrained_decisions", "IG decisions with the BCLF constraint on"),
                          ("ref_admissible_rate", "share where u_ref's nearest input is admissible"),
                          ("gap_median", "median Q gap of u_ref's nearest input"),
                          ("slack_median", "median slack"), ("slack_max", "largest slack"),
                          ("reversal_rate", "share of consecutive constrained inputs that reverse"),
                          ("modes", "modes")):
            v = s.get(key)
            lines.append(f"| {text} | {v if not isinstance(v, float) else f'{v:.3g}'} |")
        return "\n".join(lines)


def admissibility_trace(env, controller: str = "ours", *, episodes: int = 20, seed: int = 0,
                        options: dict | None = None, progress: bool = True,
                        json_path=None) -> AdmissibilityResult:
    """Closed-loop episodes of a BCLF controller (``ours``, ``ref+bclf`` or ``sc``) with the
    gap and slack of u_ref at every IG decision (module doc)."""
    from ..control import registry
    from ..control.lyapunov import nearest_action
    from ..evaluate import episode_seeds, make_problem, problem_name
    from ..io import atomic_write_json, check_output_path
    from ..sim import simulate

    episodes = validate.count("episodes", episodes)
    seed = validate.seed(seed)
    if json_path is not None:
        check_output_path(json_path, what="--json")
    problem = make_problem(env)
    _check_memory(problem, episodes)
    options = dict(options or {})
    if "depart" in registry.spec(controller).options:   # Eq. LyapControl's decisions, no hold
        options.setdefault("depart", math.inf)
    stack = registry.make(controller, problem, **options)
    ctrl = stack.ig
    if ctrl is None or not hasattr(ctrl, "bclf"):
        raise InvalidParameterError(f"controller {controller!r} has no BCLF to analyse; use ours, "
                                    f"ref+bclf or sc")
    tap = _Tap(ctrl.bclf)
    ctrl.bclf = tap
    condition = getattr(ctrl, "condition", None)       # None: SC (no decrease condition)
    gamma = float(tap.gamma)
    rows: list = []
    inner = ctrl.act

    def act(belief, u_ref, t):
        d = inner(belief, u_ref, t)
        ev = tap.last
        k = nearest_action(tap.actions, u_ref)
        row = {"t": round(float(t), 6), "mode": d.mode, "R_eps": float(ev.R_eps), "W": float(ev.W),
               "gap": float(ev.Q.max() - ev.Q[k]), "u": np.asarray(d.u, float).tolist()}
        if condition is not None:
            row["slack"] = slack(ev.R_eps, ev.W, condition=condition, gamma=gamma, c=ctrl.c, eta=ctrl.eta)
            verdict = bool(ctrl.admissible(ev)[k])
            if d.mode != "ref" and verdict != (row["gap"] <= row["slack"] + 1e-9 * (1 + abs(ev.W))):
                raise AssertionError(f"slack formula disagrees with the controller's verdict at t={t}")
            row["ref_admissible"] = verdict
        rows.append(row)
        return d

    ctrl.act = act
    res = AdmissibilityResult(problem_name(env), controller, options, seed, episodes)
    seeds = episode_seeds(seed, episodes)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, desc=f"admissibility {res.env}/{controller}", unit="ep")
    try:
        for s in seeds:
            rows.clear()
            traj = simulate(problem, stack, seed=int(s))
            m = traj.metrics
            res.per_episode.append({"seed": int(s), "success": bool(m.success), "reached": bool(m.reached),
                                    "avoided": bool(m.avoided), "path_length": float(m.path_length),
                                    "decisions": list(rows)})
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    res.summary = _summary(res.per_episode, condition is not None)
    if json_path is not None:
        atomic_write_json(json_path, res.to_dict())
    return res


#: bytes a decision row of `admissibility_trace` holds (a dict of eight entries and its u)
ROW_BYTES = 1024


def _check_memory(problem, episodes: int) -> None:
    """Refuse, before any episode, a trace whose records cannot be held: every IG decision
    (at most horizon / ig_period per episode) keeps a row until the summary.  Without it
    ``--episodes 10000000000000`` ran episode after episode towards an out-of-memory kill."""
    from .. import resources

    decisions = resources.ig_decisions(problem)
    resources.require_memory(
        episodes * (resources.RESULT_BYTES + decisions * ROW_BYTES),
        f"an admissibility trace of {episodes:,} episodes (up to {decisions:,} decisions each)",
        hint="use fewer episodes")


def _summary(per_episode: list, has_condition: bool) -> dict:
    rows = [r for e in per_episode for r in e["decisions"]]
    con = [r for r in rows if r["mode"] != "ref"]
    modes: dict = {}
    for r in rows:
        modes[r["mode"]] = modes.get(r["mode"], 0) + 1
    rev = n_pairs = 0
    for e in per_episode:
        d = e["decisions"]
        for a, b in zip(d, d[1:]):
            if a["mode"] != "ref" and b["mode"] != "ref":
                ua, ub = np.asarray(a["u"]), np.asarray(b["u"])
                if np.linalg.norm(ua) > 0 and np.linalg.norm(ub) > 0:
                    n_pairs += 1
                    rev += float(ua @ ub) < 0
    succ = [e["path_length"] for e in per_episode if e["success"]]
    out = {"success": float(np.mean([e["success"] for e in per_episode])),
           "path_length_successful": float(np.mean(succ)) if succ else math.nan,
           "decisions": len(rows), "constrained_decisions": len(con), "modes": modes,
           "gap_median": float(np.median([r["gap"] for r in con])) if con else math.nan,
           "reversal_rate": rev / n_pairs if n_pairs else math.nan}
    if has_condition and con:
        out["ref_admissible_rate"] = float(np.mean([r["ref_admissible"] for r in con]))
        out["slack_median"] = float(np.median([r["slack"] for r in con]))
        out["slack_max"] = float(np.max([r["slack"] for r in con]))
        out["one_period_cap_max"] = float(np.max([1 + r["R_eps"] for r in con]))
    return out
