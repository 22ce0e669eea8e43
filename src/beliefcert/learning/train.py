"""Learning a BCLF with DQN (Section "Learning a Belief CLF"), read top to bottom.

``train(env, steps, seed, out)`` builds the belief MDP (`BeliefEnv`), a stable-baselines3 DQN
whose Q-network is the permutation-invariant `SetQNet` (a custom features extractor holding
the set encoder + max-pool, ``net_arch`` = the Q head), trains it with gamma = 0.99, evaluates
the greedy policy periodically, keeps an exact resume state in a run folder (`resume_state`:
JSON, tensors and plain arrays, never a pickle; every ``checkpoint_every`` steps, at the end
and on Ctrl-C), and exports the learned Q-network to a safe, versioned checkpoint
(`checkpoint.py`).  The two-particle analysis trains through the same loop
(``env="two-particle"``, an MLP without encoder).

Each environment declares its own settings (``train_config()`` on the problem class,
`beliefcert.spec`); nothing here looks an environment up by name.
"""
from __future__ import annotations

import json
import os
import time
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
    save_replay: bool = True            #: keep the replay buffer in the resume state (False:
                                        #: a resumed run starts with an empty buffer, not exact)
    log_every: int = 5_000
    threads: int = 1                    #: torch threads (2 cores shared: 1)
    guide: str | None = None            #: heuristic for exploratory actions (`learning.guides`)
    guide_prob: float = 0.5             #: fraction of exploratory actions the guide takes
    n_envs: int = 1                     #: episodes stepped together (`vec_env.BatchedBeliefEnv`;
                                        #: 1: one `BeliefEnv`). ``train_freq`` and
                                        #: ``gradient_steps`` keep their meaning per transition


#: the two-particle system's training config (it is not a problem, so it declares none);
#: every environment declares its own (``train_config()``, `beliefcert.spec.train_config`)
TWO_PARTICLE_CONFIG = TrainConfig(steps=150_000, buffer_size=100_000, learning_starts=1_000,
                                  eval_every=10_000, eval_episodes=50, exploration_fraction=0.2,
                                  learning_rate=5e-4, checkpoint_every=0)   # replay: 1.6 MB


def default_config(env, env_overrides: dict | None = None) -> TrainConfig:
    """The training config of ``env`` (a name or a problem object): what the problem declares
    (``train_config()``, `beliefcert.spec.train_config`; else ``TrainConfig()``), or
    `TWO_PARTICLE_CONFIG` for ``"two-particle"``."""
    if isinstance(env, str) and env == "two-particle":
        return TWO_PARTICLE_CONFIG
    from ..evaluate import make_problem
    from ..spec import train_config

    return train_config(make_problem(env, env_overrides))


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
    make_vec_env: Callable[[int], object] | None = None   #: B -> batched env (belief tasks)


@dataclass(frozen=True)
class TrainResult:
    path: str                 #: the exported checkpoint
    env: str
    steps: int
    seed: int
    wall_time_s: float        #: total over all (resumed) sessions
    evaluations: list         #: [{"step", "return", "length", "localized"}, ...]


def belief_task(env, cfg: TrainConfig, env_overrides: dict | None = None) -> TrainingTask:
    """The BCLF task of a registered environment or a problem object (`BeliefEnv` +
    `SetQNet`); the task (and so the checkpoint) records the problem's name."""
    from ..evaluate import make_problem, problem_name
    from .belief_env import BeliefEnv
    from .network import set_arch
    from .sb3 import SetFeaturesExtractor

    problem = make_problem(env, env_overrides)
    env = problem_name(env)
    probe = BeliefEnv(problem, n_particles=cfg.train_particles, obs_particles=cfg.obs_particles,
                      max_steps=cfg.max_episode_steps)
    arch = set_arch(problem.n, len(problem.ig_actions), cfg.head_hidden, cfg.enc_hidden, cfg.latent)
    return TrainingTask(
        env=env,
        make_env=lambda: BeliefEnv(problem, n_particles=probe.n_particles,
                                   obs_particles=probe.obs_particles, max_steps=probe.max_steps),
        make_vec_env=lambda B: _batched(problem, B, probe),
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


def _batched(problem, B: int, probe):
    from .vec_env import BatchedBeliefEnv

    return BatchedBeliefEnv(problem, B, n_particles=probe.n_particles,
                            obs_particles=probe.obs_particles, max_steps=probe.max_steps)


def vec_schedule(train_freq: int, gradient_steps: int, n_envs: int) -> tuple[int, int]:
    """SB3's ``(train_freq, gradient_steps)`` for ``n_envs`` environments that keep the
    single-environment replay ratio ``gradient_steps / train_freq`` per collected transition.

    SB3 counts ``train_freq`` in calls of ``VecEnv.step`` (``n_envs`` transitions each): the
    rollout is the fewest vector steps whose ``n_envs * train_freq_vec`` transitions hold a whole
    number of updates (antenna/bumper, 1 update per 4 transitions, 16 envs: 4 updates after
    every vector step).  ``gradient_steps = -1`` (one update per collected transition in SB3)
    and 0 (none) keep their meaning as they are."""
    import math

    B = int(n_envs)
    if B == 1:
        return int(train_freq), int(gradient_steps)
    if gradient_steps <= 0:
        return max(1, int(train_freq) // B), int(gradient_steps)
    g = math.gcd(int(train_freq), B * int(gradient_steps))
    tf = int(train_freq) // g
    return tf, B * int(gradient_steps) * tf // int(train_freq)


def _task(env, cfg: TrainConfig, env_overrides: dict | None) -> TrainingTask:
    if isinstance(env, str) and env == "two-particle":
        from .two_particle import training_task
        return training_task(cfg)
    return belief_task(env, cfg, env_overrides)


def default_work_dir(env: str, seed: int) -> Path:
    return Path("runs") / f"train-{env}-s{seed}"


#: settings that may change when a run is resumed: they decide what is logged, evaluated and
#: saved, not what is learnt (``steps`` extends or shortens the run; the exploration schedule
#: follows the new total, so only the same ``steps`` reproduces an uninterrupted run exactly)
RESUMABLE_CHANGES = ("steps", "eval_every", "eval_episodes", "checkpoint_every", "save_replay",
                     "log_every", "threads")


def check_config(cfg: TrainConfig) -> TrainConfig:
    """Raise `InvalidParameterError` naming the field, value and range of a bad setting."""
    from .. import validate as V

    V.count("steps", cfg.steps)
    V.real("gamma", cfg.gamma, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    V.real("learning_rate", cfg.learning_rate, lo=0.0, lo_open=True)
    V.count("buffer_size", cfg.buffer_size)
    V.count("batch_size", cfg.batch_size)
    V.count("learning_starts", cfg.learning_starts, lo=0)
    V.count("train_freq", cfg.train_freq)
    V.integer("gradient_steps", cfg.gradient_steps, lo=-1)
    V.count("target_update_interval", cfg.target_update_interval)
    V.count("n_steps", cfg.n_steps)
    V.real("exploration_fraction", cfg.exploration_fraction, lo=0.0, hi=1.0)
    V.real("exploration_final_eps", cfg.exploration_final_eps, lo=0.0, hi=1.0)
    V.real("max_grad_norm", cfg.max_grad_norm, lo=0.0, lo_open=True)
    for name in ("head_hidden", "enc_hidden"):
        widths = getattr(cfg, name)
        if not isinstance(widths, (tuple, list)) or (name == "head_hidden" and not widths):
            raise InvalidParameterError(f"{name} must be a sequence of layer widths, got {widths!r}")
        for w in widths:
            V.count(f"{name} width", w, hi=65_536)
    V.count("latent", cfg.latent, hi=65_536)
    V.count("obs_particles", cfg.obs_particles)
    if cfg.train_particles is not None:
        V.count("train_particles", cfg.train_particles)
    if cfg.max_episode_steps is not None:
        V.count("max_episode_steps", cfg.max_episode_steps)
    V.count("eval_every", cfg.eval_every, lo=0)
    V.count("eval_episodes", cfg.eval_episodes)
    V.count("checkpoint_every", cfg.checkpoint_every, lo=0)
    V.count("log_every", cfg.log_every, lo=0)
    V.count("threads", cfg.threads)
    V.count("n_envs", cfg.n_envs, hi=4096)
    if not isinstance(cfg.save_replay, bool):
        raise InvalidParameterError(f"save_replay must be true or false, got {cfg.save_replay!r}")
    if cfg.guide is not None and not isinstance(cfg.guide, str):
        raise InvalidParameterError(f"guide must be a guide name or None, got {cfg.guide!r}")
    if isinstance(cfg.guide_prob, bool) or not isinstance(cfg.guide_prob, (int, float)) \
            or not 0.0 <= cfg.guide_prob <= 1.0:
        raise InvalidParameterError(f"guide_prob must lie in [0, 1], got {cfg.guide_prob}")
    return cfg


def config_from_json(d, where: str) -> TrainConfig:
    """The `TrainConfig` stored in a resume state (lists back to tuples), checked."""
    from ..errors import CheckpointError

    fields = TrainConfig.__dataclass_fields__
    if not isinstance(d, dict) or set(d) - set(fields):
        extra = sorted(set(d) - set(fields)) if isinstance(d, dict) else d
        raise CheckpointError(f"{where!r}: run.config is not a training config ({extra!r})")
    d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    try:
        return check_config(replace(TrainConfig(), **d))
    except InvalidParameterError as exc:
        raise CheckpointError(f"{where!r}: run.config: {exc}") from None


def train(env, steps: int | None = None, seed: int = 0, out: str | os.PathLike | None = None,
          *, config: TrainConfig | None = None, resume: bool = False,
          work_dir: str | os.PathLike | None = None, progress: bool = True,
          log: Callable[[str], None] | None = None, env_overrides: dict | None = None,
          **overrides) -> TrainResult:
    """Train the BCLF of ``env`` by DQN and export it to ``out`` (default models/<env>.pt).

    ``env``: a registered name, ``"two-particle"``, or a problem object (any
    `ReachAvoidProblem`, e.g. a user's own dataclass; the checkpoint and the default paths use
    its ``name``).  ``config`` defaults to what the problem declares (``train_config()``,
    `default_config`; so ``bc.make("antenna")`` trains with the antenna config), else
    `TrainConfig()`; keyword ``overrides`` replace
    its fields (e.g. ``eval_every=0``); ``env_overrides`` are problem parameters (as
    ``beliefcert.make(env, **env_overrides)``; eps and delta_l are recorded in the checkpoint
    and checked when it is loaded).  Progress lines go to ``log`` (default print) when
    ``progress`` is true.

    The run folder ``work_dir`` (default ``runs/train-<env>-s<seed>``, locked while a run uses
    it) keeps a resume state (`resume_state`: JSON, ``torch.save`` tensors read with
    ``weights_only=True`` and a plain ``.npz``; no pickle) every ``checkpoint_every`` steps, at
    the end, and on the first Ctrl-C (at the next step boundary; a second Ctrl-C stops at once,
    keeping the last save).  ``resume=True`` continues that run up to ``steps`` total; with
    the same ``steps`` the exported weights are bitwise identical to an uninterrupted run's.
    The run's recorded config is used; only the settings in `RESUMABLE_CHANGES` may differ
    (others raise `InvalidParameterError`).  ``resume=True`` on a folder without a resume state
    starts a fresh run (and says so); a damaged, truncated or foreign state, or the pickled
    state of an earlier version, raises `CheckpointError` naming the file.
    """
    from ..io import FolderLock, check_output_path
    from .checkpoint import default_model_dir
    from . import resume_state

    from .. import validate as V

    from ..evaluate import check_problem_object, make_problem, problem_name

    seed = V.seed(seed)
    check_problem_object(env)
    if not isinstance(env, str):
        make_problem(env, env_overrides)           # a bad override fails here, before the work
    name = problem_name(env)
    try:
        base = config or default_config(env, env_overrides)
    except InvalidParameterError:
        if not resume:
            raise
        # a resumed run uses its recorded config, and its checks (another environment, other
        # overrides) say more than this problem's; a fresh run builds the problem again in
        # _train and raises the same error there
        base = TrainConfig()
    if steps is not None:
        overrides["steps"] = V.count("steps", steps)
    bad = set(overrides) - set(TrainConfig.__dataclass_fields__)
    if bad:
        raise InvalidParameterError(f"unknown training setting(s) {sorted(bad)}; valid: "
                                    f"{', '.join(TrainConfig.__dataclass_fields__)}")
    cfg = check_config(replace(base, **overrides))
    say = (log or (lambda s: print(s, flush=True))) if progress else (lambda s: None)
    out = Path(out) if out is not None else default_model_dir() / f"{name}.pt"
    check_output_path(out, what="checkpoint", suffixes=(".pt", ".pth"))
    work = Path(work_dir) if work_dir is not None else default_work_dir(name, seed)
    if work.exists() and not work.is_dir():
        raise InvalidParameterError(f"work folder {str(work)!r} exists and is not a folder")
    with FolderLock(work):
        state = resume_state.read(work) if resume else None
        if resume and state is None:
            say(f"[train {name}] nothing to resume in {work}: starting a fresh run")
        if state is not None:
            cfg = _resumed_config(state, env, seed, env_overrides, config, overrides)
        return _train(env, seed, out, work, cfg, state, say, env_overrides)


def problem_identity(env, env_overrides=None) -> dict | None:
    """How a resume state records a problem object besides its name: its class
    (``module:qualname``) and the hash of its parameters after the overrides
    (`beliefcert.experiments.runner.parameter_hash`).  None for a registered name (recorded by
    name and overrides, as before), so a name's resume state is unchanged."""
    if isinstance(env, str):
        return None
    from ..evaluate import make_problem, problem_class
    from ..experiments.runner import parameter_hash

    prob = make_problem(env, env_overrides)
    return {"class": problem_class(prob), "parameters": parameter_hash(prob)}


def _resumed_config(state, env, seed, env_overrides, config, overrides) -> TrainConfig:
    """The config of a resumed run: the recorded one, with the allowed changes asked for."""
    from ..errors import CheckpointError
    from ..evaluate import problem_name

    where = str(state.path)
    run = state.run
    name = problem_name(env)
    if run.get("env") != name:
        raise CheckpointError(f"{where!r} holds a run of {run.get('env')!r}, not {name!r}")
    if run.get("problem") != problem_identity(env, env_overrides):
        raise CheckpointError(
            f"{where!r} holds a run of another problem named {name!r} (recorded "
            f"{run.get('problem') or 'the registered environment'}, asked "
            f"{problem_identity(env, env_overrides) or 'the registered environment'})")
    if run.get("seed") != seed:
        raise InvalidParameterError(f"{where!r} holds a run with seed {run.get('seed')!r}, not "
                                    f"{seed} (resume with --seed {run.get('seed')})")
    if json.loads(json.dumps(_plain(env_overrides or {}))) != run.get("env_overrides"):
        raise InvalidParameterError(f"{where!r} was trained with problem overrides "
                                    f"{run.get('env_overrides')!r}, not {dict(env_overrides or {})!r}")
    saved = config_from_json(run.get("config"), where)
    asked = check_config(replace(config if config is not None else saved, **overrides))
    differ = [f"{k} (recorded {getattr(saved, k)!r}, asked {getattr(asked, k)!r})"
              for k in TrainConfig.__dataclass_fields__
              if k not in RESUMABLE_CHANGES and _plain(getattr(saved, k)) != _plain(getattr(asked, k))]
    if differ:
        raise InvalidParameterError(
            f"cannot resume {where!r} with other learning settings: {'; '.join(differ)}; resume "
            f"with the recorded settings or start a fresh run in another work folder")
    return asked


def sb3_policy_kwargs(task: TrainingTask) -> dict:
    """SB3 ``policy_kwargs`` of a training run: the task's network with the fused Adam
    (`sb3.FUSED_ADAM`: the same update as the default for-loop Adam up to rounding)."""
    from .sb3 import FUSED_ADAM

    return {**task.policy_kwargs, "optimizer_kwargs": dict(FUSED_ADAM)}


def fused_adam(model) -> None:
    """Make the policy's Adam fused again after ``load_state_dict`` (which restores the saved
    param-group flags: a resume state written by an earlier version has ``fused = None``)."""
    from .sb3 import FUSED_ADAM

    for group in model.policy.optimizer.param_groups:
        group.update(FUSED_ADAM)
        group["foreach"] = None


def _train(problem, seed, out, work, cfg, state, say, env_overrides) -> TrainResult:
    import torch

    from .sb3 import BeliefDQN
    from .checkpoint import save_checkpoint
    from . import resume_state
    from ..io import atomic_write_json
    from ..evaluate import problem_name

    env = problem_name(problem)       # the name in messages, the run record and the checkpoint
    identity = problem_identity(problem, env_overrides)
    if cfg.guide is not None:
        from .guides import get_guide
        guide = get_guide(cfg.guide)
    torch.set_num_threads(max(1, int(cfg.threads)))
    task = _task(problem, cfg, env_overrides)
    record_path = work / resume_state.RECORD_FILE

    B = int(cfg.n_envs)
    train_freq, gradient_steps = vec_schedule(cfg.train_freq, cfg.gradient_steps, B)
    if B == 1:
        train_env = task.make_env()
        train_env.reset(seed=int(seed))
        guide_env = train_env
    else:
        if task.make_vec_env is None:
            raise InvalidParameterError(f"n_envs = {B}: {env!r} trains one environment "
                                        f"(batched training is for belief problems); use n_envs=1")
        from stable_baselines3.common.vec_env import VecMonitor

        guide_env = task.make_vec_env(B)          # sub-env i: child i of SeedSequence(seed)
        guide_env.seed(int(seed))
        guide_env.reset()                         # learn() resets again with the same seeds
        guide_env.seed(int(seed))
        train_env = VecMonitor(guide_env)
    train_env.action_space.seed(int(seed))
    # the same construction for a fresh and a resumed run; a resume then loads its state
    model = BeliefDQN(
        "MlpPolicy", train_env, learning_rate=cfg.learning_rate, buffer_size=cfg.buffer_size,
        learning_starts=cfg.learning_starts, batch_size=cfg.batch_size, gamma=cfg.gamma,
        train_freq=train_freq, gradient_steps=gradient_steps,
        target_update_interval=cfg.target_update_interval, n_steps=cfg.n_steps,
        exploration_fraction=cfg.exploration_fraction,
        exploration_final_eps=cfg.exploration_final_eps, max_grad_norm=cfg.max_grad_norm,
        policy_kwargs=sb3_policy_kwargs(task), seed=int(seed), device="cpu", verbose=0)
    # a logger without outputs: SB3's default creates an empty /tmp/SB3-<date> folder per
    # learn() call (it only records; the training is the same)
    from stable_baselines3.common.logger import Logger
    model.set_logger(Logger(folder=None, output_formats=[]))
    if cfg.guide is not None:            # exploratory actions: guide w.p. guide_prob
        from .guides import GuidedDiscrete, VecGuidedDiscrete
        try:                             # fail now, not deep inside SB3, if it does not fit
            guide(guide_env if B == 1 else guide_env.view(0))
        except (AttributeError, TypeError) as exc:
            raise InvalidParameterError(f"guide {cfg.guide!r} does not fit {env!r}: {exc}") from None
        space = GuidedDiscrete if B == 1 else VecGuidedDiscrete
        model.action_space = space(train_env.action_space.n, guide_env, guide,
                                   cfg.guide_prob, seed=int(seed))
    record = {"wall_time_s": 0.0, "evaluations": [], "sessions": 0}
    stats = {}
    if state is not None:
        resume_state.apply(state, model)
        fused_adam(model)           # a state saved before Adam was fused loads as unfused
        record = _record_from(state)
        stats = state.run.get("progress") or {}
        if not state.meta["replay"].get("saved", False):
            say(f"[train {env}] the resume state has no replay buffer (save_replay=False): the "
                f"continuation starts with an empty buffer and differs from an uninterrupted run")
        say(f"[train {env}] resuming from {state.path} at step {model.num_timesteps}")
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
        """Resume state at a rollout boundary (all of SB3's per-step work done)."""
        record["wall_time_s"] = wall()
        run = {"env": env, "seed": int(seed), "env_overrides": _plain(env_overrides or {}),
               "config": _plain(asdict(cfg)), "record": _plain(record),
               "progress": callback.state_dict()}
        if identity is not None:                    # a problem object (names: unchanged)
            run["problem"] = identity
        resume_state.save(work, model, run, replay=cfg.save_replay)
        atomic_write_json(record_path, _plain(record), indent=1)

    interrupts = {"n": 0}
    callback = _progress_callback(cfg, task, eval_env, seed, say, record, wall, save_state,
                                  interrupts, stats)
    remaining = cfg.steps - int(model.num_timesteps)
    if remaining > 0:
        with _sigint_to_flag(interrupts, lambda: say(
                f"[train {env}] interrupt: saving the resume state at the next step boundary "
                f"(Ctrl-C again to stop at once and keep the last save)")):
            try:
                model.learn(total_timesteps=remaining, reset_num_timesteps=state is None,
                            callback=callback)
            except _Interrupted:
                say(f"[train {env}] interrupted: resume state saved at step {model.num_timesteps} "
                    f"in {work} (continue with resume=True / --resume)")
                raise KeyboardInterrupt from None
    save_state()
    path = export(out, int(model.num_timesteps))
    say(f"[train {env}] done: {model.num_timesteps} steps, {wall():.0f} s wall -> {path}")
    return TrainResult(path=str(path), env=env, steps=int(model.num_timesteps), seed=int(seed),
                       wall_time_s=wall(), evaluations=list(record["evaluations"]))


class _Interrupted(Exception):
    """Raised by the progress callback after the interrupt save (a clean stop of learn)."""


class _sigint_to_flag:
    """While active, the first SIGINT only sets a flag (the callback saves and stops at the
    next rollout boundary); a second one raises KeyboardInterrupt at once.  Outside the main
    thread signals cannot be caught: plain KeyboardInterrupt semantics (last save kept)."""

    def __init__(self, flag: dict, announce: Callable[[], None]):
        self.flag, self.announce, self.old = flag, announce, None

    def __enter__(self):
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            def handler(signum, frame):
                self.flag["n"] += 1
                if self.flag["n"] >= 2:
                    raise KeyboardInterrupt
                self.announce()
            self.old = signal.signal(signal.SIGINT, handler)
        return self

    def __exit__(self, *exc):
        import signal

        if self.old is not None:
            signal.signal(signal.SIGINT, self.old)


def _record_from(state) -> dict:
    from ..errors import CheckpointError

    rec = state.run.get("record")
    if not isinstance(rec, dict) or not isinstance(rec.get("evaluations"), list) \
            or isinstance(rec.get("wall_time_s"), bool) \
            or not isinstance(rec.get("wall_time_s"), (int, float)) \
            or not np.isfinite(rec["wall_time_s"]) or rec["wall_time_s"] < 0 \
            or type(rec.get("sessions")) is not int:
        raise CheckpointError(f"{str(state.path)!r}: run.record is damaged")
    return rec


def _plain(obj):
    from .checkpoint import _plain as plain

    return plain(obj)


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


def _progress_callback(cfg, task, eval_env, seed, say, record, wall, save_state, interrupts,
                       stats):
    """Progress lines, greedy evaluations and the resume-state save points.

    Evaluations run inside a step (``_on_step``, every ``eval_every`` steps) with their own
    environment, re-seeded per episode, and draw from no training random stream.  Saves run
    at the start of a rollout (``_on_rollout_start``), where SB3 has finished the previous
    steps and their gradient updates: the state there is one the learn loop resumes exactly.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    class Progress(BaseCallback):
        def __init__(self):
            super().__init__()
            self.returns = deque(stats.get("returns", []), maxlen=50)
            self.lengths = deque(stats.get("lengths", []), maxlen=50)
            self.loc = deque(stats.get("loc", []), maxlen=50)
            self.t_last, self.n_last = time.perf_counter(), None
            self.next_save = None
            self.n_prev = None

        def state_dict(self) -> dict:
            return {"returns": [float(v) for v in self.returns],
                    "lengths": [int(v) for v in self.lengths],
                    "loc": [bool(v) for v in self.loc]}

        def _on_rollout_start(self) -> None:
            n = self.num_timesteps
            if interrupts["n"]:
                save_state()
                raise _Interrupted
            every = cfg.checkpoint_every
            if every:
                if self.next_save is None:
                    self.next_save = (n // every + 1) * every
                elif n >= self.next_save:
                    save_state()
                    self.next_save = (n // every + 1) * every

        def _on_step(self) -> bool:
            for info, done in zip(self.locals["infos"], self.locals["dones"]):
                if done and "episode" in info:
                    self.returns.append(info["episode"]["r"])
                    self.lengths.append(info["episode"]["l"])
                    self.loc.append(bool(info.get("localized", False)))
            n = self.num_timesteps
            # n grows by n_envs per call: act when a multiple of the period was passed
            prev = n - self.training_env.num_envs if self.n_prev is None else self.n_prev
            self.n_prev = n

            def due(every: int) -> bool:
                return bool(every) and n // every > prev // every

            if self.n_last is None:
                self.n_last = n - 1
            if due(cfg.log_every):
                now = time.perf_counter()
                fps = (n - self.n_last) / max(now - self.t_last, 1e-9)
                self.t_last, self.n_last = now, n
                stats = (f"ret {np.mean(self.returns):8.2f} len {np.mean(self.lengths):5.1f} "
                         f"loc {np.mean(self.loc):.2f}") if self.returns else "no episode yet"
                say(f"[train {task.env}] step {n:7d}/{cfg.steps} {fps:6.0f} steps/s "
                    f"eps {self.model.exploration_rate:.3f} {stats} wall {wall():.0f}s")
            if due(cfg.eval_every):
                ev = evaluate_greedy(self.model, eval_env, cfg.eval_episodes, 10_000 + int(seed))
                ev["step"] = int(n)
                ev["wall_time_s"] = round(wall(), 1)
                record["evaluations"].append(ev)
                say(f"[train {task.env}] eval @ {n}: return {ev['return']:.2f} length "
                    f"{ev['length']:.1f} localized {ev['localized']:.2f}")
            return True

    return Progress()


def _sb3_version() -> str:
    import stable_baselines3

    return stable_baselines3.__version__
