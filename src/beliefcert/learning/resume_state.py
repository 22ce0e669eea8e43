"""The resume state of a BCLF training run: exact, atomic, and never unpickled.

A training run (`train.train`) keeps in its run folder everything needed to continue it so
that a run stopped at a save point and resumed ends *bitwise identical* to an uninterrupted
run with the same seed and steps.  Three files, none of them a pickle:

``state.json``
    strict JSON: the format tag and version, the run (environment, seed, problem overrides,
    the `TrainConfig`, the record of evaluations and wall time, the progress statistics),
    SB3's counters (``num_timesteps``, ``_n_updates``, ``_n_calls``, ``_episode_num``, the
    exploration rate and schedule progress, ``ep_info_buffer``), the replay buffer's position,
    every random stream's state (Python ``random``, the numpy global generator that SB3 uses
    for epsilon-greedy and replay sampling, the action space's and the guide's generators,
    the environment's ``np_random``), the environment's episode state (``k``, ``fine``,
    ``R``; the two-particle system's true index), the ``Monitor`` episode statistics and the
    ``DummyVecEnv`` reset seeds; and the name, size and SHA-256 of the two files below.
``tensors-<step>-<tag>.pt``
    ``torch.save`` of plain state dicts: the policy (``q_net`` and ``q_net_target``), the
    Adam optimizer and the torch RNG state; read only with ``torch.load(weights_only=True)``.
``arrays-<step>-<tag>.npz``
    plain numpy arrays, read only with ``np.load(allow_pickle=False)``: the filled part of
    the replay buffer (observations, next_observations, actions, rewards, dones, timeouts),
    SB3's ``_last_obs`` / ``_last_episode_starts``, the numpy MT19937 key, the environment's
    true state and belief particles.

The data files are written first, each atomically (temporary file, fsync, rename), under a
fresh name; ``state.json`` is then replaced atomically, and only after that are the older data
files removed.  A process killed at any instant (SIGKILL included) therefore leaves the
previous complete state: ``state.json`` always names two complete files whose hashes it
holds.

Reading validates everything before it is used: the JSON's types and ranges, the file names
(plain names inside the run folder), sizes and hashes, the tensors' keys, shapes and
finiteness against the freshly built model, the replay arrays' dtypes, shapes, finiteness and
action range.  Any defect raises `CheckpointError` naming the file.  Nothing here calls
``DQN.load``, ``load_replay_buffer``, ``pickle`` or ``cloudpickle``; the model is rebuilt from
the recorded config (as a fresh run builds it) and the state is loaded into it.
"""
from __future__ import annotations

import hashlib
import math
import os
import random
import re
import secrets
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import CheckpointError
from ..io import atomic_path, atomic_write_json

FORMAT = "beliefcert-train-state"
FORMAT_VERSION = 1
STATE_FILE = "state.json"
RECORD_FILE = "record.json"
#: the files of the SB3-pickle resume state of earlier versions: never loaded
LEGACY_FILES = ("dqn.zip", "replay.pkl")
#: state.json is small (counters, RNG states, episode statistics); a larger file is foreign
MAX_STATE_BYTES = 64 * 2**20
_DATA_NAME = re.compile(r"^(tensors|arrays)-[0-9]{10}-[0-9a-f]{8}\.(pt|npz)$")
_REPLAY_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


@dataclass
class ResumeState:
    """A resume state read from a run folder (validated for structure, not yet applied)."""

    folder: Path
    meta: dict                     #: state.json
    tensors: dict                  #: the tensors file
    arrays: dict                   #: the arrays file
    tensors_path: Path
    arrays_path: Path

    @property
    def path(self) -> Path:
        return self.folder / STATE_FILE

    @property
    def step(self) -> int:
        return int(self.meta["sb3"]["num_timesteps"])

    @property
    def run(self) -> dict:
        return self.meta["run"]


# --------------------------------------------------------------------------- writing
def save(folder, model, run: dict, *, replay: bool = True) -> Path:
    """Write the resume state of ``model`` (an SB3 DQN at a rollout boundary) into ``folder``.

    ``run`` is plain JSON data of the caller (environment, seed, config, record, ...).
    Returns the path of ``state.json``.
    """
    import torch

    import beliefcert

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    meta, arrays, tensors = capture(model, replay=replay)
    tag = f"{int(model.num_timesteps):010d}-{secrets.token_hex(4)}"
    t_name, a_name = f"tensors-{tag}.pt", f"arrays-{tag}.npz"

    with atomic_path(folder / t_name) as tmp:
        with open(tmp, "wb") as fh:
            torch.save(tensors, fh)
            fh.flush()
            os.fsync(fh.fileno())
    with atomic_path(folder / a_name) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
    meta.update({
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "library_version": str(beliefcert.__version__), "torch_version": str(torch.__version__),
        "numpy_version": np.__version__, "sb3_version": _sb3_version(),
        "files": {"tensors": _file_entry(folder / t_name), "arrays": _file_entry(folder / a_name)},
        "run": run,
    })
    path = atomic_write_json(folder / STATE_FILE, meta, indent=1)
    _fsync_dir(folder)
    keep = {t_name, a_name}
    for p in list(folder.glob("tensors-*.pt")) + list(folder.glob("arrays-*.npz")) \
            + list(folder.glob(".tensors-*.tmp.pt")) + list(folder.glob(".arrays-*.tmp.npz")) \
            + list(folder.glob(f".{STATE_FILE}.*.tmp.json")):
        if p.name not in keep:
            try:
                p.unlink()
            except OSError:
                pass
    return path


def capture(model, *, replay: bool = True) -> tuple[dict, dict, dict]:
    """(JSON part, arrays, tensors) of the training state of an SB3 DQN and its environment."""
    import torch

    venv, monitor, env = _envs(model)
    tensors = {
        "policy": {k: v.detach().cpu().clone() for k, v in model.policy.state_dict().items()},
        "optimizer": model.policy.optimizer.state_dict(),
        "torch_rng": torch.get_rng_state(),
    }
    arrays: dict[str, np.ndarray] = {}
    meta: dict = {}

    arrays["sb3.last_obs"] = np.asarray(model._last_obs)
    arrays["sb3.last_episode_starts"] = np.asarray(model._last_episode_starts, dtype=bool)
    if model._last_original_obs is not None:
        arrays["sb3.last_original_obs"] = np.asarray(model._last_original_obs)
    meta["sb3"] = {
        "num_timesteps": int(model.num_timesteps), "episode_num": int(model._episode_num),
        "n_updates": int(model._n_updates), "n_calls": int(model._n_calls),
        "exploration_rate": float(model.exploration_rate),
        "progress_remaining": float(model._current_progress_remaining),
        "ep_info_buffer": [_plain_dict(d) for d in (model.ep_info_buffer or [])],
        "ep_success_buffer": [bool(v) for v in (model.ep_success_buffer or [])],
        "has_last_original_obs": model._last_original_obs is not None,
    }

    np_state = np.random.get_state(legacy=False)
    arrays["rng.numpy_key"] = np.asarray(np_state["state"]["key"], dtype=np.uint32)
    py = random.getstate()
    meta["rng"] = {
        "numpy": {"pos": int(np_state["state"]["pos"]), "has_gauss": int(np_state["has_gauss"]),
                  "gauss": float(np_state["gauss"])},
        "python": [int(py[0]), [int(v) for v in py[1]], py[2]],
        "action_space": _gen_state(model.action_space.np_random),
        "env_action_space": (None if env.action_space is model.action_space
                             else _gen_state(env.action_space.np_random)),
        "guide": (model.action_space.state_dict()
                  if hasattr(model.action_space, "state_dict") else None),
    }

    rb = model.replay_buffer
    count = rb.buffer_size if (rb.full or rb.optimize_memory_usage) else rb.pos
    meta["replay"] = {
        "saved": bool(replay), "class": type(rb).__name__, "buffer_size": int(rb.buffer_size),
        "n_envs": int(rb.n_envs), "pos": int(rb.pos), "full": bool(rb.full), "count": int(count),
        "n_steps": int(getattr(rb, "n_steps", 1)),
        "optimize_memory_usage": bool(rb.optimize_memory_usage),
    }
    if replay:
        for f in _replay_fields(rb):
            arrays[f"replay.{f}"] = np.ascontiguousarray(getattr(rb, f)[:count])

    meta["env"] = _env_capture(env, arrays)
    if _is_vec_monitor(monitor):
        meta["monitor"] = {
            "kind": "vec", "episode_returns": [float(r) for r in monitor.episode_returns],
            "episode_lengths": [int(n) for n in monitor.episode_lengths],
            "episode_count": int(monitor.episode_count),
            "elapsed": float(time.time() - monitor.t_start)}
    else:
        meta["monitor"] = {
            "rewards": [float(r) for r in monitor.rewards], "needs_reset": bool(monitor.needs_reset),
            "episode_returns": [float(r) for r in monitor.episode_returns],
            "episode_lengths": [int(n) for n in monitor.episode_lengths],
            "episode_times": [float(t) for t in monitor.episode_times],
            "total_steps": int(monitor.total_steps), "elapsed": float(time.time() - monitor.t_start),
        }
    if any(o for o in venv._options):
        raise CheckpointError("cannot save a resume state: the environment has pending reset options")
    meta["vec_env"] = {"seeds": [None if s is None else int(s) for s in venv._seeds]}
    return meta, arrays, tensors


# --------------------------------------------------------------------------- reading
def read(folder) -> ResumeState | None:
    """Read and check the resume state in ``folder``; None if there is none.

    Raises `CheckpointError` naming the file for a damaged, truncated, foreign or
    inconsistent state, and for a folder that holds only the pickled state of an earlier
    version (never loaded: unpickling can run arbitrary code).
    """
    import torch

    folder = Path(folder)
    sp = folder / STATE_FILE
    if not sp.exists():
        legacy = [n for n in LEGACY_FILES if (folder / n).exists()]
        if legacy:
            raise CheckpointError(
                f"{str(folder / legacy[0])!r} is a resume state of an earlier beliefcert version "
                f"(stable-baselines3 pickles, which can run code when loaded); it is never "
                f"loaded. Start a fresh run: delete {', '.join(legacy)} or use another work folder")
        return None
    if not sp.is_file():
        raise CheckpointError(f"{str(sp)!r} is not a file")
    meta = _read_json(sp)
    version = meta.get("format_version")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{str(sp)!r} is not a beliefcert training state "
                              f"(missing format tag {FORMAT!r})")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{str(sp)!r} has training-state format version {version!r}; "
                              f"this library reads version {FORMAT_VERSION}")
    for key in ("files", "run", "sb3", "rng", "replay", "env", "monitor", "vec_env"):
        if not isinstance(meta.get(key), dict):
            raise CheckpointError(f"{str(sp)!r} is damaged: entry {key!r} is missing or not an object")
    paths = {}
    for kind, suffix in (("tensors", ".pt"), ("arrays", ".npz")):
        entry = meta["files"].get(kind)
        if not isinstance(entry, dict) or not isinstance(entry.get("name"), str):
            raise CheckpointError(f"{str(sp)!r} is damaged: files.{kind} is missing")
        name = entry["name"]
        if not _DATA_NAME.match(name) or not name.startswith(kind) or not name.endswith(suffix):
            raise CheckpointError(f"{str(sp)!r} names a foreign {kind} file {name!r}")
        p = folder / name
        if not p.is_file():
            raise CheckpointError(f"{str(p)!r} (named by {str(sp)!r}) is missing")
        size, digest = entry.get("bytes"), entry.get("sha256")
        if p.stat().st_size != size or _sha256(p) != digest:
            raise CheckpointError(f"{str(p)!r} does not match {str(sp)!r} (size or SHA-256 "
                                  f"differs): it is damaged, truncated or from another state")
        paths[kind] = p

    tp = paths["tensors"]
    try:
        tensors = torch.load(tp, map_location="cpu", weights_only=True)
    except Exception as exc:   # corrupt zip, a pickle weights_only refuses, ...
        raise CheckpointError(f"{str(tp)!r} is not a readable tensors file ({_why(exc)})") from exc
    if not isinstance(tensors, dict) or not isinstance(tensors.get("policy"), dict) \
            or not isinstance(tensors.get("optimizer"), dict) \
            or not isinstance(tensors.get("torch_rng"), torch.Tensor):
        raise CheckpointError(f"{str(tp)!r} lacks its 'policy', 'optimizer' or 'torch_rng' entry")

    ap = paths["arrays"]
    try:
        with np.load(ap, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:   # not a zip, an object array (pickle) refused, truncated, ...
        raise CheckpointError(f"{str(ap)!r} is not a readable arrays file ({_why(exc)})") from exc
    return ResumeState(folder=folder, meta=meta, tensors=tensors, arrays=arrays,
                       tensors_path=tp, arrays_path=ap)


def apply(state: ResumeState, model) -> None:
    """Load ``state`` into a freshly built DQN (same config) and its environment.

    Every value is checked against the model before it is used; a defect raises
    `CheckpointError` naming the file that holds it.
    """
    import torch

    sp, tp, ap = str(state.path), str(state.tensors_path), str(state.arrays_path)
    meta, T, A = state.meta, state.tensors, state.arrays
    venv, monitor, env = _envs(model)

    def arr(key, dtype, shape):
        if key not in A:
            raise CheckpointError(f"{ap!r} lacks the array {key!r}")
        a = A[key]
        if a.dtype != np.dtype(dtype) or tuple(a.shape) != tuple(shape):
            raise CheckpointError(f"{ap!r}: array {key!r} has dtype {a.dtype} shape "
                                  f"{tuple(a.shape)}, expected {np.dtype(dtype)} {tuple(shape)}")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise CheckpointError(f"{ap!r}: array {key!r} holds non-finite values")
        return a

    # ---- policy weights and optimizer
    _load_module_state(model.policy, T["policy"], tp, "policy")
    _check_optimizer(T["optimizer"], model.policy.optimizer, tp)
    try:
        model.policy.optimizer.load_state_dict(T["optimizer"])
    except Exception as exc:
        raise CheckpointError(f"{tp!r}: the optimizer state does not fit ({_why(exc)})") from exc
    try:
        torch.set_rng_state(T["torch_rng"])
    except Exception as exc:
        raise CheckpointError(f"{tp!r}: 'torch_rng' is not a torch RNG state ({_why(exc)})") from exc

    # ---- SB3 counters and last observation
    s = meta["sb3"]
    n_envs = int(model.n_envs)
    obs_shape = (n_envs, *model.observation_space.shape)
    model.num_timesteps = _int(s, "num_timesteps", sp, "sb3")
    model._episode_num = _int(s, "episode_num", sp, "sb3")
    model._n_updates = _int(s, "n_updates", sp, "sb3")
    model._n_calls = _int(s, "n_calls", sp, "sb3")
    model.exploration_rate = _real(s, "exploration_rate", sp, "sb3", 0.0, 1.0)
    model._current_progress_remaining = _real(s, "progress_remaining", sp, "sb3", -1.0, 1.0)
    model._last_obs = arr("sb3.last_obs", model.observation_space.dtype, obs_shape).copy()
    model._last_episode_starts = arr("sb3.last_episode_starts", bool, (n_envs,)).copy()
    model._last_original_obs = (arr("sb3.last_original_obs", model.observation_space.dtype,
                                    obs_shape).copy() if s.get("has_last_original_obs") else None)
    infos = s.get("ep_info_buffer")
    if not isinstance(infos, list) or not all(isinstance(d, dict) and _finite_values(d)
                                               for d in infos):
        raise CheckpointError(f"{sp!r}: sb3.ep_info_buffer must be a list of episode records")
    model.ep_info_buffer = deque(infos, maxlen=model._stats_window_size)
    succ = s.get("ep_success_buffer", [])
    if not isinstance(succ, list):
        raise CheckpointError(f"{sp!r}: sb3.ep_success_buffer must be a list")
    model.ep_success_buffer = deque(succ, maxlen=model._stats_window_size)

    # ---- random streams
    r = meta["rng"]
    npr = r.get("numpy")
    if not isinstance(npr, dict):
        raise CheckpointError(f"{sp!r}: rng.numpy is missing")
    key = arr("rng.numpy_key", np.uint32, (624,))
    try:
        np.random.set_state({"bit_generator": "MT19937",
                             "state": {"key": key, "pos": _int(npr, "pos", sp, "rng.numpy", hi=624)},
                             "has_gauss": _int(npr, "has_gauss", sp, "rng.numpy", hi=1),
                             "gauss": _real(npr, "gauss", sp, "rng.numpy")})
    except CheckpointError:
        raise
    except Exception as exc:
        raise CheckpointError(f"{sp!r}: rng.numpy is not an MT19937 state ({_why(exc)})") from exc
    py = r.get("python")
    try:
        if not (py[2] is None or isinstance(py[2], float)):
            raise TypeError("gauss_next must be null or a number")
        random.setstate((int(py[0]), tuple(int(v) for v in py[1]), py[2]))
    except Exception as exc:
        raise CheckpointError(f"{sp!r}: rng.python is not a Python random state ({_why(exc)})") from exc
    _set_gen(model.action_space.np_random, r.get("action_space"), sp, "rng.action_space")
    if env.action_space is not model.action_space:
        if r.get("env_action_space") is not None:
            _set_gen(env.action_space.np_random, r["env_action_space"], sp, "rng.env_action_space")
    if hasattr(model.action_space, "load_state_dict"):
        if not isinstance(r.get("guide"), dict):
            raise CheckpointError(f"{sp!r}: rng.guide is missing (the run uses a guide)")
        try:
            model.action_space.load_state_dict(r["guide"])
        except Exception as exc:
            raise CheckpointError(f"{sp!r}: rng.guide is not a guide state ({_why(exc)})") from exc

    # ---- replay buffer
    rp, rb = meta["replay"], model.replay_buffer
    if rp.get("class") != type(rb).__name__ or rp.get("buffer_size") != rb.buffer_size \
            or rp.get("n_envs") != rb.n_envs or rp.get("n_steps", 1) != getattr(rb, "n_steps", 1):
        raise CheckpointError(
            f"{sp!r}: the replay buffer ({rp.get('class')}, size {rp.get('buffer_size')}, n_steps "
            f"{rp.get('n_steps')}) does not fit the configured one ({type(rb).__name__}, size "
            f"{rb.buffer_size}, n_steps {getattr(rb, 'n_steps', 1)})")
    if rp.get("saved", False):
        pos = _int(rp, "pos", sp, "replay", hi=rb.buffer_size - 1)
        full = rp.get("full")
        if not isinstance(full, bool):
            raise CheckpointError(f"{sp!r}: replay.full must be true or false")
        count = rb.buffer_size if (full or rb.optimize_memory_usage) else pos
        if rp.get("count") != count:
            raise CheckpointError(f"{sp!r}: replay.count {rp.get('count')!r} does not match "
                                  f"pos {pos} / full {full}")
        for f in _replay_fields(rb):
            target = getattr(rb, f)
            a = arr(f"replay.{f}", target.dtype, (count, *target.shape[1:]))
            if f == "actions" and count and (a.min() < 0 or a.max() >= model.action_space.n):
                raise CheckpointError(f"{ap!r}: replay.actions outside [0, {model.action_space.n})")
            if f in ("dones", "timeouts") and count and not np.isin(a, (0.0, 1.0)).all():
                raise CheckpointError(f"{ap!r}: replay.{f} must hold only 0 and 1")
            target[:count] = a
        rb.pos, rb.full = pos, full

    # ---- environment, Monitor, VecEnv
    _env_apply(env, meta["env"], arr, sp)
    m = meta["monitor"]
    if _is_vec_monitor(monitor):
        _vec_monitor_apply(monitor, m, sp)
    else:
        _monitor_apply(monitor, m, sp)
    seeds = meta["vec_env"].get("seeds")
    if not isinstance(seeds, list) or len(seeds) != venv.num_envs or not all(
            v is None or (type(v) is int and v >= 0) for v in seeds):
        raise CheckpointError(f"{sp!r}: vec_env.seeds must be {venv.num_envs} seeds or nulls")
    venv._seeds = list(seeds)
    venv._options = [{} for _ in range(venv.num_envs)]
    if _is_vec_monitor(monitor):
        env.buf_obs[:] = model._last_obs
    else:
        venv._save_obs(0, model._last_obs[0])


def _is_vec_monitor(monitor) -> bool:
    from stable_baselines3.common.vec_env import VecMonitor

    return isinstance(monitor, VecMonitor)


def _vec_monitor_apply(monitor, m: dict, sp: str) -> None:
    B = monitor.num_envs
    try:
        returns = [float(v) for v in m["episode_returns"]]
        lengths = [int(v) for v in m["episode_lengths"]]
        count = m["episode_count"]
        elapsed = float(m.get("elapsed", 0.0))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{sp!r}: the monitor entry is damaged ({_why(exc)})") from exc
    if m.get("kind") != "vec" or len(returns) != B or len(lengths) != B \
            or not all(map(math.isfinite, returns)) or min(lengths) < 0 \
            or type(count) is not int or count < 0:
        raise CheckpointError(f"{sp!r}: the monitor entry is damaged (not {B} episode records)")
    monitor.episode_returns = np.asarray(returns, dtype=np.float32)
    monitor.episode_lengths = np.asarray(lengths, dtype=np.int32)
    monitor.episode_count = count
    monitor.t_start = time.time() - (elapsed if math.isfinite(elapsed) else 0.0)


def _monitor_apply(monitor, m: dict, sp: str) -> None:
    try:
        rewards = [float(v) for v in m["rewards"]]
        monitor.episode_returns = [float(v) for v in m["episode_returns"]]
        monitor.episode_lengths = [int(v) for v in m["episode_lengths"]]
        monitor.episode_times = [float(v) for v in m["episode_times"]]
        needs_reset, total = m["needs_reset"], int(m["total_steps"])
        elapsed = float(m.get("elapsed", 0.0))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{sp!r}: the monitor entry is damaged ({_why(exc)})") from exc
    if not isinstance(needs_reset, bool) or total < 0 or not all(map(math.isfinite, rewards)):
        raise CheckpointError(f"{sp!r}: the monitor entry is damaged")
    monitor.rewards, monitor.needs_reset, monitor.total_steps = rewards, needs_reset, total
    monitor.t_start = time.time() - (elapsed if math.isfinite(elapsed) else 0.0)


# --------------------------------------------------------------------------- environments
def _env_capture(env, arrays: dict) -> dict:
    from .belief_env import BeliefEnv
    from .two_particle import TwoParticleEnv
    from .vec_env import BatchedBeliefEnv

    if isinstance(env, BatchedBeliefEnv):
        if not env.started or any(r is None for r in env.rngs):
            raise CheckpointError("cannot save a resume state before the environment is reset")
        arrays["env.x"] = np.array(env.x, dtype=float)
        arrays["env.particles"] = np.array(env.X, dtype=float)
        return {"kind": "batched-belief", "n_envs": int(env.num_envs),
                "rngs": [_gen_state(r) for r in env.rngs],
                "k": [int(v) for v in env.k], "fine": [int(v) for v in env.fine],
                "R": [float(v) if math.isfinite(v) else None for v in env.R],
                "n_updates": [int(v) for v in env.n_updates],
                "n_recoveries": [int(v) for v in env.n_recoveries]}
    rng = _gen_state(env.np_random)
    if isinstance(env, BeliefEnv):
        if env.belief is None:
            raise CheckpointError("cannot save a resume state before the environment is reset")
        arrays["env.x"] = np.asarray(env.x, dtype=float)
        arrays["env.particles"] = np.asarray(env.belief.X, dtype=float)
        return {"kind": "belief", "rng": rng, "k": int(env.k), "fine": int(env.fine),
                "R": float(env.R) if math.isfinite(env.R) else None,
                "n_updates": int(env.belief.n_updates), "n_recoveries": int(env.belief.n_recoveries)}
    if isinstance(env, TwoParticleEnv):
        arrays["env.X"] = np.asarray(env.X, dtype=float)
        return {"kind": "two-particle", "rng": rng, "k": int(env.k), "true_idx": int(env.true_idx)}
    raise CheckpointError(f"cannot save the state of a {type(env).__name__} environment")


def _env_apply(env, e: dict, arr, sp: str) -> None:
    from ..belief import ParticleBelief
    from .belief_env import BeliefEnv
    from .two_particle import TwoParticleEnv

    from .vec_env import BatchedBeliefEnv

    kind = e.get("kind")
    want = "belief" if isinstance(env, BeliefEnv) else \
        "two-particle" if isinstance(env, TwoParticleEnv) else \
        "batched-belief" if isinstance(env, BatchedBeliefEnv) else None
    if kind != want:
        raise CheckpointError(f"{sp!r}: env.kind {kind!r} does not fit the {type(env).__name__} "
                              f"being trained")
    if kind == "batched-belief":
        _batched_apply(env, e, arr, sp)
        return
    _set_gen(env.np_random, e.get("rng"), sp, "env.rng")
    if kind == "belief":
        p = env.problem
        k = _int(e, "k", sp, "env", hi=env.max_steps)
        fine = _int(e, "fine", sp, "env")
        if fine != k * env.k_step:
            raise CheckpointError(f"{sp!r}: env.fine = {fine} does not match k = {k} decisions "
                                  f"of {env.k_step} steps")
        x = arr("env.x", float, (p.n,))
        X = arr("env.particles", float, (env.n_particles, p.n))
        try:
            belief = ParticleBelief(p, X, env.np_random, track_history=False)
        except Exception as exc:
            raise CheckpointError(f"{sp!r}: the belief particles are invalid ({_why(exc)})") from exc
        belief.n_updates = _int(e, "n_updates", sp, "env")
        belief.n_recoveries = _int(e, "n_recoveries", sp, "env")
        env.x, env.belief, env.k, env.fine = x.copy(), belief, k, fine
        R = e.get("R")
        env.R = math.inf if R is None else _real(e, "R", sp, "env")
    else:
        env.X = arr("env.X", float, (2,)).copy()
        env.true_idx = _int(e, "true_idx", sp, "env", hi=1)
        env.k = _int(e, "k", sp, "env", hi=env.spec.max_steps)


def _batched_apply(env, e: dict, arr, sp: str) -> None:
    from gymnasium.utils import seeding

    B, N, p = env.num_envs, env.n_particles, env.problem
    if e.get("n_envs") != B:
        raise CheckpointError(f"{sp!r}: env.n_envs {e.get('n_envs')!r} does not fit the {B} "
                              f"environments being trained")
    lists = {}
    for key in ("rngs", "k", "fine", "R", "n_updates", "n_recoveries"):
        v = e.get(key)
        if not isinstance(v, list) or len(v) != B:
            raise CheckpointError(f"{sp!r}: env.{key} must be a list of {B} entries")
        lists[key] = v
    k = [_int({"k": v}, "k", sp, "env", hi=env.max_steps) for v in lists["k"]]
    fine = [_int({"fine": v}, "fine", sp, "env") for v in lists["fine"]]
    if any(f != kk * env.k_step for f, kk in zip(fine, k)):
        raise CheckpointError(f"{sp!r}: env.fine {fine} does not match k = {k} decisions of "
                              f"{env.k_step} steps")
    R = [math.inf if v is None else _real({"R": v}, "R", sp, "env") for v in lists["R"]]
    nu = [_int({"n_updates": v}, "n_updates", sp, "env") for v in lists["n_updates"]]
    nr = [_int({"n_recoveries": v}, "n_recoveries", sp, "env") for v in lists["n_recoveries"]]
    x = arr("env.x", float, (B, p.n))
    X = arr("env.particles", float, (B, N, p.n))
    rngs = []
    for i, st in enumerate(lists["rngs"]):
        g, _ = seeding.np_random(0)
        _set_gen(g, st, sp, f"env.rngs[{i}]")
        rngs.append(g)
    env.rngs = rngs
    env.x[:] = x
    env.X[:] = X
    env.k[:], env.fine[:], env.R[:] = k, fine, R
    env.n_updates[:], env.n_recoveries[:] = nu, nr
    env.started = True


def _envs(model):
    """(the VecEnv, its monitor, the environment) of an SB3 model: DummyVecEnv, Monitor and
    the BeliefEnv / TwoParticleEnv of one environment, or VecMonitor, VecMonitor and the
    `BatchedBeliefEnv` of a batched run."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    from .vec_env import BatchedBeliefEnv

    venv = model.env
    if isinstance(venv, VecMonitor) and isinstance(venv.venv, BatchedBeliefEnv):
        return venv.venv, venv, venv.venv
    if not isinstance(venv, DummyVecEnv) or venv.num_envs != 1 or not isinstance(venv.envs[0], Monitor):
        raise CheckpointError("the resume state supports one environment in Monitor + "
                              "DummyVecEnv or a BatchedBeliefEnv in VecMonitor")
    return venv, venv.envs[0], venv.envs[0].env


# --------------------------------------------------------------------------- helpers
def _replay_fields(rb) -> list[str]:
    return [f for f in _REPLAY_FIELDS if not (f == "next_observations" and rb.optimize_memory_usage)]


def _load_module_state(module, state: dict, where: str, what: str) -> None:
    import torch

    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    extra = sorted(set(state) - set(own))
    if missing or extra:
        raise CheckpointError(f"{where!r}: the {what} weights do not fit the configured network "
                              f"(missing {missing[:4]}, unexpected {extra[:4]})")
    for k, v in state.items():
        if not isinstance(v, torch.Tensor) or tuple(v.shape) != tuple(own[k].shape) \
                or v.dtype != own[k].dtype:
            got = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
            raise CheckpointError(f"{where!r}: {what} tensor {k!r} is {got}, the configured "
                                  f"network has {tuple(own[k].shape)} {own[k].dtype}")
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise CheckpointError(f"{where!r}: {what} tensor {k!r} holds non-finite values")
    module.load_state_dict(state, strict=True)


def _check_optimizer(opt_state: dict, optimizer, where: str) -> None:
    import torch

    params = [p for g in optimizer.param_groups for p in g["params"]]
    st, groups = opt_state.get("state"), opt_state.get("param_groups")
    if not isinstance(st, dict) or not isinstance(groups, list):
        raise CheckpointError(f"{where!r}: the optimizer state lacks 'state' or 'param_groups'")
    n = sum(len(g.get("params", [])) for g in groups if isinstance(g, dict))
    if n != len(params):
        raise CheckpointError(f"{where!r}: the optimizer state covers {n} parameters, the "
                              f"network has {len(params)}")
    for idx, entry in st.items():
        if not isinstance(idx, int) or not 0 <= idx < len(params) or not isinstance(entry, dict):
            raise CheckpointError(f"{where!r}: the optimizer state has a foreign entry {idx!r}")
        for name, v in entry.items():
            if isinstance(v, torch.Tensor):
                if v.dim() > 0 and tuple(v.shape) != tuple(params[idx].shape):
                    raise CheckpointError(f"{where!r}: optimizer {name} of parameter {idx} has "
                                          f"shape {tuple(v.shape)}, expected {tuple(params[idx].shape)}")
                if v.is_floating_point() and not torch.isfinite(v).all():
                    raise CheckpointError(f"{where!r}: optimizer {name} of parameter {idx} "
                                          f"holds non-finite values")


def _gen_state(gen) -> dict:
    s = gen.bit_generator.state
    return {"bit_generator": str(s["bit_generator"]),
            "state": {k: int(v) for k, v in s["state"].items()},
            "has_uint32": int(s["has_uint32"]), "uinteger": int(s["uinteger"])}


def _set_gen(gen, s, sp: str, field: str) -> None:
    name = type(gen.bit_generator).__name__
    if not isinstance(s, dict) or s.get("bit_generator") != name \
            or not isinstance(s.get("state"), dict) \
            or not all(type(v) is int for v in s["state"].values()):
        raise CheckpointError(f"{sp!r}: {field} is not a {name} generator state")
    try:
        gen.bit_generator.state = s
    except Exception as exc:
        raise CheckpointError(f"{sp!r}: {field} is not a {name} generator state ({_why(exc)})") from exc


def _int(d: dict, key: str, sp: str, where: str, lo: int = 0, hi: int | None = None) -> int:
    v = d.get(key)
    if type(v) is not int or v < lo or (hi is not None and v > hi):
        rng = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"
        raise CheckpointError(f"{sp!r}: {where}.{key} must be {rng}, got {v!r}")
    return v


def _real(d: dict, key: str, sp: str, where: str, lo: float | None = None,
          hi: float | None = None) -> float:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
            or (lo is not None and v < lo) or (hi is not None and v > hi):
        raise CheckpointError(f"{sp!r}: {where}.{key} must be a finite number"
                              + (f" in [{lo}, {hi}]" if lo is not None else "") + f", got {v!r}")
    return float(v)


def _finite_values(d: dict) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
               for v in d.values())


def _plain_dict(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, (np.integer, int)) and not isinstance(v, bool):
            out[str(k)] = int(v)
        elif isinstance(v, (np.floating, float)):
            out[str(k)] = float(v)
    return out


def _read_json(path: Path) -> dict:
    import json

    try:
        size = path.stat().st_size
        if size > MAX_STATE_BYTES:
            raise CheckpointError(f"{str(path)!r} is {size} bytes, larger than any training "
                                  f"state ({MAX_STATE_BYTES}): a foreign file")
        obj = json.loads(path.read_bytes().decode("utf-8"))
    except CheckpointError:
        raise
    except Exception as exc:   # truncated, empty, binary, not UTF-8, ...
        raise CheckpointError(f"{str(path)!r} is not a readable training state ({_why(exc)})") from exc
    if not isinstance(obj, dict):
        raise CheckpointError(f"{str(path)!r} is not a beliefcert training state (not a JSON object)")
    return obj


def _file_entry(path: Path) -> dict:
    return {"name": path.name, "bytes": path.stat().st_size, "sha256": _sha256(path)}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _why(exc: BaseException) -> str:
    """The loader's error in one line (`checkpoint._loader_error`: not torch's advice to
    load with ``weights_only=False``)."""
    from .checkpoint import _loader_error

    return f"{type(exc).__name__}: {_loader_error(exc) if str(exc).strip() else 'no details'}"


def _sb3_version() -> str:
    import stable_baselines3

    return stable_baselines3.__version__
