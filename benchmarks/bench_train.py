"""BCLF training throughput on Antenna: one `BeliefEnv` against the batched environment, and
the CPU time of one DQN gradient step.

``train_steps_per_s_antenna_single`` / ``train_steps_per_s_antenna_vec``: environment steps
(IG decisions, i.e. collected transitions) per second of the full training loop,
`beliefcert.learning.train.train` with the shipped Antenna config (DQN updates included: one
gradient step of batch 64 per 4 transitions, in both), one torch thread, measured from the
run's own progress lines after the warm-up (``learning_starts``), median over the logged
periods.  ``value`` is that rate; ``median_s`` its inverse (seconds per step); ``cpu_value``
the same rate per second of this process's CPU time (robust to other jobs time-slicing the
cores).  Each record also carries the **environment-only** rate (wall clock and CPU time)
(random actions, no learning, the same episodes and auto-resets: ``env_steps_per_s``),
measured in the same run, the CPU time per transition outside the environment
(``learn_cpu_ms_per_step``: the updates and SB3's collection), and the same training run with
SB3's DQN update as it comes (``stock_*``, ``speedup``: `_stock_update`, the plain extractor
through autograd and the for-loop Adam); the vec record the ratios to the single environment
(``ratio``: full training; ``env_ratio``: environment only).

``train_update_ms_antenna``: CPU time of one gradient step (``DQN.train``) of the Antenna
config as `train` builds it beside SB3's defaults, alternating in the same process over the
same replay data (real transitions); ``ratio`` = stock / ours.

``train_steps_per_s_antenna_vec_b256`` (a variant, not the default): the same loop with batch
256 and a quarter of the gradient steps (the same samples per transition, 4x fewer updates).

Measured (December 2026, this 2-core host with other jobs on it, load average 1.5-2.5; CPU
time is the steadier clock).  With the batched measurement fast paths (`problem.MeasureBatch`,
`problem.LogLikelihoodBatch`, declared by Antenna) and one normal draw per episode and fine
step, the environment alone takes 0.76-0.92 ms of CPU per transition against main's 0.98-1.09
(three alternating processes; interleaved in one process, fast paths off / on: 0.98 / 0.82,
1.20x); transitions and, after 4000 steps of seed 0, the exported weights are identical to
main's (``tools/compare_vec_transitions.py``; sha256 of the state dict).  Gradient clipping
and the fused Adam step as their kernels (`sb3.clip_and_adam_step`): 0.42 -> 0.28 ms of CPU
per gradient step, the same weights and Adam state bit for bit.  ``bench --only train``
right after main's, twice: vec 418 / 436 steps/s (CPU 418 / 438) against 349 / 387 (374 /
389), env alone 1304 / 1312 against 846 / 776, single (the same code) 194 / 200 against
179 / 164, b256 578 / 470 against 437 / 450; alternating training runs alone (first two
commits) 407 / 399 against 413 / 350.  The full loop moves by about the environment's share
(~0.8 of ~2.3 ms of CPU per transition) times its gain, which the load's noise (the single
environment's 164-200) hides in any one pair of runs.

Where the CPU goes per vector step (16 transitions) after that: 10 fine steps of 16 x 1000
particles, each ~0.4 ms of normal draws (16 generators, 32k normals, the same numbers
required), 0.45 ms range likelihood and measurements (``np.hypot`` ~0.3 ms), ~0.1 ms
``exp`` of the weights, 0.11 ms resampling and ~0.15 ms Euler step and noise products; then
four gradient steps of ~5.5 ms: target forward 1.65 (encoder on 64 x 128 particles 1.05,
head 0.5), online forward 2.0 and backward ~2, gradient clipping 0.33, Adam 0.38, sampling
0.17.  The head's 64 x 256 x 256 products run at ~36 GMAC/s (117 us each, module overhead
negligible): compute bound.  SB3's three ``set_training_mode`` calls per vector step cost
~0.17 ms (0.01 ms per transition; left).  So one thread at this replay ratio is bounded near
2 ms of CPU per transition (~500 steps/s); 1000 steps/s needs both cores or less learning
compute per transition (the b256 variant changes what is learnt and was not checked).

Threads (the "2 torch threads were far slower" note): two torch intra-op threads took 44-52 ms
of CPU (67-78 ms wall) per gradient step against 6.5-7.1 (9.6-10.7) with one
(``OMP_WAIT_POLICY=PASSIVE``: 11-17 / 24-36 ms; ``GOMP_SPINCOUNT=0``: 12 / 25-28): libgomp's
barriers around ops of ~0.1 ms, with the second core time-sliced among other jobs.  numba
runs no parallel kernel in training (``NUMBA_NUM_THREADS`` 2, threading layer "default":
nothing spins).  Two Python threads (torch and numpy release the GIL) did not help either:
the target forward beside the online forward and backward took 6.9-13.5 ms against 5.7-9.7
serial, the 16 per-belief likelihoods in two halves 0.69-3.3 against 0.63-1.7 ms; large numpy
work in two threads ran 1.7x faster only while a core was free.  The loop therefore stays at
one thread (``TrainConfig.threads`` = 1), which is also what a sweep of several trainings
needs (no oversubscription).
"""
from __future__ import annotations

import re
import statistics
import tempfile
import time

import numpy as np

B_VEC = 16


def _env_rate(B: int, seconds: float = 4.0) -> tuple[float, float]:
    """(wall-clock, CPU-time) environment steps per second, random actions."""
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
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - t0 < seconds:
        n += step()
    return n / (time.perf_counter() - t0), n / (time.process_time() - c0)


def _train_rate(B: int, steps: int, **cfg) -> dict:
    from beliefcert.learning.train import train

    marks: list[tuple[int, float, float]] = []
    warm = 1000

    def log(line: str) -> None:
        m = re.search(r"step\s+(\d+)/", line)
        if m:
            marks.append((int(m.group(1)), time.perf_counter(), time.process_time()))

    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        train("antenna", steps=steps, seed=0, out=f"{d}/m.pt", work_dir=f"{d}/w", n_envs=B,
              learning_starts=warm, eval_every=0, checkpoint_every=0, log_every=500,
              log=log, **cfg)
        wall = time.perf_counter() - t0
    wall_rates, cpu_rates = [], []
    for (n0, w0, c0), (n1, w1, c1) in zip(marks, marks[1:]):
        if n0 >= warm + 500:                    # periods entirely after the warm-up
            wall_rates.append((n1 - n0) / (w1 - w0))
            cpu_rates.append((n1 - n0) / (c1 - c0))
    return {"rate": statistics.median(wall_rates), "cpu_rate": statistics.median(cpu_rates),
            "periods": len(wall_rates), "wall_s": wall}


class _stock_update:
    """While active, `train` builds SB3's DQN as it comes (``DQN.train``, the plain extractor
    ``encoder(obs).amax(-2)`` through autograd, the default for-loop Adam): the obvious
    implementation the fast gradient step is measured against, in the same process."""

    def __enter__(self):
        from stable_baselines3 import DQN

        from beliefcert.learning import sb3, train

        self.saved = (sb3.BeliefDQN, train.sb3_policy_kwargs, sb3.SetFeaturesExtractor.forward)
        sb3.BeliefDQN = DQN
        train.sb3_policy_kwargs = lambda task: dict(task.policy_kwargs)
        sb3.SetFeaturesExtractor.forward = lambda self, obs: self.encoder(obs).amax(dim=-2)
        return self

    def __exit__(self, *exc):
        from beliefcert.learning import sb3, train

        sb3.BeliefDQN, train.sb3_policy_kwargs, sb3.SetFeaturesExtractor.forward = self.saved


def _record(name: str, B: int, steps: int, env_rate, stock: bool = True, **cfg) -> dict:
    r = _train_rate(B, steps, **cfg)
    rec = {"name": name, "median_s": 1.0 / r["rate"], "value": r["rate"], "unit": "steps/s",
           "cpu_value": r["cpu_rate"], "n_envs": B, "periods": r["periods"],
           "train_steps": steps, "wall_s": r["wall_s"], **cfg}
    if env_rate is not None:
        rec["env_steps_per_s"], rec["env_cpu_steps_per_s"] = env_rate
        # CPU per transition spent outside the environment (DQN updates, SB3's collection)
        rec["learn_cpu_ms_per_step"] = 1e3 * (1.0 / r["cpu_rate"] - 1.0 / env_rate[1])
    if stock:                        # the same run with SB3's DQN update as it comes
        with _stock_update():
            s = _train_rate(B, steps, **cfg)
        rec.update(stock_value=s["rate"], stock_cpu_value=s["cpu_rate"],
                   speedup=r["rate"] / s["rate"], cpu_speedup=r["cpu_rate"] / s["cpu_rate"])
        if env_rate is not None:
            rec["stock_learn_cpu_ms_per_step"] = 1e3 * (1.0 / s["cpu_rate"] - 1.0 / env_rate[1])
    return rec


class _StockSetExtractor:
    """The obvious extractor (what training used before `network.encode_max`):
    ``encoder(obs).amax(-2)`` through ``nn.Sequential`` and autograd."""

    def __new__(cls, observation_space, enc_hidden=(32, 32), latent=8):
        from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

        from beliefcert.learning.network import mlp

        class Stock(BaseFeaturesExtractor):
            def __init__(self):
                super().__init__(observation_space, features_dim=int(latent))
                self.encoder = mlp(observation_space.shape[-1], enc_hidden, latent)

            def forward(self, obs):
                return self.encoder(obs).amax(dim=-2)

        return Stock()


def _update_model(stock: bool, fill: int = 3_200):
    """A DQN of the Antenna config as `train` builds it (``stock``: SB3's defaults instead,
    plain extractor and for-loop Adam) over a replay buffer of ``fill`` transitions."""
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.logger import Logger

    import beliefcert as bc
    from beliefcert.learning.sb3 import BeliefDQN
    from beliefcert.learning.train import belief_task, sb3_policy_kwargs

    cfg = bc.make("antenna").train_config()
    task = belief_task("antenna", cfg)
    kw = sb3_policy_kwargs(task)
    if stock:
        kw = dict(task.policy_kwargs, features_extractor_class=_StockSetExtractor)
    env = task.make_env()
    torch.manual_seed(0)
    cls = DQN if stock else BeliefDQN
    model = cls("MlpPolicy", env, learning_rate=cfg.learning_rate, buffer_size=cfg.buffer_size,
                learning_starts=cfg.learning_starts, batch_size=cfg.batch_size, gamma=cfg.gamma,
                train_freq=cfg.train_freq, gradient_steps=cfg.gradient_steps,
                target_update_interval=cfg.target_update_interval, n_steps=cfg.n_steps,
                max_grad_norm=cfg.max_grad_norm, policy_kwargs=kw, seed=0, device="cpu",
                verbose=0)
    model.set_logger(Logger(folder=None, output_formats=[]))
    rb = model.replay_buffer
    # real transitions (random actions) of 16 batched episodes: resampled particle subsets
    # with their duplicates, as training samples them
    from beliefcert.learning.vec_env import BatchedBeliefEnv

    venv = BatchedBeliefEnv(bc.make("antenna"), 16)
    venv.seed(0)
    obs = venv.reset()
    rng = np.random.default_rng(0)
    for i in range(fill // 16):
        a = rng.integers(0, len(task.actions), 16)
        nxt, r, done, infos = venv.step(a)
        sl = slice(16 * i, 16 * i + 16)
        rb.observations[sl, 0] = obs
        rb.next_observations[sl, 0] = nxt
        for j in np.flatnonzero(done):
            rb.next_observations[16 * i + j, 0] = infos[j]["terminal_observation"]
        rb.actions[sl, 0, 0] = a
        rb.rewards[sl, 0] = r
        rb.dones[sl, 0] = done
        obs = nxt
    fill = fill // 16 * 16
    rb.pos = fill
    return model, cfg


def train_update_ms_antenna() -> dict:
    """CPU time of one DQN gradient step (``DQN.train(1, 64)``: replay sampling, target and
    online forward, Huber loss, backward, gradient clipping, Adam) of the Antenna config as
    `train` builds it, beside SB3's defaults (plain extractor, for-loop Adam) in the same run,
    alternating in rounds; one torch thread.  ``median_s``: ours (CPU seconds per update)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        models = {k: _update_model(k == "stock")[0] for k in ("stock", "ours")}
        times: dict = {k: [] for k in models}
        for m in models.values():
            m.train(4, 64)
        for _ in range(7):                     # rounds: both see the same load drift
            for k, m in models.items():
                c0 = time.process_time()
                for _ in range(10):            # as `train` calls it with 16 batched envs
                    m.train(4, 64)
                times[k].append((time.process_time() - c0) / 40)
    finally:
        torch.set_num_threads(threads)
    med = {k: statistics.median(v) for k, v in times.items()}
    return {"name": "train_update_ms_antenna", "median_s": med["ours"],
            "stock_median_s": med["stock"], "ratio": med["stock"] / med["ours"],
            "clock": "process CPU time", "batch_size": 64, "rounds": 7, "updates_per_round": 40}


_SINGLE: dict = {}
_VEC: dict = {}


def train_steps_per_s_antenna_single() -> dict:
    rec = _record("train_steps_per_s_antenna_single", 1, 4000, _env_rate(1))
    _SINGLE.update(rec)
    return rec


def train_steps_per_s_antenna_vec() -> dict:
    single = _SINGLE or train_steps_per_s_antenna_single()
    rec = _record("train_steps_per_s_antenna_vec", B_VEC, 8000, _env_rate(B_VEC))
    rec.update(ratio=rec["value"] / single["value"],
               cpu_ratio=rec["cpu_value"] / single["cpu_value"],
               env_ratio=rec["env_steps_per_s"] / single["env_steps_per_s"],
               env_cpu_ratio=rec["env_cpu_steps_per_s"] / single["env_cpu_steps_per_s"],
               single_value=single["value"], single_cpu_value=single["cpu_value"],
               single_env_steps_per_s=single["env_steps_per_s"],
               single_env_cpu_steps_per_s=single["env_cpu_steps_per_s"],
               goal="vec >= 1000 steps/s and >= 5x single")
    _VEC.update(rec)
    return rec


def train_steps_per_s_antenna_vec_b256() -> dict:
    rec = _record("train_steps_per_s_antenna_vec_b256", B_VEC, 8000, None, stock=False,
                  batch_size=256, train_freq=16)
    vec = _VEC or train_steps_per_s_antenna_vec()
    rec.update(ratio_to_vec=rec["value"] / vec["value"],
               cpu_ratio_to_vec=rec["cpu_value"] / vec["cpu_value"])
    return rec


BENCHMARKS = {"train_update_ms_antenna": train_update_ms_antenna,
              "train_steps_per_s_antenna_single": train_steps_per_s_antenna_single,
              "train_steps_per_s_antenna_vec": train_steps_per_s_antenna_vec,
              "train_steps_per_s_antenna_vec_b256": train_steps_per_s_antenna_vec_b256}
