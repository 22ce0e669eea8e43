"""Choose the departure slack of the horizon-aware rule for a problem, then report it.

`ours` ends information gathering at the first localisation (Eq. LyapControl).  Where the
goal lies in the dark, a robot that localises early drifts unobserved until the horizon; the
departure rule (`beliefcert.control.lyapunov.DepartureRule`) holds the belief localised with
the greedy BCLF input until ``t + (the reference's travel time) + slack`` reaches the horizon.
The slack is a per-problem choice: this script sweeps it on *tuning* seeds, picks the best,
and evaluates the pick once on a *report* seed that the sweep never saw (never choose on the
seed you report).

    python examples/departure_slack.py [--env antenna|MODULE:FACTORY] [--slacks inf,0.25,0.5,1] [--episodes K]
                                       [--tuning-seeds 6100,6200] [--report-seed 9600] [--workers 2]

``inf`` is the paper's rule.  Declare the pick on your problem as ``departure_slack = S`` (a
dataclass field) or pass it per run as ``--opt depart=S``.
"""
from __future__ import annotations

import argparse
import math

import beliefcert as bc


def sweep(env, slacks: list[float], episodes: int, seeds: list[int], workers: int) -> dict:
    """Success of `ours` per slack, pooled over the tuning seeds."""
    out = {}
    for s in slacks:
        hits = 0
        for seed in seeds:
            r = bc.evaluate(env, "ours", episodes=episodes, seed=seed, workers=workers,
                            options={"depart": s})
            hits += round(r.success * episodes)
        out[s] = hits / (episodes * len(seeds))
        print(f"slack {s:g} s: success {out[s]:.3f} over {episodes * len(seeds)} tuning episodes",
              flush=True)
    return out


def choose(scores: dict) -> float:
    """The slack with the best score; among ties the largest finite one (farthest from the
    cliff at 0, where the robot arrives at the horizon); inf only when it alone is best."""
    best = max(scores.values())
    ties = [s for s, v in scores.items() if v == best]
    return max((s for s in ties if math.isfinite(s)), default=ties[0])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="antenna")
    ap.add_argument("--slacks", default="inf,0.25,0.5,1")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--tuning-seeds", default="6100,6200")
    ap.add_argument("--report-seed", type=int, default=9600)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    env = a.env
    if ":" in env:                      # MODULE:FACTORY, as on the command line (imports it)
        from beliefcert.cli import load_factory
        env = load_factory(env)
    slacks = [float(x) for x in a.slacks.split(",")]
    seeds = [int(x) for x in a.tuning_seeds.split(",")]
    if a.report_seed in seeds:
        ap.error("the report seed must not be a tuning seed")
    pick = choose(sweep(env, slacks, a.episodes, seeds, a.workers))
    r = bc.evaluate(env, "ours", episodes=a.episodes, seed=a.report_seed, workers=a.workers,
                    options={"depart": pick})
    print(f"chosen slack {pick:g} s; report seed {a.report_seed}: reach {r.reach:.2f} "
          f"avoid {r.avoid:.2f} success {r.success:.2f} over {a.episodes} episodes")


if __name__ == "__main__":
    main()
