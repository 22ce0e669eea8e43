"""BCLF training throughput on Antenna: one `BeliefEnv` against the batched environment.

``train_steps_per_s_antenna_single`` / ``train_steps_per_s_antenna_vec``: environment steps
(IG decisions, i.e. collected transitions) per second of the full training loop,
`beliefcert.learning.train.train` with the shipped Antenna config (DQN updates included: one
gradient step of batch 64 per 4 transitions, in both), one torch thread, measured from the
run's own progress lines after the warm-up (``learning_starts``), median over the logged
periods.  ``value`` is that rate; ``median_s`` its inverse (seconds per step).  Each record
also carries the **environment-only** rate (random actions, no learning, the same episodes
and auto-resets: ``env_steps_per_s``), measured in the same run, and the vec record the
ratios to the single environment (``ratio``: full training; ``env_ratio``: environment only).

``train_steps_per_s_antenna_vec_b256`` (a variant, not the default): the same loop with batch
256 and a quarter of the gradient steps (the same samples per transition, 4x fewer updates).
"""
from __future__ import annotations

import re
import statistics
import tempfile
import time

import numpy as np

B_VEC = 16


def _env_rate(B: int, seconds: float = 4.0) -> float:
    import beliefcert as bc
    from beliefcert.learning.belief_env import BeliefEnv
    from beliefcert.learning.vec_env import BatchedBeliefEnv

    p = bc.make("antenna")
    rng = np.random.default_rng(1)
    if B == 1:
        env = BeliefEnv(p)
        env.reset(seed=0)

        def step():
            _, _, term, trunc, _ = env.step(int(rng.integers(9)))
            if term or trunc:
                env.reset()
            return 1
    else:
        venv = BatchedBeliefEnv(p, B)
        venv.seed(0)
        venv.reset()

        def step():
            venv.step(rng.integers(0, 9, B))
            return B
    step()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        n += step()
    return n / (time.perf_counter() - t0)


def _train_rate(B: int, steps: int, **cfg) -> dict:
    from beliefcert.learning.train import train

    lines: list[str] = []
    warm = 1000
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        train("antenna", steps=steps, seed=0, out=f"{d}/m.pt", work_dir=f"{d}/w", n_envs=B,
              learning_starts=warm, eval_every=0, checkpoint_every=0, log_every=500,
              log=lines.append, **cfg)
        wall = time.perf_counter() - t0
    rates = []
    for line in lines:
        m = re.search(r"step\s+(\d+)/\d+\s+(\d+) steps/s", line)
        if m and int(m.group(1)) > warm + 500:          # periods entirely after the warm-up
            rates.append(float(m.group(2)))
    rate = statistics.median(rates)
    return {"rate": rate, "periods": len(rates), "wall_s": wall}


def _record(name: str, B: int, steps: int, env_rate: float, **cfg) -> dict:
    r = _train_rate(B, steps, **cfg)
    return {"name": name, "median_s": 1.0 / r["rate"], "value": r["rate"], "unit": "steps/s",
            "n_envs": B, "env_steps_per_s": env_rate, "periods": r["periods"],
            "train_steps": steps, "wall_s": r["wall_s"], **cfg}


_SINGLE: dict = {}


def train_steps_per_s_antenna_single() -> dict:
    rec = _record("train_steps_per_s_antenna_single", 1, 4000, _env_rate(1))
    _SINGLE.update(rec)
    return rec


def train_steps_per_s_antenna_vec() -> dict:
    single = _SINGLE or train_steps_per_s_antenna_single()
    rec = _record("train_steps_per_s_antenna_vec", B_VEC, 8000, _env_rate(B_VEC))
    rec.update(ratio=rec["value"] / single["value"],
               env_ratio=rec["env_steps_per_s"] / single["env_steps_per_s"],
               single_value=single["value"], single_env_steps_per_s=single["env_steps_per_s"],
               goal="vec >= 1000 steps/s and >= 5x single")
    return rec


def train_steps_per_s_antenna_vec_b256() -> dict:
    rec = _record("train_steps_per_s_antenna_vec_b256", B_VEC, 8000, float("nan"),
                  batch_size=256, train_freq=16)
    rec.pop("env_steps_per_s")
    return rec


BENCHMARKS = {"train_steps_per_s_antenna_single": train_steps_per_s_antenna_single,
              "train_steps_per_s_antenna_vec": train_steps_per_s_antenna_vec,
              "train_steps_per_s_antenna_vec_b256": train_steps_per_s_antenna_vec_b256}
