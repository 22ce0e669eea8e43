"""Bit-identical batched-environment transitions across two source trees (issue 11: speed work
on `beliefcert.learning.vec_env.BatchedBeliefEnv` must not change a transition).

Steps fixed seeded `BatchedBeliefEnv` rollouts with fixed random actions and saves every
output (reset observations and R_eps, observations, rewards, dones, the infos' R_eps /
localized / TimeLimit.truncated, every terminal observation) and the hidden state at the end
(particles, true states, counters, one draw of each sub-environment's generator); then
compares two dumps byte for byte.  Run the dump once with each tree on ``PYTHONPATH``:

    PYTHONPATH=/work/main/src python tools/compare_vec_transitions.py dump /tmp/old.npz
    PYTHONPATH=$PWD/src       python tools/compare_vec_transitions.py dump /tmp/new.npz
    python tools/compare_vec_transitions.py compare /tmp/old.npz /tmp/new.npz   # exit 1 on a difference

The rollouts: Antenna with 16 environments for 200 steps (the training configuration) and
with 5, Bumper, Lightdark (roughening), the space platform (fused step), the 1-D toy and the
``Skid`` problem of ``tests/test_vec_env.py`` (state-dependent input matrix, walls, impossible
measurements, per-episode measurement instants); about 20 s.
"""
from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

import numpy as np

CASES = [("skid", 7, 80, None), ("antenna", 16, 200, None), ("antenna", 5, 120, None),
         ("bumper", 6, 60, None), ("lightdark", 6, 60, None), ("space", 4, 40, 1000),
         ("toy1d", 5, 60, None)]


def _skid():
    path = Path(__file__).resolve().parents[1] / "tests" / "test_vec_env.py"
    spec = importlib.util.spec_from_file_location("_vec_env_test_problems", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod.Skid()


def dump(out: str) -> None:
    import beliefcert as bc
    from beliefcert.learning.vec_env import BatchedBeliefEnv

    res = {}
    for name, B, steps, N in CASES:
        p = _skid() if name == "skid" else bc.make(name)
        kw = {"obs_particles": 40} if name == "skid" else {}
        v = BatchedBeliefEnv(p, B, n_particles=N, **kw)
        v.seed(7 + B)
        key = f"{name}{B}"
        res[f"{key}/reset"] = v.reset()
        res[f"{key}/reset_R"] = np.array([ri["R_eps"] for ri in v.reset_infos])
        rng = np.random.default_rng(123)
        O, Rw, D, I = [], [], [], []
        for k in range(steps):
            o, r, d, infos = v.step(rng.integers(0, v.action_space.n, B))
            O.append(o)
            Rw.append(r)
            D.append(d)
            for i, inf in enumerate(infos):
                I.append([k, i, inf["R_eps"], inf["localized"], inf["TimeLimit.truncated"],
                          "terminal_observation" in inf, len(inf)])
                if "terminal_observation" in inf:
                    res[f"{key}/term/{k}/{i}"] = inf["terminal_observation"]
        res[f"{key}/obs"], res[f"{key}/rew"], res[f"{key}/done"] = map(np.array, (O, Rw, D))
        res[f"{key}/info"] = np.array(I, dtype=float)
        res[f"{key}/X"], res[f"{key}/x"] = v.X.copy(), v.x.copy()
        res[f"{key}/counters"] = np.stack([v.k, v.fine, v.n_updates, v.n_recoveries])
        res[f"{key}/rng"] = np.array([g.random() for g in v.rngs])
        print(f"{key}: {steps} steps, {int(np.sum(D))} episode ends")
    np.savez(out, **res)


def compare(a_path: str, b_path: str) -> int:
    a, b = np.load(a_path), np.load(b_path)
    if set(a.files) != set(b.files):
        print("different arrays:", sorted(set(a.files) ^ set(b.files))[:10])
        return 1
    bad = [k for k in a.files if a[k].dtype != b[k].dtype or a[k].shape != b[k].shape
           or a[k].tobytes() != b[k].tobytes()]
    print(f"{len(a.files)} arrays: " + ("identical (bytes)" if not bad else f"DIFFER: {bad[:10]}"))
    return 1 if bad else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("dump").add_argument("out")
    c = sub.add_parser("compare")
    c.add_argument("a")
    c.add_argument("b")
    args = ap.parse_args(argv)
    if args.cmd == "dump":
        dump(args.out)
        return 0
    return compare(args.a, args.b)


if __name__ == "__main__":
    sys.exit(main())
