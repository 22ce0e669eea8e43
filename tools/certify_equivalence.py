"""Prove that a change to the BCBF filter leaves its behaviour unchanged, bit for bit.

Run it once per source tree (``dump``), then compare the two dumps (``compare``)::

    PYTHONPATH=/tmp/old/src python tools/certify_equivalence.py dump /tmp/eq_old.json
    PYTHONPATH=$PWD/src     python tools/certify_equivalence.py dump /tmp/eq_new.json
    python tools/certify_equivalence.py compare /tmp/eq_old.json /tmp/eq_new.json

``dump`` records, as exact hex bytes / hashes:

* ``certify``: for each environment (space, space-goal, antenna, bumper, lightdark, toy1d) and
  N = 8000 and 100,000, several random beliefs (the initial belief, spread and shifted
  particles, a few filtered and random propagation steps so that the history state xi is a
  real running minimum; one belief pushed into the avoid set so that recovery rows and
  infeasible QPs occur) and several nominal inputs each (inside, on and outside the input box):
  the certified input u (bytes), status, p, C, active, modified, and the SHA-256 of the rows
  (A, b, index) of `BeliefCBF.constraints`; `BeliefCBF.preview` of the nominal inputs; and
  `rcbf_rows` (scaled and unscaled) on the particles;
* ``simulate``: whole episodes (`beliefcert.simulate`) of space ``ours`` / ``ref+bcbf`` and
  Antenna / Bumper ``ours`` for a few seeds: every metric except the wall time, and hashes
  of the true path, the inputs and the means.

``compare`` lists every key whose value differs (exit status 1 if any).
"""
from __future__ import annotations

import hashlib
import json
import sys

import numpy as np


def _h(*arrays) -> str:
    m = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        m.update(str(a.dtype).encode() + str(a.shape).encode())
        m.update(a.tobytes())
    return m.hexdigest()[:32]


def _beliefs(P, N, rng):
    """A few (label, belief) pairs of N particles for problem P."""
    import beliefcert as bc
    from beliefcert.control.barrier import BeliefCBF
    from beliefcert.control.reference import reference_input

    f = BeliefCBF(P)
    lo, hi = np.asarray(P.u_low, float), np.asarray(P.u_high, float)
    out = []
    for case in range(4):
        X = P.sample_initial(N, rng)
        if case == 1:        # spread out
            X = X + 0.3 * X.std(axis=0) * rng.standard_normal(X.shape)
        if case == 3:        # pushed towards / into the avoid set: recovery rows
            X = X + (0.5 + rng.random()) * X.std(axis=0) * rng.standard_normal(X.shape)
        X = P.constrain(X)
        b = bc.ParticleBelief(P, np.ascontiguousarray(X), rng)
        for step in range(3 + case):
            u = (f.certify(b, reference_input(P, b.mean)).u if step % 2 == 0
                 else lo + (hi - lo) * rng.random(lo.shape[0]))
            b.propagate(u)
        out.append((f"case{case}", b))
    return f, out


def dump(path: str) -> None:
    import beliefcert as bc
    from beliefcert.control.barrier import rcbf_rows

    res: dict = {}
    for env in ("space", "space-goal", "antenna", "bumper", "lightdark", "toy1d"):
        P = bc.make(env)
        lo, hi = np.asarray(P.u_low, float), np.asarray(P.u_high, float)
        for N in (8000, 100_000):
            rng = np.random.default_rng(1000 + N)
            f, beliefs = _beliefs(P, N, rng)
            for label, b in beliefs:
                key = f"certify/{env}/N{N}/{label}"
                con = f.constraints(b)
                res[key + "/rows"] = [_h(con.A, con.b, con.index), con.p, float(con.C).hex(), con.n_unsafe]
                U = [0.5 * (lo + hi), lo, hi, 2.0 * hi, lo + (hi - lo) * rng.random(lo.shape[0]),
                     lo + (hi - lo) * rng.random(lo.shape[0]), 1.5 * (lo + (hi - lo) * rng.random(lo.shape[0]))]
                for j, u in enumerate(U):
                    a = f.certify(b, u)
                    res[f"{key}/u{j}"] = [np.asarray(a.u, float).tobytes().hex(), a.status, a.p,
                                          float(a.bound).hex(), a.active, bool(a.modified)]
                res[key + "/preview"] = _h(f.preview(b, np.array(U)))
                if N == 8000 and label == "case0":
                    for scaled in (True, False):
                        A, bb, h = rcbf_rows(P, b.X, scaled=scaled)
                        res[f"rcbf_rows/{env}/scaled={scaled}"] = _h(A, bb, h)
            print(env, N, "done", flush=True)
    for env, ctrl, seeds in (("space", "ours", (0, 1, 2)), ("space", "ref+bcbf", (0, 1, 2)),
                             ("antenna", "ours", (0, 1)), ("bumper", "ours", (0, 1))):
        P = bc.make(env)
        for s in seeds:
            tr = bc.simulate(P, ctrl, seed=s)
            m = tr.metrics.to_dict()
            m.pop("wall_time", None)
            res[f"simulate/{env}/{ctrl}/seed{s}"] = [json.dumps(m, sort_keys=True, default=str),
                                                     _h(tr.x_fine, tr.u, tr.mean),
                                                     json.dumps(tr.filter_status, sort_keys=True)]
            print(env, ctrl, s, m["success"], flush=True)
    with open(path, "w") as fh:
        json.dump(res, fh, indent=0, sort_keys=True)


def compare(a: str, b: str) -> int:
    A, B = json.load(open(a)), json.load(open(b))
    keys = sorted(set(A) | set(B))
    bad = [k for k in keys if A.get(k) != B.get(k)]
    for k in bad:
        print("DIFFERS", k, A.get(k), B.get(k))
    n_cert = sum(k.endswith(tuple(f"/u{j}" for j in range(7))) for k in keys)
    print(f"{len(keys) - len(bad)} of {len(keys)} entries identical ({n_cert} certify calls, "
          f"{sum(k.startswith('simulate/') for k in keys)} episodes)")
    statuses: dict = {}
    for k in keys:
        if k.startswith("certify/") and "/u" in k:
            statuses[A[k][1]] = statuses.get(A[k][1], 0) + 1
    print("certify statuses:", statuses)
    return 1 if bad else 0


if __name__ == "__main__":
    if sys.argv[1] == "dump":
        dump(sys.argv[2])
    else:
        sys.exit(compare(sys.argv[2], sys.argv[3]))
