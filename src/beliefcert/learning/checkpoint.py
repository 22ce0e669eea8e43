"""Versioned, safely loadable BCLF checkpoints.

A checkpoint is one ``torch.save`` file holding only tensors and plain Python types, read with
``torch.load(..., weights_only=True)`` (no arbitrary pickle is ever executed)::

    {"format": "beliefcert-bclf", "format_version": 1,
     "state_dict": {name: tensor, ...},          # our Q-network module (network.py)
     "meta": {"env": str, "arch": {...}, "actions": [[...], ...], "bounds": [[lo, hi], ...],
              "obs_particles": int, "train_particles": int, "gamma": float,
              "library_version": str, "torch_version": str,
              "training": {"steps": int, "seed": int, "wall_time_s": float, ...}}}

`load_checkpoint` raises `CheckpointError` with a clear message for a missing, unreadable,
corrupt or foreign file, an unknown format version, weights that do not fit the declared
architecture, and (given a problem) an environment, action set, state dimension or
normalisation that does not match.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import CheckpointError

FORMAT = "beliefcert-bclf"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class BCLFCheckpoint:
    """A loaded checkpoint: the Q-network (eval mode, float32) and its metadata."""

    net: object                   #: torch.nn.Module (SetQNet or MLPQNet)
    env: str                      #: environment the BCLF was trained on
    arch: dict
    actions: np.ndarray           #: (K, m) discrete inputs, in output order
    bounds: np.ndarray            #: (n, 2) normalisation box
    gamma: float
    obs_particles: int            #: particle subset size used in training
    meta: dict = field(repr=False)
    path: str = ""

    @property
    def training(self) -> dict:
        return dict(self.meta.get("training", {}))


def default_model_dir() -> Path:
    """The shipped ``models/`` folder at the repository root (the package is installed
    editable, so ``beliefcert/__file__`` lives in ``<repo>/src/beliefcert``)."""
    import beliefcert

    return Path(beliefcert.__file__).resolve().parents[2] / "models"


def default_model_path(problem) -> Path:
    """``models/<stem>.pt`` with ``stem = problem.bclf_model`` if the problem names the BCLF it
    shares with another environment (e.g. a second task on the same dynamics), else its name."""
    stem = getattr(problem, "bclf_model", None) or problem.name
    return default_model_dir() / f"{stem}.pt"


def save_checkpoint(path, net, *, env: str, arch: dict, actions, bounds, gamma: float,
                    obs_particles: int, train_particles: int | None = None,
                    training: dict | None = None, extra: dict | None = None) -> Path:
    """Write a checkpoint atomically (temporary file, then rename)."""
    import torch

    import beliefcert

    meta = {
        "env": str(env), "arch": _plain(arch),
        "actions": np.asarray(actions, dtype=float).tolist(),
        "bounds": np.asarray(bounds, dtype=float).tolist(),
        "gamma": float(gamma), "obs_particles": int(obs_particles),
        "train_particles": None if train_particles is None else int(train_particles),
        "library_version": str(beliefcert.__version__), "torch_version": str(torch.__version__),
        "training": _plain(training or {}),
    }
    if extra:
        meta.update(_plain(extra))
    state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
    obj = {"format": FORMAT, "format_version": FORMAT_VERSION, "state_dict": state, "meta": meta}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path, problem=None) -> BCLFCheckpoint:
    """Load and validate a checkpoint; with ``problem``, also check that it fits it."""
    import torch

    from .network import build_qnet

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"BCLF checkpoint {str(path)!r} does not exist"
                              + (" (train one with `beliefcert train --env ENV`)" if problem is None
                                 else f" (train one with `beliefcert train --env {problem.name}`)"))
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:   # corrupt zip, truncated file, foreign pickle, ...
        raise CheckpointError(
            f"{str(path)!r} is not a readable beliefcert checkpoint ({type(exc).__name__}: "
            f"{str(exc).splitlines()[0] if str(exc) else 'no details'})") from exc
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise CheckpointError(f"{str(path)!r} is not a beliefcert BCLF checkpoint "
                              f"(missing format tag {FORMAT!r})")
    version = obj.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{str(path)!r} has checkpoint format version {version!r}; this "
                              f"library reads version {FORMAT_VERSION}")
    meta, state = obj.get("meta"), obj.get("state_dict")
    if not isinstance(meta, dict) or not isinstance(state, dict):
        raise CheckpointError(f"{str(path)!r} lacks its 'meta' or 'state_dict' entry")
    try:
        arch = meta["arch"]
        net = build_qnet(arch)
        net.load_state_dict(state, strict=True)
        actions = np.asarray(meta["actions"], dtype=float)
        bounds = np.asarray(meta["bounds"], dtype=float)
        ck = BCLFCheckpoint(net=net.float().eval(), env=str(meta["env"]), arch=dict(arch),
                            actions=actions.reshape(actions.shape[0], -1), bounds=bounds,
                            gamma=float(meta["gamma"]), obs_particles=int(meta["obs_particles"]),
                            meta=meta, path=str(path))
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{str(path)!r} is damaged: {type(exc).__name__}: {exc}") from exc
    if ck.actions.shape[0] != arch["n_actions"]:
        raise CheckpointError(f"{str(path)!r}: {ck.actions.shape[0]} actions but the network has "
                              f"{arch['n_actions']} outputs")
    if problem is not None:
        check_compatible(ck, problem)
    for p in net.parameters():
        p.requires_grad_(False)
    return ck


def check_compatible(ck: BCLFCheckpoint, problem) -> None:
    """Raise `CheckpointError` unless the checkpoint was trained for this problem's BCLF."""
    expected = getattr(problem, "bclf_model", None) or problem.name
    where = f"checkpoint {ck.path!r}" if ck.path else "checkpoint"
    if ck.env != expected:
        raise CheckpointError(f"{where} was trained on {ck.env!r}, not {expected!r}")
    acts = np.asarray(problem.ig_actions, dtype=float)
    if acts.shape != ck.actions.shape or not np.allclose(acts, ck.actions, atol=1e-9):
        raise CheckpointError(
            f"{where} has the action set {np.round(ck.actions, 4).tolist()} but {problem.name} "
            f"uses {np.round(acts, 4).tolist()} (retrain after changing ig_actions)")
    # eps / delta_l define the BCLF's target set {R_eps <= 0}; the two periods define the belief
    # dynamics F(b, u) the Q-values are expectations over (older files lack them: not checked)
    for key in ("eps", "delta_l", "meas_period", "ig_period"):
        trained = ck.meta.get(key)
        if trained is not None and not math.isclose(float(trained), float(getattr(problem, key)),
                                                     rel_tol=1e-9, abs_tol=1e-12):
            raise CheckpointError(
                f"{where} was trained for {key} = {trained:g} but {problem.name} has {key} = "
                f"{getattr(problem, key):g}; its BCLF "
                + ("targets a different localisation set" if key in ("eps", "delta_l")
                   else "values a different belief dynamics")
                + f" (retrain, or set the problem parameter {key}={trained:g})")
    if ck.arch["kind"] == "set":
        if ck.arch["in_dim"] != problem.n or ck.bounds.shape != (problem.n, 2):
            raise CheckpointError(f"{where} expects {ck.arch['in_dim']}-D particles; "
                                  f"{problem.name} has n = {problem.n}")
        if not np.allclose(np.asarray(problem.bounds, float), ck.bounds):
            raise CheckpointError(
                f"{where} normalises by bounds {ck.bounds.tolist()} but {problem.name} has "
                f"{np.asarray(problem.bounds, float).tolist()} (retrain after changing the workspace)")


def _plain(obj):
    """Convert to plain Python types (what weights_only=True can load)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if obj is None or type(obj) in (bool, int, str):
        return obj
    if isinstance(obj, (bool, int)):
        return int(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else str(obj)
    return str(obj)
