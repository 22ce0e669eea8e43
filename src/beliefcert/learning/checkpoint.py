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
corrupt or foreign file (or a folder), an unknown format version, an implausible architecture,
weights that are not finite or do not fit the declared architecture, a gamma outside (0, 1),
bad obs_particles, actions or bounds, and (given a problem) an environment, action set, state
dimension or normalisation that does not match.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import CheckpointError
from ..io import atomic_path
from ..spec import bclf_model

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
    stem = bclf_model(problem)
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
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            torch.save(obj, fh)
            fh.flush()
            os.fsync(fh.fileno())
    return path


def load_checkpoint(path, problem=None) -> BCLFCheckpoint:
    """Load and validate a checkpoint; with ``problem``, also check that it fits it.

    Validated before anything is built from it: the format tag and version, the recorded
    architecture (known kind, positive layer widths, at most `MAX_PARAMETERS` weights), every
    weight tensor (finite, floating, exactly the shapes of that architecture), gamma (finite,
    in (0, 1)), obs_particles (an integer >= 1), the action set (finite, (n_actions, m)), the
    normalisation bounds (finite, (in_dim, 2), lo < hi) and the recorded eps, delta_l and
    periods.  Any defect raises `CheckpointError` naming the file and the entry.
    """
    import torch

    from .network import build_qnet

    path = Path(path)
    if path.is_dir():
        inside = sorted(p.name for p in path.glob("*.pt"))[:4]
        raise CheckpointError(f"BCLF checkpoint {str(path)!r} is a folder, not a checkpoint "
                              f"file (give the .pt file itself"
                              + (f"; it holds {', '.join(inside)})" if inside else ")"))
    if path.exists() and not path.is_file():
        raise CheckpointError(f"BCLF checkpoint {str(path)!r} is not a regular file (a device, "
                              f"pipe or socket); give the .pt file itself")
    if not path.is_file():
        raise CheckpointError(f"BCLF checkpoint {str(path)!r} does not exist ({_train_hint(problem)})")
    _check_file_kind(path)
    _check_archive_size(path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:   # corrupt zip, truncated file, foreign pickle, ...
        raise CheckpointError(
            f"{str(path)!r} is not a readable beliefcert checkpoint ({type(exc).__name__}: "
            f"{_loader_error(exc)})") from exc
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
    where = str(path)
    arch = check_arch(meta.get("arch"), where)
    for k, v in state.items():
        if not isinstance(k, str) or not isinstance(v, torch.Tensor) or not v.is_floating_point():
            raise CheckpointError(f"{where!r} is damaged: weight {k!r} is not a floating-point tensor")
        bad = int((~torch.isfinite(v)).sum())
        if bad:
            raise CheckpointError(f"{where!r} is damaged: weight tensor {k!r} holds {bad} "
                                  f"non-finite value(s) (NaN or inf)")
    net = build_qnet(arch)
    own = net.state_dict()
    missing, extra = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    wrong = [f"{k!r} is {tuple(state[k].shape)}, the architecture needs {tuple(own[k].shape)}"
             for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or extra or wrong:
        parts = ([f"missing {missing[:4]}"] if missing else []) + \
                ([f"unexpected {extra[:4]}"] if extra else []) + wrong[:3]
        raise CheckpointError(f"{where!r} is damaged: its weights do not fit the recorded "
                              f"architecture {arch}: {'; '.join(parts)}")
    net.load_state_dict(state, strict=True)
    gamma = _meta_real(meta, "gamma", where, lo=0.0, hi=1.0, open_=True)
    obs_particles = _meta_int(meta, "obs_particles", where)
    if meta.get("train_particles") is not None:
        _meta_int(meta, "train_particles", where)
    for key, lo, hi in (("eps", 0.0, None), ("delta_l", 0.0, 1.0), ("meas_period", 0.0, None),
                        ("ig_period", 0.0, None)):
        if meta.get(key) is not None:
            _meta_real(meta, key, where, lo=lo, hi=hi, open_=True)
    env = meta.get("env")
    if not isinstance(env, str) or not env:
        raise CheckpointError(f"{where!r} is damaged: 'env' must be an environment name, got {env!r}")
    if not isinstance(meta.get("training", {}), dict):
        raise CheckpointError(f"{where!r} is damaged: 'training' must be a record")
    actions = _meta_array(meta, "actions", where)
    if actions.ndim == 1:
        actions = actions.reshape(-1, 1)
    if actions.ndim != 2 or actions.shape[0] != arch["n_actions"] or actions.shape[1] < 1:
        raise CheckpointError(f"{where!r}: {actions.shape[0] if actions.ndim else 0} actions of "
                              f"shape {actions.shape} but the network has {arch['n_actions']} "
                              f"outputs (expected ({arch['n_actions']}, m))")
    bounds = _meta_array(meta, "bounds", where)
    if bounds.shape != (arch["in_dim"], 2):
        raise CheckpointError(f"{where!r} is damaged: 'bounds' has shape {bounds.shape}, the "
                              f"network takes {arch['in_dim']}-D inputs (expected "
                              f"({arch['in_dim']}, 2))")
    if not (bounds[:, 0] < bounds[:, 1]).all():
        raise CheckpointError(f"{where!r} is damaged: 'bounds' {bounds.tolist()} needs lo < hi "
                              f"in every coordinate")
    ck = BCLFCheckpoint(net=net.float().eval(), env=env, arch=dict(arch), actions=actions,
                        bounds=bounds, gamma=gamma, obs_particles=obs_particles, meta=meta,
                        path=str(path))
    if problem is not None:
        check_compatible(ck, problem)
    for p in net.parameters():
        p.requires_grad_(False)
    return ck


#: the most weights a checkpoint's architecture may declare (the shipped ones have < 0.2 M):
#: a hostile file cannot make `load_checkpoint` allocate gigabytes
MAX_PARAMETERS = 50_000_000
#: the most bytes the entries of a checkpoint archive may unpack to: `MAX_PARAMETERS` float64
#: weights and 16 MiB of metadata (the shipped ones: < 0.6 MB)
MAX_UNPACKED_BYTES = 8 * MAX_PARAMETERS + 16 * 2**20


def _train_hint(problem) -> str:
    """How to make the missing checkpoint: ``beliefcert train --env NAME`` for a registered
    environment; a problem of one's own (``--env MODULE:FACTORY``) is no name the CLI knows,
    so ``--env <its name>`` would fail as an unknown environment."""
    if problem is None:
        return "train one with `beliefcert train --env ENV`"
    from .. import problems

    name = getattr(problem, "name", None)
    if isinstance(name, str) and name in problems.names():
        return f"train one with `beliefcert train --env {name}`"
    return (f"{name!r} is your own problem: train one with `beliefcert train --env "
            f"MODULE:FACTORY` naming its factory, or give a checkpoint with --model")


def _check_file_kind(path: Path) -> None:
    """Refuse a file that cannot be a ``torch.save`` file, by its first bytes: torch writes
    a zip archive (``PK``), its legacy format is a pickle (protocol byte 0x80).  Anything
    else (a ``--json`` result, a ``--stream``, a README: text) was handed to `torch.load`,
    whose error on it told the user to retry with ``weights_only=False`` ("will likely
    succeed, but it can result in arbitrary code execution"): wrong for a file that is no
    pickle at all, and advice never to follow for a file one did not write."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(64)
    except OSError:
        return                       # torch.load reports it
    if head.startswith((b"PK", b"\x80")):
        return
    if not head:
        kind = "an empty file"
    elif head.lstrip()[:1] in (b"{", b"["):
        kind = "JSON text (a --json result or a --stream file?)"
    elif _is_text(head):
        kind = "a text file"
    else:
        kind = f"binary data starting with {head[:8]!r}"
    raise CheckpointError(f"{str(path)!r} is not a beliefcert checkpoint: it is {kind}, not "
                          f"the zip archive torch.save writes (give the .pt file of "
                          f"`beliefcert train`)")


def _is_text(head: bytes) -> bool:
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:       # (a multi-byte character cut at 64 bytes: still text)
        try:
            text = head[:-3].decode("utf-8")
        except UnicodeDecodeError:
            return False
    return all(c.isprintable() or c in "\t\r\n" for c in text)


def _loader_error(exc: BaseException) -> str:
    """The first line of the loader's error, except torch's weights-only refusal: that one
    advises re-running ``torch.load`` with ``weights_only=False`` (arbitrary code), which
    beliefcert never does; say what the file holds instead."""
    import pickle

    text = str(exc)
    if isinstance(exc, pickle.UnpicklingError) and "weights_only" in text:
        return ("it is not made of tensors and plain data only (a foreign or damaged "
                "pickle); refused unread, since unpickling it could run code")
    return text.splitlines()[0] if text else "no details"


def _check_archive_size(path: Path) -> None:
    """Refuse a checkpoint archive whose entries unpack to more than `MAX_UNPACKED_BYTES`,
    before `torch.load` unpacks them.  ``torch.save`` stores its entries uncompressed, but
    ``torch.load`` also reads deflated ones, so a file of 1 MB could unpack to 1 GB of
    zeros (a zip bomb) and be allocated whole before any check; the sizes come from the
    archive's directory, which is what the reader allocates by.  A file that is no zip
    archive is left to `torch.load` (which refuses it or reads torch's legacy format)."""
    import zipfile

    try:
        if not zipfile.is_zipfile(path):
            return
        with zipfile.ZipFile(path) as z:
            total = sum(max(0, int(i.file_size)) for i in z.infolist())
    except (OSError, zipfile.BadZipFile, ValueError, EOFError):
        return                       # torch.load reports the damage
    if total > MAX_UNPACKED_BYTES:
        raise CheckpointError(
            f"{str(path)!r} unpacks to {total:,} bytes, more than a checkpoint may hold "
            f"({MAX_UNPACKED_BYTES:,}: {MAX_PARAMETERS:,} weights): a foreign or hostile file")
_MAX_WIDTH = 65_536


def check_arch(arch, where: str) -> dict:
    """The recorded architecture, checked: a known kind and positive integer sizes."""
    if not isinstance(arch, dict):
        raise CheckpointError(f"{where!r} is damaged: 'arch' must be a record, got {arch!r}")
    kind = arch.get("kind")
    keys = {"set": ("in_dim", "n_actions", "latent"), "mlp": ("in_dim", "n_actions")}.get(kind)
    lists = {"set": ("enc_hidden", "head_hidden"), "mlp": ("hidden",)}.get(kind)
    if keys is None:
        raise CheckpointError(f"{where!r} is damaged: unknown network kind {kind!r} "
                              f"(expected 'set' or 'mlp')")
    for k in keys:
        v = arch.get(k)
        if type(v) is not int or not 1 <= v <= _MAX_WIDTH:
            raise CheckpointError(f"{where!r} is damaged: arch.{k} must be an integer in "
                                  f"[1, {_MAX_WIDTH}], got {v!r}")
    for k in lists:
        v = arch.get(k)
        if not isinstance(v, list) or len(v) > 64 or not all(
                type(w) is int and 1 <= w <= _MAX_WIDTH for w in v):
            raise CheckpointError(f"{where!r} is damaged: arch.{k} must be a list of layer "
                                  f"widths in [1, {_MAX_WIDTH}], got {v!r}")
    if kind == "set":
        n = _mlp_size(arch["in_dim"], arch["enc_hidden"], arch["latent"]) + \
            _mlp_size(arch["latent"], arch["head_hidden"], arch["n_actions"])
    else:
        n = _mlp_size(arch["in_dim"], arch["hidden"], arch["n_actions"])
    if n > MAX_PARAMETERS:
        raise CheckpointError(f"{where!r}: its architecture declares {n} weights, more than "
                              f"{MAX_PARAMETERS} (not a BCLF checkpoint)")
    return arch


def _mlp_size(d: int, hidden, out: int) -> int:
    n = 0
    for h in [*hidden, out]:
        n += (d + 1) * h
        d = h
    return n


def _meta_real(meta: dict, key: str, where: str, lo=None, hi=None, open_: bool = False) -> float:
    v = meta.get(key)
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and \
        (lo is None or (v > lo if open_ else v >= lo)) and (hi is None or (v < hi if open_ else v <= hi))
    if not ok:
        rng = "" if lo is None else (f" in ({lo:g}, {hi:g})" if hi is not None else f" > {lo:g}")
        raise CheckpointError(f"{where!r} is damaged: {key!r} must be a finite number{rng}, got {v!r}")
    return float(v)


def _meta_int(meta: dict, key: str, where: str, lo: int = 1) -> int:
    v = meta.get(key)
    if type(v) is not int or v < lo:
        raise CheckpointError(f"{where!r} is damaged: {key!r} must be an integer >= {lo}, got {v!r}")
    return v


def _meta_array(meta: dict, key: str, where: str) -> np.ndarray:
    try:
        a = np.asarray(meta[key], dtype=float)
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{where!r} is damaged: {key!r} is missing or not an array of "
                              f"numbers ({type(exc).__name__})") from exc
    if not np.isfinite(a).all():
        raise CheckpointError(f"{where!r} is damaged: {key!r} holds non-finite values: {a.tolist()}")
    return a


def check_compatible(ck: BCLFCheckpoint, problem) -> None:
    """Raise `CheckpointError` unless the checkpoint was trained for this problem's BCLF."""
    expected = bclf_model(problem)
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
    have = {"eps": problem.eps, "delta_l": problem.delta_l, "meas_period": problem.meas_period,
            "ig_period": problem.ig_period}
    for key, value in have.items():
        trained = ck.meta.get(key)
        if trained is not None and not math.isclose(float(trained), float(value),
                                                     rel_tol=1e-9, abs_tol=1e-12):
            raise CheckpointError(
                f"{where} was trained for {key} = {trained:g} but {problem.name} has {key} = "
                f"{float(value):g}; its BCLF "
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
