"""Files the library loads are untrusted: nothing in them runs, and defects are named.

* A pickle whose ``__reduce__`` creates a marker file is planted (raw, inside a torch.save zip,
  inside an .npz object array, inside an SB3-style zip) as every file the library reads: each
  file of a training run folder before ``train(..., resume=True)``, a BCLF checkpoint for
  `load_checkpoint`, the learned-BCLF controller and the CLI, the two-particle model.  The
  marker never appears; a `CheckpointError` names the file.
* Damaged copies of the shipped models (one defect each) are refused on load, naming the
  entry; damaged, truncated or foreign run-folder files are refused on resume, naming the file.
"""
from __future__ import annotations

import base64
import hashlib
import io
import json
import pickle
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

import beliefcert as bc
from beliefcert.errors import BeliefCertError, CheckpointError
from beliefcert.learning.checkpoint import default_model_dir, load_checkpoint
from beliefcert.learning.train import train
from beliefcert.learning.two_particle import TwoParticleBCLF

MODELS = default_model_dir()
RUN = dict(seed=2, steps=60, learning_starts=20, train_particles=100, obs_particles=8,
           head_hidden=(16, 16), enc_hidden=(8,), latent=4, buffer_size=200, batch_size=8,
           eval_every=0, checkpoint_every=0, log_every=0, env_overrides={"dt": 0.1},
           progress=False)


class Payload:
    """Unpickling this calls ``open(marker, "w")``: the marker file shows that code ran."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _raw(marker) -> bytes:
    return pickle.dumps(Payload(marker))


def _torch_zip(marker) -> bytes:
    buf = io.BytesIO()
    torch.save({"format": "beliefcert-bclf", "format_version": 1, "meta": Payload(marker),
                "state_dict": {"w": torch.zeros(2)}, "policy": Payload(marker)}, buf)
    return buf.getvalue()


def _npz(marker) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, evil=np.array([Payload(marker)], dtype=object))
    return buf.getvalue()


def _sb3_zip(marker) -> bytes:
    """What SB3's ``DQN.load`` deserialises: base64 pickles inside the zip's ``data`` JSON."""
    data = {"policy_class": {":type:": "<class 'type'>",
                             ":serialized:": base64.b64encode(_raw(marker)).decode()}}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("data", json.dumps(data))
    return buf.getvalue()


CONTAINERS = {"raw": _raw, "torch": _torch_zip, "npz": _npz, "sb3zip": _sb3_zip}


def test_the_payloads_do_run_code_when_unpickled(tmp_path):
    """Guard: each payload really executes under a pickle-based loader (else the tests below
    would pass vacuously)."""
    from stable_baselines3.common.save_util import json_to_data

    for name, make in CONTAINERS.items():
        marker = tmp_path / f"ran-{name}"
        blob = make(marker)
        if name == "raw":
            pickle.loads(blob)
        elif name == "torch":
            torch.load(io.BytesIO(blob), weights_only=False)
        elif name == "npz":
            np.load(io.BytesIO(blob), allow_pickle=True)["evil"]
        else:
            with zipfile.ZipFile(io.BytesIO(blob)) as z:
                json_to_data(z.read("data").decode())
        assert marker.exists(), name


# --------------------------------------------------------------------------- run folders
@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    train("lightdark", out=d / "model.pt", work_dir=d / "work", **RUN)
    return d / "work"


def _copy(run_folder, tmp_path) -> Path:
    work = tmp_path / "work"
    shutil.copytree(run_folder, work)
    return work


def _resume(work, tmp_path):
    return train("lightdark", out=tmp_path / "resumed.pt", work_dir=work, resume=True, **RUN)


def _data_file(work, kind) -> Path:
    return work / json.loads((work / "state.json").read_text())["files"][kind]["name"]


def _reseal(work, kind) -> None:
    """Make state.json vouch for a replaced data file (so that its loader is reached)."""
    st = json.loads((work / "state.json").read_text())
    p = work / st["files"][kind]["name"]
    st["files"][kind].update(bytes=p.stat().st_size, sha256=hashlib.sha256(p.read_bytes()).hexdigest())
    (work / "state.json").write_text(json.dumps(st))


def _refused(work, tmp_path, target: Path, match: str | None = None) -> None:
    with pytest.raises(CheckpointError, match=match) as info:
        _resume(work, tmp_path)
    assert str(target) in str(info.value), info.value


@pytest.mark.parametrize("container", sorted(CONTAINERS))
@pytest.mark.parametrize("which", ["state.json", "tensors", "arrays", "tensors-resealed",
                                   "arrays-resealed"])
def test_payload_planted_in_a_run_folder_never_runs(run_folder, tmp_path, which, container):
    work = _copy(run_folder, tmp_path)
    marker = tmp_path / "PWNED"
    kind = which.split("-")[0]
    target = work / "state.json" if kind == "state.json" else _data_file(work, kind)
    target.write_bytes(CONTAINERS[container](marker))
    if which.endswith("resealed"):
        _reseal(work, kind)
    _refused(work, tmp_path, target)
    assert not marker.exists()


@pytest.mark.parametrize("name", ["record.json", ".lock", "dqn.zip", "replay.pkl"])
def test_files_that_are_never_loaded_are_not_loaded(run_folder, tmp_path, name):
    """record.json is a copy of the record kept in state.json; dqn.zip / replay.pkl are the
    pickled state of earlier versions: planted beside a valid state, none of them is read."""
    work = _copy(run_folder, tmp_path)
    marker = tmp_path / "PWNED"
    (work / name).write_bytes(_sb3_zip(marker) if name == "dqn.zip" else _raw(marker))
    res = _resume(work, tmp_path)
    assert res.steps == RUN["steps"] and not marker.exists()


def test_a_folder_with_only_the_old_pickled_state_is_refused(run_folder, tmp_path):
    work = _copy(run_folder, tmp_path)
    marker = tmp_path / "PWNED"
    for p in work.iterdir():
        p.unlink()
    (work / "dqn.zip").write_bytes(_sb3_zip(marker))
    (work / "replay.pkl").write_bytes(_raw(marker))
    _refused(work, tmp_path, work / "dqn.zip", match="earlier beliefcert version.*never loaded")
    assert not marker.exists()


def _edit_state(work, edit) -> None:
    st = json.loads((work / "state.json").read_text())
    edit(st)
    (work / "state.json").write_text(json.dumps(st))


def _edit_arrays(work, edit) -> None:
    p = _data_file(work, "arrays")
    with np.load(p, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    edit(arrays)
    with open(p, "wb") as fh:
        np.savez(fh, **arrays)
    _reseal(work, "arrays")


def _edit_tensors(work, edit) -> None:
    p = _data_file(work, "tensors")
    t = torch.load(p, weights_only=True)
    edit(t)
    torch.save(t, p)
    _reseal(work, "tensors")


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _set(path, value):
    def edit(d):
        *head, last = path
        for k in head:
            d = d[k]
        d[last] = value
    return edit


STATE_DEFECTS = {
    "state-truncated": ("state.json", lambda w: _truncate(w / "state.json"), "not a readable training state"),
    "state-empty": ("state.json", lambda w: (w / "state.json").write_bytes(b""), "not a readable"),
    "state-foreign": ("state.json", lambda w: (w / "state.json").write_text('{"weights": [1, 2]}'),
                      "not a beliefcert training state"),
    "state-list": ("state.json", lambda w: (w / "state.json").write_text("[1, 2]"), "not a JSON object"),
    "state-version": ("state.json", lambda w: _edit_state(w, _set(["format_version"], 7)), "version 7"),
    "state-traversal": ("state.json", lambda w: _edit_state(w, _set(["files", "tensors", "name"],
                                                                     "../../etc/passwd")), "foreign tensors"),
    "state-steps": ("state.json", lambda w: _edit_state(w, _set(["sb3", "num_timesteps"], -3)),
                    "num_timesteps must be an integer >= 0"),
    "state-eps": ("state.json", lambda w: _edit_state(w, _set(["sb3", "exploration_rate"], 7.5)),
                  "exploration_rate"),
    "state-config": ("state.json", lambda w: _edit_state(w, _set(["run", "config", "buffer_size"], "x")),
                     "run.config: buffer_size"),
    "state-rng": ("state.json", lambda w: _edit_state(w, _set(["rng", "action_space", "bit_generator"],
                                                               "Evil")), "rng.action_space"),
    "state-env-k": ("state.json", lambda w: _edit_state(w, _set(["env", "k"], 10**6)), "env.k"),
    "state-replay-pos": ("state.json", lambda w: _edit_state(w, _set(["replay", "pos"], 10**9)), "replay.pos"),
    "tensors-truncated": ("tensors", lambda w: _truncate(_data_file(w, "tensors")), "SHA-256"),
    "tensors-missing": ("tensors", lambda w: _data_file(w, "tensors").unlink(), "is missing"),
    "tensors-truncated-resealed": ("tensors", lambda w: (_truncate(_data_file(w, "tensors")),
                                                         _reseal(w, "tensors")), "not a readable tensors"),
    "tensors-nan": ("tensors", lambda w: _edit_tensors(w, lambda t: t["policy"]["q_net.q_net.0.weight"]
                                                       .fill_(float("nan"))), "non-finite"),
    "tensors-shape": ("tensors", lambda w: _edit_tensors(w, lambda t: t["policy"].__setitem__(
        "q_net.q_net.0.weight", torch.zeros(3, 3))), "q_net.q_net.0.weight"),
    "tensors-foreign": ("tensors", lambda w: (torch.save({"weights": torch.zeros(2)}, _data_file(w, "tensors")),
                                              _reseal(w, "tensors")), "lacks its 'policy'"),
    "arrays-truncated": ("arrays", lambda w: _truncate(_data_file(w, "arrays")), "SHA-256"),
    "arrays-garbage-resealed": ("arrays", lambda w: (_data_file(w, "arrays").write_bytes(b"\0" * 999),
                                                     _reseal(w, "arrays")), "not a readable arrays"),
    "arrays-shape": ("arrays", lambda w: _edit_arrays(w, lambda a: a.__setitem__(
        "replay.observations", a["replay.observations"][:-1])), "replay.observations"),
    "arrays-nan": ("arrays", lambda w: _edit_arrays(w, lambda a: a["replay.rewards"].fill(np.nan)),
                   "non-finite"),
    "arrays-actions": ("arrays", lambda w: _edit_arrays(w, lambda a: a["replay.actions"].fill(99)),
                       "replay.actions outside"),
    "arrays-missing": ("arrays", lambda w: _edit_arrays(w, lambda a: a.pop("env.particles")), "env.particles"),
}


@pytest.mark.parametrize("defect", sorted(STATE_DEFECTS))
def test_damaged_run_folder_files_are_named_not_tracebacks(run_folder, tmp_path, defect):
    kind, damage, match = STATE_DEFECTS[defect]
    work = _copy(run_folder, tmp_path)
    target = work / "state.json" if kind == "state.json" else _data_file(work, kind)
    damage(work)
    _refused(work, tmp_path, target, match=match)


def test_an_undamaged_copy_resumes(run_folder, tmp_path):
    """The guard for the defect tests: the same copy, undamaged, resumes."""
    work = _copy(run_folder, tmp_path)
    _reseal(work, "tensors")
    assert _resume(work, tmp_path).steps == RUN["steps"]


# --------------------------------------------------------------------------- model files
@pytest.mark.parametrize("container", sorted(CONTAINERS))
def test_payload_as_a_checkpoint_never_runs(tmp_path, container):
    from beliefcert.cli import main

    marker = tmp_path / "PWNED"
    evil = tmp_path / "evil.pt"
    evil.write_bytes(CONTAINERS[container](marker))
    for load in (load_checkpoint, lambda p: load_checkpoint(p, bc.make("lightdark")),
                 TwoParticleBCLF.load):
        with pytest.raises(CheckpointError) as info:
            load(evil)
        assert str(evil) in str(info.value)
    with pytest.raises(BeliefCertError, match="evil.pt"):          # the learned-BCLF controller
        from beliefcert.control.lyapunov import _load_cached
        _load_cached(bc.make("lightdark"), str(evil))
    assert main(["analyze", "two-particle", "--model", str(evil), "--samples", "10"]) == 2
    assert not marker.exists()


def _damaged(tmp_path, model: str, edit) -> Path:
    obj = torch.load(MODELS / f"{model}.pt", weights_only=True)
    edit(obj)
    path = tmp_path / f"damaged-{model}.pt"
    torch.save(obj, path)
    return path


def _meta(key, value):
    return lambda o: o["meta"].__setitem__(key, value)


def _weight(name, index, value):
    def edit(o):
        o["state_dict"][name].view(-1)[index] = value
    return edit


CHECKPOINT_DEFECTS = {
    "nan-weight": ("lightdark", _weight("encoder.0.weight", 3, float("nan")),
                   r"weight tensor 'encoder.0.weight' holds 1 non-finite"),
    "inf-output-bias": ("antenna", _weight("head.6.bias", 0, float("inf")),
                        r"weight tensor 'head.6.bias' holds 1 non-finite"),
    "int-weight": ("lightdark", lambda o: o["state_dict"].__setitem__(
        "head.6.bias", o["state_dict"]["head.6.bias"].long()), "'head.6.bias' is not a floating"),
    "gamma-nan": ("lightdark", _meta("gamma", float("nan")), r"'gamma' must be a finite number in \(0, 1\)"),
    "gamma-zero": ("bumper", _meta("gamma", 0.0), r"'gamma' must be .* in \(0, 1\), got 0.0"),
    "gamma-one": ("space", _meta("gamma", 1.0), r"'gamma' .* got 1.0"),
    "gamma-text": ("lightdark", _meta("gamma", "0.99"), r"'gamma' .* got '0.99'"),
    "obs-particles-zero": ("lightdark", _meta("obs_particles", 0), r"'obs_particles' must be an integer >= 1"),
    "obs-particles-float": ("antenna", _meta("obs_particles", 2.5), r"'obs_particles' .* got 2.5"),
    "train-particles": ("lightdark", _meta("train_particles", -1), r"'train_particles'"),
    "actions-nan": ("lightdark", lambda o: o["meta"]["actions"][2].__setitem__(0, float("nan")),
                    r"'actions' holds non-finite"),
    "actions-count": ("lightdark", lambda o: o["meta"]["actions"].pop(), r"6 actions .* 7 outputs"),
    "actions-text": ("lightdark", _meta("actions", "left"), r"'actions' is missing or not an array"),
    "bounds-inverted": ("lightdark", _meta("bounds", [[15.0, -15.0]]), r"lo < hi"),
    "bounds-empty-box": ("antenna", lambda o: o["meta"]["bounds"][1].__setitem__(1, o["meta"]["bounds"][1][0]),
                         r"lo < hi"),
    "bounds-inf": ("lightdark", _meta("bounds", [[-15.0, float("inf")]]), r"'bounds' holds non-finite"),
    "bounds-shape": ("lightdark", _meta("bounds", [[-15.0, 15.0], [-1.0, 1.0]]),
                     r"'bounds' has shape \(2, 2\), the network takes 1-D inputs"),
    "shape-mismatch": ("lightdark", lambda o: o["meta"]["arch"].__setitem__("head_hidden", [64, 128, 128]),
                       r"do not fit the recorded architecture .*'head.0.weight' is \(128, 8\), "
                       r"the architecture needs \(64, 8\)"),
    "missing-tensor": ("lightdark", lambda o: o["state_dict"].pop("head.6.bias"), r"missing \['head.6.bias'\]"),
    "extra-tensor": ("lightdark", lambda o: o["state_dict"].__setitem__("head.9.weight", torch.zeros(2)),
                     r"unexpected \['head.9.weight'\]"),
    "huge-arch": ("lightdark", lambda o: o["meta"]["arch"].__setitem__("head_hidden", [60000] * 20),
                  r"declares \d+ weights, more than"),
    "negative-width": ("lightdark", lambda o: o["meta"]["arch"].__setitem__("latent", -8),
                       r"arch.latent must be an integer in \[1, 65536\]"),
    "unknown-kind": ("lightdark", lambda o: o["meta"]["arch"].__setitem__("kind", "transformer"),
                     r"unknown network kind 'transformer'"),
    "delta-l": ("lightdark", _meta("delta_l", float("nan")), r"'delta_l' must be a finite number in \(0, 1\)"),
    "eps": ("lightdark", _meta("eps", -0.5), r"'eps' must be a finite number > 0"),
    "env-name": ("lightdark", _meta("env", 7), r"'env' must be an environment name"),
    "training": ("lightdark", _meta("training", [1, 2]), r"'training' must be a record"),
}


@pytest.mark.parametrize("defect", sorted(CHECKPOINT_DEFECTS))
def test_damaged_shipped_model_is_refused_naming_the_entry(tmp_path, defect):
    model, edit, match = CHECKPOINT_DEFECTS[defect]
    path = _damaged(tmp_path, model, edit)
    with pytest.raises(CheckpointError, match=match) as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)


def test_undamaged_copies_load(tmp_path):
    """The guard for the defect tests: `_damaged` with no edit gives a loadable model."""
    for model in ("lightdark", "antenna", "bumper", "space", "two-particle"):
        ck = load_checkpoint(_damaged(tmp_path, model, lambda o: None))
        assert ck.env == model


TWO_PARTICLE_DEFECTS = {
    "goal-tol-nan": (lambda o: o["meta"]["two_particle"].__setitem__("goal_tol", float("nan")),
                     r"two_particle.goal_tol must be a finite number in \(0, inf\)"),
    "half-width-zero": (lambda o: o["meta"]["two_particle"].__setitem__("half_width", 0.0),
                        r"two_particle.half_width"),
    "max-steps-float": (lambda o: o["meta"]["two_particle"].__setitem__("max_steps", 10.5),
                        r"two_particle.max_steps"),
    "unknown-constant": (lambda o: o["meta"]["two_particle"].__setitem__("__class__", "x"),
                         r"unknown constants \['__class__'\]"),
}


@pytest.mark.parametrize("defect", sorted(TWO_PARTICLE_DEFECTS))
def test_damaged_two_particle_model_is_refused(tmp_path, defect):
    edit, match = TWO_PARTICLE_DEFECTS[defect]
    path = _damaged(tmp_path, "two-particle", edit)
    with pytest.raises(CheckpointError, match=match) as info:
        TwoParticleBCLF.load(path)
    assert str(path) in str(info.value)


def test_a_model_of_another_environment_is_not_a_two_particle_model(tmp_path):
    with pytest.raises(CheckpointError, match="trained on 'lightdark', not 'two-particle'"):
        TwoParticleBCLF.load(MODELS / "lightdark.pt")
    relabelled = _damaged(tmp_path, "lightdark", _meta("env", "two-particle"))
    with pytest.raises(CheckpointError, match="a two-particle BCLF is an MLP"):
        TwoParticleBCLF.load(relabelled)


def test_model_option_naming_a_folder_says_it_is_a_folder(tmp_path, capsys):
    from beliefcert.cli import main

    with pytest.raises(CheckpointError, match="is a folder, not a checkpoint file"):
        load_checkpoint(tmp_path)
    assert main(["analyze", "two-particle", "--model", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "is a folder, not a checkpoint file" in err and "does not exist" not in err
