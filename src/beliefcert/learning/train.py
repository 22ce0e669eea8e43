"""Learning a BCLF with DQN (Section "Learning a Belief CLF"), read top to bottom.

``train(env, steps, seed, out)`` builds the belief MDP (`BeliefEnv`), a stable-baselines3 DQN
whose Q-network is the permutation-invariant `SetQNet` (a custom features extractor holding
the set encoder + max-pool, ``net_arch`` = the Q head), trains it with gamma = 0.99, evaluates
the greedy policy periodically, keeps a resumable training state (SB3 model + replay buffer)
in a work folder, and exports the learned Q-network to a safe, versioned checkpoint
(`checkpoint.py`).  The two-particle analysis trains through the same loop
(``env="two-particle"``, an MLP without encoder).

The per-environment settings are the named configs in `CONFIGS` (data, not branches).
"""
from __future__ import annotations

import json
import os
import time
import warnings
from collections import deque
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import InvalidParameterError


@dataclass(frozen=True)
class TrainConfig:
    """DQN settings of one BCLF training run (one named config per environment)."""

    steps: int = 150_000                #: environment steps (IG decisions)
    gamma: float = 0.99                 #: discount (paper)
    learning_rate: float = 5e-4
    buffer_size: int = 100_000          #: replay memory in transitions
    batch_size: int = 64
    learning_starts: int = 2_000
    train_freq: int = 4                 #: env steps per gradient step
    gradient_steps: int = 1
    target_update_interval: int = 1_000
    n_steps: int = 1                    #: n-step returns (SB3 n_steps; 1: the plain Bellman target)
    exploration_fraction: float = 0.3   #: fraction of steps over which eps decays 1 -> final
    exploration_final_eps: float = 0.05
    max_grad_norm: float = 10.0
    head_hidden: tuple = (256, 256, 256)  #: Q head g_theta (Fig. CLFArch)
    enc_hidden: tuple = (32, 32)        #: per-particle encoder e_psi
    latent: int = 8
    obs_particles: int = 128            #: particle subset per observation
    train_particles: int | None = None  #: belief size in training (None: min(problem N, 1000))
    max_episode_steps: int | None = None  #: truncation (None: the problem horizon)
    eval_every: int = 10_000            #: env steps between greedy evaluations (0: never)
    eval_episodes: int = 10
    checkpoint_every: int = 25_000      #: env steps between resumable checkpoints (0: end only)
    save_replay: bool = True            #: keep the replay buffer in the resume state
    log_every: int = 5_000
    threads: int = 1                    #: torch threads (2 cores shared: 1)
    guide: str | None = None            #: heuristic for exploratory actions (`learning.guides`)
    guide_prob: float = 0.5             #: fraction of exploratory actions the guide takes


#: Named training configs (Section "Simulation Setup": Q head 3x256, 3x128 for Lightdark).
CONFIGS: dict[str, TrainConfig] = {
    "lightdark": TrainConfig(head_hidden=(128, 128, 128), steps=120_000),
    # long-horizon problems (episodes rarely terminate early): 3-step returns and more frequent
    # target syncs propagate values ~5x faster per step (1-step targets with a 1000-step sync
    # contract the value error by only gamma = 0.99 per sync; antenna v1 did not learn in 60k)
    # Antenna: random exploration localises in ~10 % of the episodes and three unguided runs
    # (5 Hz) learnt nothing; half of the exploratory actions follow the range-descent guide
    "antenna": TrainConfig(steps=120_000, n_steps=3, target_update_interval=500,
                           exploration_fraction=0.15, guide="range-descent"),
    "bumper": TrainConfig(steps=120_000, n_steps=3, target_update_interval=500,
                          exploration_fraction=0.15),
    "space": TrainConfig(steps=100_000, buffer_size=50_000, eval_every=20_000, eval_episodes=4,
                         n_steps=3, target_update_interval=500, exploration_fraction=0.15,
                         max_episode_steps=300),
    "two-particle": TrainConfig(steps=150_000, buffer_size=100_000, learning_starts=1_000,
                                eval_every=10_000, eval_episodes=50, exploration_fraction=0.2,
                                learning_rate=5e-4, checkpoint_every=0, save_replay=False),
}


@dataclass
class TrainingTask:
    """What differs between training problems: the env factory, the network, the metadata."""

    env: str
    make_env: Callable[[], object]
    arch: dict
    policy_kwargs: dict
    actions: np.ndarray
    bounds: np.ndarray
    obs_particles: int
    train_particles: int | None
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class TrainResult:
    path: str                 #: the exported checkpoint
    env: str
    steps: int
    seed: int
    wall_time_s: float        #: total over all (resumed) sessions
    evaluations: list         #: [{"step", "return", "length", "localized"}, ...]


def belief_task(env: str, cfg: TrainConfig, env_overrides: dict | None = None) -> TrainingTask:
    """The BCLF task of a registered environment (`BeliefEnv` + `SetQNet`)."""
    from .. import problems
    from .belief_env import BeliefEnv
    from .network import set_arch
    from .sb3 import SetFeaturesExtractor

    problem = problems.make(env, **(env_overrides or {}))
    probe = BeliefEnv(problem, n_particles=cfg.train_particles, obs_particles=cfg.obs_particles,
                      max_steps=cfg.max_episode_steps)
    arch = set_arch(problem.n, len(problem.ig_actions), cfg.head_hidden, cfg.enc_hidden, cfg.latent)
    return TrainingTask(
        env=env,
        make_env=lambda: BeliefEnv(problem, n_particles=probe.n_particles,
                                   obs_particles=probe.obs_particles, max_steps=probe.max_steps),
        arch=arch,
        policy_kwargs=dict(features_extractor_class=SetFeaturesExtractor,
                           features_extractor_kwargs=dict(enc_hidden=list(cfg.enc_hidden),
                                                          latent=cfg.latent),
                           net_arch=list(cfg.head_hidden)),
        actions=np.asarray(problem.ig_actions, float), bounds=np.asarray(problem.bounds, float),
        obs_particles=probe.obs_particles, train_particles=probe.n_particles,
        extra={"episode_steps": probe.max_steps, "eps": float(problem.eps),
               "delta_l": float(problem.delta_l), "meas_period": float(problem.meas_period),
               "ig_period": float(problem.ig_period), "env_overrides": dict(env_overrides or {})})


def _task(env: str, cfg: TrainConfig, env_overrides: dict | None) -> TrainingTask:
    if env == "two-particle":
        from .two_particle import training_task
        return training_task(cfg)
    return belief_task(env, cfg, env_overrides)


def default_work_dir(env: str, seed: int) -> Path:
    return Path("runs") / f"train-{env}-s{seed}"


def train(env: str, steps: int | None = None, seed: int = 0, out: str | os.PathLike | None = None,
          *, config: TrainConfig | None = None, resume: bool = False,
          work_dir: str | os.PathLike | None = None, progress: bool = True,
          log: Callable[[str], None] | None = None, env_overrides: dict | None = None,
          **overrides) -> TrainResult:
    """Train the BCLF of ``env`` by DQN and export it to ``out`` (default models/<env>.pt).

    ``config`` defaults to ``CONFIGS[env]`` (or `TrainConfig()`); keyword ``overrides`` replace
    its fields (e.g. ``eval_every=0``); ``env_overrides`` are problem parameters (as
    ``beliefcert.make(env, **env_overrides)``; eps and delta_l are recorded in the checkpoint
    and checked when it is loaded).  ``resume=True`` continues the run kept in ``work_dir``
    (default ``runs/train-<env>-s<seed>``) up to ``steps`` total.  Progress lines go to
    ``log`` (default print) when ``progress`` is true.
    """
    import torch
    from stable_baselines3 import DQN

    from .checkpoint import default_model_dir, save_checkpoint

    cfg = config or CONFIGS.get(env, TrainConfig())
    if steps is not None:
        overrides["steps"] = int(steps)
    bad = set(overrides) - set(TrainConfig.__dataclass_fields__)
    if bad:
        raise InvalidParameterError(f"unknown training setting(s) {sorted(bad)}; valid: "
                                    f"{', '.join(TrainConfig.__dataclass_fields__)}")
    cfg = replace(cfg, **overrides)
    if cfg.steps < 1:
        raise InvalidParameterError(f"steps must be >= 1, got {cfg.steps}")
    if not 0.0 <= cfg.guide_prob <= 1.0:
        raise InvalidParameterError(f"guide_prob must lie in [0, 1], got {cfg.guide_prob}")
    if cfg.guide is not None:
        from .guides import get_guide
        guide = get_guide(cfg.guide)
    say = (log or (lambda s: print(s, flush=True))) if progress else (lambda s: None)
    torch.set_num_threads(max(1, int(cfg.threads)))
    task = _task(env, cfg, env_overrides)
    out = Path(out) if out is not None else default_model_dir() / f"{env}.pt"
    work = Path(work_dir) if work_dir is not None else default_work_dir(env, seed)
    work.mkdir(parents=True, exist_ok=True)
    state_path, replay_path, record_path = work / "dqn.zip", work / "replay.pkl", work / "record.json"

    train_env = task.make_env()
    train_env.reset(seed=int(seed))
    train_env.action_space.seed(int(seed))
    record = {"wall_time_s": 0.0, "evaluations": [], "sessions": 0}
    if resume and state_path.exists():
        with warnings.catch_warnings():   # SB3 warns that n_steps is "ignored": the saved
            warnings.filterwarnings("ignore", message=".*n_steps.*")   # buffer kwargs carry it
            model = DQN.load(state_path, env=train_env, device="cpu")
        if replay_path.exists():
            model.load_replay_buffer(replay_path)
        if record_path.exists():
            record = json.loads(record_path.read_text())
        say(f"[train {env}] resuming from {state_path} at step {model.num_timesteps}")
    else:
        model = DQN(
            "MlpPolicy", train_env, learning_rate=cfg.learning_rate, buffer_size=cfg.buffer_size,
            learning_starts=cfg.learning_starts, batch_size=cfg.batch_size, gamma=cfg.gamma,
            train_freq=cfg.train_freq, gradient_steps=cfg.gradient_steps,
            target_update_interval=cfg.target_update_interval, n_steps=cfg.n_steps,
            exploration_fraction=cfg.exploration_fraction,
            exploration_final_eps=cfg.exploration_final_eps, max_grad_norm=cfg.max_grad_norm,
            policy_kwargs=task.policy_kwargs, seed=int(seed), device="cpu", verbose=0)
    if cfg.guide is not None:            # exploratory actions: guide w.p. guide_prob
        from .guides import GuidedDiscrete
        try:                             # fail now, not deep inside SB3, if it does not fit
            guide(train_env)
        except (AttributeError, TypeError) as exc:
            raise InvalidParameterError(f"guide {cfg.guide!r} does not fit {env!r}: {exc}") from None
        model.action_space = GuidedDiscrete(train_env.action_space.n, train_env, guide,
                                            cfg.guide_prob, seed=int(seed) + int(model.num_timesteps))
    record["sessions"] = int(record.get("sessions", 0)) + 1
    eval_env = task.make_env()
    t_session = time.perf_counter()
    wall_before = float(record["wall_time_s"])

    def wall() -> float:
        return wall_before + time.perf_counter() - t_session

    def export(path: Path, n_steps: int) -> Path:
        net = extract_qnet(model, task.arch)
        training = {"steps": int(n_steps), "seed": int(seed), "wall_time_s": round(wall(), 1),
                    "algorithm": "stable-baselines3 DQN", "config": asdict(cfg),
                    "evaluations": record["evaluations"], "threads": int(cfg.threads),
                    "cpu_count": os.cpu_count(), "sb3_version": _sb3_version()}
        return save_checkpoint(path, net, env=task.env, arch=task.arch, actions=task.actions,
                               bounds=task.bounds, gamma=cfg.gamma, obs_particles=task.obs_particles,
                               train_particles=task.train_particles, training=training,
                               extra=task.extra)

    def save_state() -> None:
        model.save(state_path)
        if cfg.save_replay:
            model.save_replay_buffer(replay_path)
        record["wall_time_s"] = wall()
        record_path.write_text(json.dumps(record, indent=1))

    callback = _progress_callback(cfg, task, eval_env, seed, say, record, wall, save_state)
    remaining = cfg.steps - int(model.num_timesteps)
    if remaining > 0:
        try:
            model.learn(total_timesteps=remaining, reset_num_timesteps=not (resume and model.num_timesteps > 0),
                        callback=callback)
        except KeyboardInterrupt:
            say(f"[train {env}] interrupted at step {model.num_timesteps}; saving resume state")
            save_state()
            raise
    save_state()
    path = export(out, int(model.num_timesteps))
    say(f"[train {env}] done: {model.num_timesteps} steps, {wall():.0f} s wall -> {path}")
    return TrainResult(path=str(path), env=env, steps=int(model.num_timesteps), seed=int(seed),
                       wall_time_s=wall(), evaluations=list(record["evaluations"]))


def extract_qnet(model, arch: dict):
    """Our torch Q-network with the weights of an SB3 DQN policy (online network)."""
    from .network import build_qnet, sb3_state_to_qnet

    net = build_qnet(arch)
    net.load_state_dict(sb3_state_to_qnet(model.policy.q_net.state_dict(), arch), strict=True)
    return net.float().eval()


def evaluate_greedy(model, env, episodes: int, seed: int) -> dict:
    """Mean return, length and localised fraction of the greedy policy over ``episodes``."""
    rets, lens, loc = [], [], []
    for i in range(int(episodes)):
        obs, info = env.reset(seed=int(seed) + i)
        done, ret, n = False, 0.0, 0
        while not done:
            a, _ = model.predict(obs, deterministic=True)
            obs, r, term, trunc, info = env.step(int(a))
            ret += r
            n += 1
            done = term or trunc
        rets.append(ret)
        lens.append(n)
        loc.append(bool(term))
    return {"return": float(np.mean(rets)), "length": float(np.mean(lens)),
            "localized": float(np.mean(loc))}


def _progress_callback(cfg, task, eval_env, seed, say, record, wall, save_state):
    from stable_baselines3.common.callbacks import BaseCallback

    class Progress(BaseCallback):
        def __init__(self):
            super().__init__()
            self.returns = deque(maxlen=50)
            self.lengths = deque(maxlen=50)
            self.loc = deque(maxlen=50)
            self.t_last, self.n_last = time.perf_counter(), None

        def _on_step(self) -> bool:
            for info, done in zip(self.locals["infos"], self.locals["dones"]):
                if done and "episode" in info:
                    self.returns.append(info["episode"]["r"])
                    self.lengths.append(info["episode"]["l"])
                    self.loc.append(bool(info.get("localized", False)))
            n = self.num_timesteps
            if self.n_last is None:
                self.n_last = n - 1
            if cfg.log_every and n % cfg.log_every == 0:
                now = time.perf_counter()
                fps = (n - self.n_last) / max(now - self.t_last, 1e-9)
                self.t_last, self.n_last = now, n
                stats = (f"ret {np.mean(self.returns):8.2f} len {np.mean(self.lengths):5.1f} "
                         f"loc {np.mean(self.loc):.2f}") if self.returns else "no episode yet"
                say(f"[train {task.env}] step {n:7d}/{cfg.steps} {fps:6.0f} steps/s "
                    f"eps {self.model.exploration_rate:.3f} {stats} wall {wall():.0f}s")
            if cfg.eval_every and n % cfg.eval_every == 0:
                ev = evaluate_greedy(self.model, eval_env, cfg.eval_episodes, 10_000 + int(seed))
                ev["step"] = int(n)
                ev["wall_time_s"] = round(wall(), 1)
                record["evaluations"].append(ev)
                say(f"[train {task.env}] eval @ {n}: return {ev['return']:.2f} length "
                    f"{ev['length']:.1f} localized {ev['localized']:.2f}")
            if cfg.checkpoint_every and n % cfg.checkpoint_every == 0:
                save_state()
            return True

    return Progress()


def _sb3_version() -> str:
    import stable_baselines3

    return stable_baselines3.__version__
