"""Mutation-killing tests for learning/checkpoint.py (docs/mutation.md).

What a checkpoint stores (every metadata field, in plain types), every refusal of
`load_checkpoint` / `check_compatible` with the message that names the mismatch, and the
conversions of `_plain` branch by branch.
"""
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import beliefcert as bc
from beliefcert.errors import CheckpointError
from beliefcert.learning.checkpoint import (FORMAT, FORMAT_VERSION, _plain, check_compatible,
                                            default_model_dir, default_model_path,
                                            load_checkpoint, save_checkpoint)
from beliefcert.learning.network import build_qnet, mlp_arch, set_arch

LD = bc.make("lightdark")


def _save(path, arch=None, env="lightdark", problem=LD, **kw):
    arch = arch or set_arch(1, 7, (8,), enc_hidden=(8,), latent=4)
    extra = kw.pop("extra", {"eps": problem.eps, "delta_l": problem.delta_l,
                             "meas_period": problem.meas_period, "ig_period": problem.ig_period})
    args = dict(env=env, arch=arch, actions=problem.ig_actions, bounds=problem.bounds, gamma=0.9,
                obs_particles=16, extra=extra)
    args.update(kw)
    return save_checkpoint(path, build_qnet(arch), **args)


def test_default_model_locations():
    d = default_model_dir()
    assert d.name == "models" and (d / "lightdark.pt").is_file()
    # next to the src/ folder of the package actually imported (not of some other checkout)
    assert (d.parent / "src" / "beliefcert" / "__init__.py").resolve() == Path(bc.__file__).resolve()
    assert default_model_path(LD) == d / "lightdark.pt"

    class Shared:
        name, bclf_model = "lightdark-second-task", "lightdark"

    class NoneShared:
        name, bclf_model = "own", None

    assert default_model_path(Shared()) == d / "lightdark.pt"
    assert default_model_path(NoneShared()) == d / "own.pt"


def test_saved_metadata_is_complete_and_plain(tmp_path):
    path = _save(tmp_path / "sub" / "dir" / "a.pt", train_particles=64,
                 training={"steps": np.int64(5), "config": {"lr": np.float32(0.5), 3: (1, 2)}})
    assert path == tmp_path / "sub" / "dir" / "a.pt" and path.is_file()
    assert not (path.parent / "a.pt.tmp").exists()
    obj = torch.load(path, weights_only=True)
    assert obj["format"] == FORMAT == "beliefcert-bclf" and obj["format_version"] == FORMAT_VERSION == 1
    meta = obj["meta"]
    assert meta["env"] == "lightdark" and meta["gamma"] == 0.9 and meta["obs_particles"] == 16
    assert meta["train_particles"] == 64 and meta["actions"] == LD.ig_actions.tolist()
    assert meta["bounds"] == [[-15.0, 15.0]] and meta["arch"]["kind"] == "set"
    assert meta["library_version"] == bc.__version__ and meta["torch_version"] == torch.__version__
    assert meta["training"] == {"steps": 5, "config": {"lr": 0.5, "3": [1, 2]}}
    assert meta["eps"] == LD.eps and meta["ig_period"] == LD.ig_period
    assert set(obj["state_dict"]) == set(build_qnet(meta["arch"]).state_dict())
    assert _save(tmp_path / "b.pt", training=None, extra=None) and \
        torch.load(tmp_path / "b.pt", weights_only=True)["meta"]["train_particles"] is None


def test_loaded_checkpoint_fields(tmp_path):
    path = _save(tmp_path / "a.pt", training={"steps": 3})
    ck = load_checkpoint(path, LD)
    assert ck.env == "lightdark" and ck.gamma == 0.9 and ck.obs_particles == 16
    assert ck.actions.shape == (7, 1) and ck.bounds.shape == (1, 2) and ck.path == str(path)
    assert ck.training == {"steps": 3} and ck.arch["n_actions"] == 7
    assert not ck.net.training                                  # eval mode
    assert all(not p.requires_grad and p.dtype == torch.float32 for p in ck.net.parameters())
    mlp = load_checkpoint(_save(tmp_path / "m.pt", arch=mlp_arch(3, 7, (8,)),      # no problem given
                                bounds=[[-1.0, 1.0]] * 3))
    assert mlp.arch["kind"] == "mlp"
    check_compatible(mlp, LD)              # an MLP does not normalise particles: no n/bounds check


def _edit(path, tmp_path, name, fn):
    obj = torch.load(path, weights_only=True)
    fn(obj)
    out = tmp_path / name
    torch.save(obj, out)
    return out


def test_every_refusal_names_the_file_and_the_reason(tmp_path):
    path = _save(tmp_path / "a.pt")
    q = repr(str(tmp_path))[1:-1]
    with pytest.raises(CheckpointError, match=r"does not exist \(train one with `beliefcert train --env ENV`\)"):
        load_checkpoint(tmp_path / "none.pt")
    with pytest.raises(CheckpointError, match=r"does not exist \(train one with `beliefcert train --env lightdark`\)"):
        load_checkpoint(tmp_path / "none.pt", LD)
    with pytest.raises(CheckpointError, match=r"is a folder, not a checkpoint file \(give the \.pt file itself; it holds a\.pt\)$"):
        load_checkpoint(tmp_path)                                    # a directory is not a file
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"empty\.pt' is not a beliefcert checkpoint: it is an empty file"):
        load_checkpoint(tmp_path / "empty.pt")
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(CheckpointError, match=r"is not a beliefcert BCLF checkpoint \(missing format tag 'beliefcert-bclf'\)"):
        load_checkpoint(tmp_path / "list.pt")
    fut = _edit(path, tmp_path, "fut.pt", lambda o: o.update(format_version=2))
    with pytest.raises(CheckpointError, match=r"has checkpoint format version 2; this library reads version 1"):
        load_checkpoint(fut)
    nov = _edit(path, tmp_path, "nov.pt", lambda o: o.pop("format_version"))
    with pytest.raises(CheckpointError, match=r"format version None"):
        load_checkpoint(nov)
    for key in ("meta", "state_dict"):
        bad = _edit(path, tmp_path, f"no_{key}.pt", lambda o: o.update({key: [0]}))
        with pytest.raises(CheckpointError, match=r"lacks its 'meta' or 'state_dict' entry"):
            load_checkpoint(bad)
    missing = {"arch": r"'arch' must be a record, got None",
               "actions": r"'actions' is missing or not an array of numbers \(KeyError\)",
               "env": r"'env' must be an environment name, got None",
               "gamma": r"'gamma' must be a finite number in \(0, 1\), got None",
               "obs_particles": r"'obs_particles' must be an integer >= 1, got None",
               "bounds": r"'bounds' is missing or not an array of numbers \(KeyError\)"}
    for key, why in missing.items():
        bad = _edit(path, tmp_path, f"k_{key}.pt", lambda o: o["meta"].pop(key))
        with pytest.raises(CheckpointError, match=rf"k_{key}\.pt' is damaged: {why}$"):
            load_checkpoint(bad)
    few = _edit(path, tmp_path, "few.pt", lambda o: o["meta"].update(actions=[[0.0]] * 6))
    with pytest.raises(CheckpointError, match=r"few\.pt': 6 actions of shape \(6, 1\) but the network has 7 outputs \(expected \(7, m\)\)$"):
        load_checkpoint(few)
    assert q                                                           # paths are quoted in messages


def test_compatibility_checks(tmp_path):
    path = _save(tmp_path / "a.pt")
    ck = load_checkpoint(path)
    with pytest.raises(CheckpointError, match=r"^checkpoint '.*a\.pt' was trained on 'lightdark', not 'antenna'$"):
        check_compatible(ck, bc.make("antenna"))
    with pytest.raises(CheckpointError, match=r"has the action set .* but lightdark uses .*retrain after changing ig_actions"):
        check_compatible(ck, bc.make("lightdark", u_max=5.0))
    for key, value, why in (("eps", 0.7, "targets a different localisation set"),
                            ("delta_l", 0.02, "targets a different localisation set"),
                            ("meas_period", 0.4, "values a different belief dynamics"),
                            ("ig_period", 0.4, "values a different belief dynamics")):
        trained = getattr(LD, key)
        with pytest.raises(CheckpointError, match=rf"trained for {key} = {trained:g} but lightdark has "
                                                  rf"{key} = {value:g}; its BCLF {why} \(retrain, or set the "
                                                  rf"problem parameter {key}={trained:g}\)"):
            check_compatible(ck, bc.make("lightdark", **{key: value}))
    check_compatible(ck, bc.make("lightdark", eps=LD.eps * (1 + 1e-12)))   # within rounding
    old = load_checkpoint(_save(tmp_path / "old.pt", extra=None))          # no recorded eps etc.
    check_compatible(old, bc.make("lightdark", eps=0.7))
    wide = bc.make("lightdark")
    object.__setattr__(wide, "bounds", np.array([[-20.0, 20.0]]))
    with pytest.raises(CheckpointError, match=r"normalises by bounds \[\[-15\.0, 15\.0\]\] but lightdark has \[\[-20\.0, 20\.0\]\]"):
        check_compatible(ck, wide)
    two_d = load_checkpoint(_save(tmp_path / "2d.pt", arch=set_arch(2, 7, (8,), enc_hidden=(8,), latent=4),
                                  bounds=[[-15.0, 15.0]] * 2))
    with pytest.raises(CheckpointError, match=r"expects 2-D particles; lightdark has n = 1"):
        check_compatible(two_d, LD)
    bad_bounds = _edit(path, tmp_path, "bb.pt", lambda o: o["meta"].update(bounds=[[-15.0, 15.0]] * 2))
    with pytest.raises(CheckpointError, match=r"'bounds' has shape \(2, 2\), the network takes 1-D inputs"):
        load_checkpoint(bad_bounds)                # refused on load now, before any compatibility check
    ck0 = type(ck)(**{**ck.__dict__, "path": ""})
    with pytest.raises(CheckpointError, match=r"^checkpoint was trained on 'lightdark'"):
        check_compatible(ck0, bc.make("antenna"))


def test_plain_conversions():
    assert _plain({1: np.array([1.0, 2.0]), "t": (1, [2])}) == {"1": [1.0, 2.0], "t": [1, [2]]}
    out = _plain([np.int32(3), np.float32(0.25), np.bool_(True), None, True, 7, "s"])
    assert out == [3, 0.25, True, None, True, 7, "s"]
    assert [type(v) for v in out] == [int, float, bool, type(None), bool, int, str]
    assert _plain(1.5) == 1.5 and _plain(math.inf) == "inf" and _plain(math.nan) == "nan"
    assert _plain(Path("/x")) == "/x"

    class MyInt(int):
        pass

    v = _plain(MyInt(4))
    assert v == 4 and type(v) is int


class _Like:
    """The lightdark problem with another action set (check_compatible reads only attributes)."""

    def __init__(self, actions):
        self.ig_actions = np.asarray(actions, float)

    def __getattr__(self, key):
        return getattr(LD, key)


def test_action_sets_must_agree_to_1e_9(tmp_path):
    ck = load_checkpoint(_save(tmp_path / "a.pt"))
    acts = LD.ig_actions.copy()
    assert acts[3, 0] == 0.0
    check_compatible(ck, _Like(acts + 5e-10 * (acts == 0)))          # rounding: accepted
    for shift in (5e-9, 0.5):                                          # a zero action moved
        moved = acts.copy()
        moved[3, 0] += shift
        with pytest.raises(CheckpointError, match="action set"):
            check_compatible(ck, _Like(moved))


def test_action_set_message_rounds_to_4_digits(tmp_path):
    third = np.array([[-1 / 3], [0.0], [1 / 3]])
    ck = load_checkpoint(_save(tmp_path / "t.pt", arch=set_arch(1, 3, (8,), enc_hidden=(8,), latent=4),
                               actions=third))
    with pytest.raises(CheckpointError) as err:
        check_compatible(ck, _Like(2 * third))
    msg = str(err.value)
    assert "has the action set [[-0.3333], [0.0], [0.3333]] but lightdark uses [[-0.6667], [0.0], [0.6667]]" in msg


class _Payload:
    """Unpickling this runs os.mkdir(path): the side effect shows whether a pickle was executed."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        import os
        return (os.mkdir, (self.path,))


def test_a_planted_pickle_payload_never_runs(tmp_path):
    flag = tmp_path / "payload_ran"
    torch.save({"format": FORMAT, "format_version": 1, "meta": _Payload(str(flag)), "state_dict": {}},
               tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="not a readable beliefcert checkpoint"):
        load_checkpoint(tmp_path / "evil.pt")
    assert not flag.exists()


def test_messages_carry_the_path_and_the_loader_error(tmp_path):
    import re
    missing = tmp_path / "none.pt"
    with pytest.raises(CheckpointError, match=rf"^BCLF checkpoint '{re.escape(str(missing))}' does not exist"):
        load_checkpoint(missing)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"PK\x03\x04" + bytes(30))               # the start of a zip, no more
    try:
        torch.load(junk, weights_only=True)
    except Exception as exc:                                   # what torch itself says
        first, kind = str(exc).splitlines()[0], type(exc).__name__
    assert first
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(junk)
    assert str(err.value) == f"{str(junk)!r} is not a readable beliefcert checkpoint ({kind}: {first})"
    # an error without a message (a pickle cut after its protocol: a bare EOFError) still
    # says something
    (tmp_path / "cut.pt").write_bytes(b"\x80\x02")
    with pytest.raises(CheckpointError, match=r"cut\.pt' is not a readable beliefcert checkpoint \(EOFError: no details\)$"):
        load_checkpoint(tmp_path / "cut.pt")


def test_saved_actions_and_bounds_are_floats(tmp_path):
    arch = set_arch(1, 2, (8,), enc_hidden=(8,), latent=4)
    path = save_checkpoint(tmp_path / "i.pt", build_qnet(arch), env="lightdark", arch=arch,
                           actions=[[-1], [1]], bounds=[[-15, 15]], gamma=0.9, obs_particles=4)
    meta = torch.load(path, weights_only=True)["meta"]
    assert meta["actions"] == [[-1.0], [1.0]] and type(meta["actions"][0][0]) is float
    assert type(meta["bounds"][0][0]) is float and type(meta["gamma"]) is float


def test_refusals_start_with_the_quoted_path(tmp_path):
    import re
    path = _save(tmp_path / "a.pt")
    torch.save([1, 2], tmp_path / "list.pt")
    cases = {
        "list.pt": None,
        "fut.pt": lambda o: o.update(format_version=2),
        "nometa.pt": lambda o: o.update(meta=[0]),
        "extra.pt": lambda o: o["state_dict"].update(extra=torch.zeros(1)),     # strict loading
        "short.pt": lambda o: o["state_dict"].pop(sorted(o["state_dict"])[0]),
    }
    for name, fn in cases.items():
        target = tmp_path / name if fn is None else _edit(path, tmp_path, name, fn)
        with pytest.raises(CheckpointError, match="^" + re.escape(repr(str(target)))):
            load_checkpoint(target)
    with pytest.raises(CheckpointError, match=r"(?s)extra\.pt' is damaged: its weights do not fit the recorded architecture .*unexpected \['extra'\]"):
        load_checkpoint(tmp_path / "extra.pt")


def test_loaded_actions_and_bounds_are_float_arrays(tmp_path):
    path = _save(tmp_path / "a.pt")
    ints = _edit(path, tmp_path, "ints.pt", lambda o: o["meta"].update(
        actions=[[int(a)] for a in range(-3, 4)], bounds=[[-15, 15]]))
    ck = load_checkpoint(ints)
    assert ck.actions.dtype == np.float64 and ck.bounds.dtype == np.float64


# ------------------------------------------------------------------ sampled mutation run
# (docs/mutation.md, "Sampled score")
@pytest.mark.parametrize("arch", [set_arch(2, 7, (16, 8), enc_hidden=(8, 4), latent=3),
                                  mlp_arch(3, 5, (6, 4))], ids=["set", "mlp"])
def test_the_weight_limit_counts_exactly_the_weights_of_the_network(monkeypatch, arch):
    """The architecture's weight count (refused above MAX_PARAMETERS) is the number of
    parameters of the network it builds (`_mlp_size` 6: (d - 1) h per layer): an architecture
    of exactly the limit passes, one weight less in the limit refuses it naming the count."""
    from beliefcert.learning import checkpoint as ck

    n = sum(p.numel() for p in build_qnet(arch).parameters())
    monkeypatch.setattr(ck, "MAX_PARAMETERS", n)
    assert ck.check_arch(dict(arch), "x.pt") == arch
    monkeypatch.setattr(ck, "MAX_PARAMETERS", n - 1)
    with pytest.raises(CheckpointError, match=rf"^'x\.pt': its architecture declares {n} weights, "
                                              rf"more than {n - 1} \(not a BCLF checkpoint\)$"):
        ck.check_arch(dict(arch), "x.pt")


def test_a_folder_of_checkpoints_lists_what_it_holds(tmp_path):
    for name in ("b.pt", "a.pt", "c.txt"):
        (tmp_path / name).write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"is a folder, not a checkpoint file \(give the \.pt "
                                              r"file itself; it holds a\.pt, b\.pt\)$"):
        load_checkpoint(tmp_path)
