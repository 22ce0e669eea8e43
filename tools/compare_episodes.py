"""Bit-identical episodes across two source trees (issue 11: speed work must not change results).

Dumps, for a fixed list of episodes, every per-episode metric (wall time excepted), the filter
statuses, the IG modes and the SHA-256 of every trajectory array (times, true path, belief
mean / std, R_eps, inputs, W, fine path, particle snapshots); then compares two dumps exactly.
Run the dump once with each tree on ``PYTHONPATH`` (e.g. an old commit checked out with
``git worktree add --detach /tmp/old <commit>``):

    PYTHONPATH=/tmp/old/src python tools/compare_episodes.py dump /tmp/old.pkl
    PYTHONPATH=$PWD/src     python tools/compare_episodes.py dump /tmp/new.pkl
    python tools/compare_episodes.py compare /tmp/old.pkl /tmp/new.pkl   # exit 1 on a difference

The termination label "goal" of trees before 2026-12-22 compares equal to its new name
"belief-goal" (the belief entered S_b; `_relabel`).

The episodes: the space platform (20-s horizon; 8000 particles) with ``ours`` (seeds 0-3, one
with particle snapshots), ``ref+bcbf`` (0, 1), ``sc``, ``ref+bclf``, ``ref``; the goal-avoid
scenario with ``ours``; one full 60-s ``ours`` episode that reaches the goal (seed 4); and
Lightdark, Antenna, Bumper with ``ours`` and ``ref`` (seeds 0, 1): 23 episodes, about a minute.
``--quick`` takes three of them.
"""
from __future__ import annotations

import argparse
import hashlib
import pickle
import sys
import time

import numpy as np

CASES = ([("space", "ours", s, {}) for s in (0, 1, 2)]
         + [("space", "ref+bcbf", s, {}) for s in (0, 1)]
         + [("space", "sc", 0, {}), ("space", "ref+bclf", 0, {}), ("space", "ref", 0, {}),
            ("space-goal", "ours", 0, {}), ("space", "ours", 3, {"record_particles": 50}),
            ("space60", "ours", 4, {})]
         + [(e, c, s, {}) for e in ("lightdark", "antenna", "bumper") for c in ("ours", "ref")
            for s in (0, 1)])
QUICK = [0, 5, 11]
ARRAYS = ("t", "true_state", "mean", "std", "R_eps", "u", "W", "t_fine", "x_fine")


def digest(tr) -> dict:
    d = tr.to_json()
    d["metrics"].pop("wall_time")
    arrays = {k: np.asarray(getattr(tr, k)) for k in ARRAYS}
    arrays["particles"] = np.asarray(tr.particles) if tr.particles else np.zeros(0)
    return {"json": d, "mode": list(tr.mode), "status": dict(tr.filter_status),
            "hash": {k: hashlib.sha256(np.ascontiguousarray(v).tobytes()).hexdigest()
                     for k, v in arrays.items()}}


def dump(path: str, quick: bool) -> None:
    from beliefcert import make, simulate

    out = {}
    for i, (env, ctrl, seed, kw) in enumerate(CASES):
        if quick and i not in QUICK:
            continue
        if env == "space60":
            p = make("space")
        elif env.startswith("space"):
            p = make(env, horizon=20.0)
        else:
            p = make(env)
        t0 = time.perf_counter()
        tr = simulate(p, ctrl, seed=seed, **kw)
        out[(env, ctrl, seed, tuple(kw))] = digest(tr)
        m = tr.metrics
        print(f"{env:10s} {ctrl:9s} seed {seed}: success={m.success} {m.terminated} at "
              f"{m.duration:g} s ({time.perf_counter() - t0:.1f} s)", flush=True)
    with open(path, "wb") as f:
        pickle.dump(out, f)


def _relabel(dump: dict) -> dict:
    """A dump of a tree from before 2026-12-22 with its termination value "goal" under the
    name the same event has since ("belief-goal": the belief entered S_b); nothing else
    changes, so episodes that differ in anything but the label still differ."""
    for d in dump.values():
        m = d["json"]["metrics"]
        if m.get("terminated") == "goal":
            m["terminated"] = "belief-goal"
    return dump


def compare(a_path: str, b_path: str) -> int:
    with open(a_path, "rb") as f:
        a = _relabel(pickle.load(f))
    with open(b_path, "rb") as f:
        b = _relabel(pickle.load(f))
    if a.keys() != b.keys():
        print("the dumps hold different episodes")
        return 1
    bad = 0
    for k in a:
        if a[k] != b[k]:
            bad += 1
            what = [f for f in a[k]["hash"] if a[k]["hash"][f] != b[k]["hash"][f]]
            print("DIFFERENT", k, "arrays:", what, "metrics equal:",
                  a[k]["json"]["metrics"] == b[k]["json"]["metrics"])
    print(f"{len(a)} episodes compared, {bad} differ")
    return 1 if bad else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("dump")
    d.add_argument("out")
    d.add_argument("--quick", action="store_true")
    c = sub.add_parser("compare")
    c.add_argument("a")
    c.add_argument("b")
    args = ap.parse_args(argv)
    if args.cmd == "dump":
        dump(args.out, args.quick)
        return 0
    return compare(args.a, args.b)


if __name__ == "__main__":
    sys.exit(main())
