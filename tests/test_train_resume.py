"""Exact resume of BCLF training: killed (SIGKILL) or interrupted (SIGINT) runs continue to
the very weights of an uninterrupted run, and every save leaves a complete state.

The runs are tiny (Lightdark at dt = 0.1, a 16-wide network, 100 particles) but go through
the whole machinery: epsilon-greedy and warm-up exploration (numpy global RNG), replay
sampling, target syncs, Adam, mid-episode environment state, Monitor counters, periodic
greedy evaluations, and for the variants n-step returns (NStepReplayBuffer), the Antenna guide
(GuidedDiscrete's two generators) and the two-particle system.
"""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import beliefcert
from beliefcert.errors import CheckpointError
from beliefcert.learning import resume_state
from beliefcert.learning.train import train

SRC = str(Path(beliefcert.__file__).resolve().parents[1])

#: the fault-test run: 240 steps, a save every 30 (mid-episode: Lightdark episodes are <= 50
#: decisions), an evaluation every 60
BASE = dict(env="lightdark", seed=5, steps=240, learning_starts=40, train_particles=100,
            obs_particles=8, head_hidden=(16, 16), enc_hidden=(8,), latent=4, buffer_size=500,
            batch_size=16, target_update_interval=40, eval_every=60, eval_episodes=1,
            checkpoint_every=30, log_every=0, env_overrides={"dt": 0.1})


def _run(work, out, *, resume=False, log=None, **changes):
    kw = dict(BASE, **changes)
    env = kw.pop("env")
    return train(env, out=out, work_dir=work, resume=resume, progress=log is not None,
                 log=log, **kw)


def _weights(path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


def _assert_same_weights(a, b):
    wa, wb = _weights(a), _weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), f"tensor {k} differs after resume"


def _assert_same_state(dir_a, dir_b):
    """The final resume states agree in every array and counter (timing fields aside)."""
    sa, sb = resume_state.read(dir_a), resume_state.read(dir_b)
    assert sa.arrays.keys() == sb.arrays.keys()
    for k in sa.arrays:
        assert np.array_equal(sa.arrays[k], sb.arrays[k]), f"array {k} differs after resume"
    for part in ("sb3", "rng", "replay", "env", "vec_env"):
        a, b = dict(sa.meta[part]), dict(sb.meta[part])
        for d in (a, b):
            d.pop("ep_info_buffer", None)            # holds wall-clock episode times
        assert a == b, f"state.json {part!r} differs after resume"
    assert [e["r"] for e in sa.meta["sb3"]["ep_info_buffer"]] == \
        [e["r"] for e in sb.meta["sb3"]["ep_info_buffer"]]
    for key in ("rewards", "episode_returns", "episode_lengths", "total_steps", "episode_count"):
        assert sa.meta["monitor"].get(key) == sb.meta["monitor"].get(key)
    strip = lambda evs: [{k: v for k, v in e.items() if k != "wall_time_s"} for e in evs]
    assert strip(sa.run["record"]["evaluations"]) == strip(sb.run["record"]["evaluations"])
    assert sa.run["progress"] == sb.run["progress"]
    assert sb.run["record"]["sessions"] > sa.run["record"]["sessions"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run of BASE."""
    d = tmp_path_factory.mktemp("reference")
    res = _run(d / "work", d / "ref.pt")
    assert res.steps == BASE["steps"]
    return d, res


def _start(tmp_path, work, out, resume):
    """BASE in a subprocess (exit 130 on KeyboardInterrupt), paced at >= 10 ms per step by its
    log function (logging settings do not change what is trained), so that the 30 steps
    between two saves take >= 0.3 s and a kill up to 0.4 s after a save always lands before
    the run could finish, however fast or idle the machine is."""
    spec = dict(BASE, work_dir=str(work), out=str(out), resume=resume, progress=True, log_every=1)
    script = tmp_path / "run_train.py"
    script.write_text(
        "import json, sys, time\n"
        "from beliefcert.learning.train import train\n"
        "kw = json.loads(sys.argv[1]); env = kw.pop('env')\n"
        "for k in ('head_hidden', 'enc_hidden'):\n"
        "    kw[k] = tuple(kw[k])\n"
        "try:\n"
        "    train(env, log=lambda line: time.sleep(0.01), **kw)\n"
        "except KeyboardInterrupt:\n"
        "    sys.exit(130)\n")
    env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, str(script), json.dumps(spec)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _saved_step(work) -> int:
    try:
        return json.loads((work / resume_state.STATE_FILE).read_text())["sb3"]["num_timesteps"]
    except (OSError, ValueError, KeyError):
        return -1


def _wait_for_save(proc, work, after: int, timeout: float = 120.0) -> int:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        step = _saved_step(work)
        if step > after:
            return step
        if proc.poll() is not None:
            pytest.fail(f"training subprocess ended before a save (rc {proc.returncode}):\n"
                        f"{proc.stdout.read()}")
        time.sleep(0.02)
    proc.kill()
    pytest.fail("no resume state appeared in time")


def test_sigkill_at_random_points_then_resume_gives_identical_weights(tmp_path, reference):
    ref_dir, ref = reference
    work, out = tmp_path / "work", tmp_path / "killed.pt"
    rng = random.Random(12)                      # the kill points: seeded random delays
    resumed_from, last = [], 0
    for attempt in range(2):
        proc = _start(tmp_path, work, out, resume=attempt > 0)
        last = _wait_for_save(proc, work, last)
        time.sleep(rng.uniform(0.0, 0.4))        # past the save: mid-step, mid-save, mid-eval
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
        assert proc.returncode == -signal.SIGKILL
        state = resume_state.read(work)          # a complete state survived the kill
        assert state is not None and state.step < BASE["steps"]
        resumed_from.append((state.step, state.meta["env"]["k"]))
        last = state.step
    assert any(k > 0 for _, k in resumed_from), f"no mid-episode resume point: {resumed_from}"
    res = _run(work, out, resume=True)
    assert res.steps == ref.steps == BASE["steps"]
    _assert_same_weights(ref.path, res.path)
    from beliefcert.learning.checkpoint import load_checkpoint
    assert load_checkpoint(res.path).training["steps"] == load_checkpoint(ref.path).training["steps"]
    _assert_same_state(ref_dir / "work", work)
    rec = json.loads((work / resume_state.RECORD_FILE).read_text())
    assert rec["sessions"] == 3 and [e["step"] for e in rec["evaluations"]] == [60, 120, 180, 240]


def test_sigint_saves_at_the_next_step_and_resume_gives_identical_weights(tmp_path, reference):
    ref_dir, ref = reference
    work, out = tmp_path / "work", tmp_path / "int.pt"
    proc = _start(tmp_path, work, out, resume=False)
    first = _wait_for_save(proc, work, 0)
    time.sleep(random.Random(3).uniform(0.05, 0.3))
    assert proc.poll() is None
    os.kill(proc.pid, signal.SIGINT)
    text, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, text
    state = resume_state.read(work)
    # saved on the interrupt (a rollout boundary, train_freq = 4), not at the last periodic save
    assert state.step >= first and state.step % 4 == 0 and state.step < BASE["steps"]
    res = _run(work, out, resume=True)
    _assert_same_weights(ref.path, res.path)
    _assert_same_state(ref_dir / "work", work)


def _interrupt_at(step: int):
    """A log function that sends this process SIGINT when the run first logs a step >= ``step``
    (a batched run logs multiples of its n_envs)."""
    sent = []

    def log(line: str) -> None:
        words = line.split()
        if not sent and len(words) > 3 and words[2] == "step" and int(words[3].split("/")[0]) >= step:
            sent.append(True)
            os.kill(os.getpid(), signal.SIGINT)
    return log


@pytest.mark.parametrize("variant", [
    # a 64-transition buffer: full and wrapped around when interrupted (n-step windows cross pos)
    pytest.param(dict(n_steps=3, steps=150, eval_every=0, buffer_size=64), id="n-step-full-buffer"),
    pytest.param(dict(env="antenna", guide="range-descent", n_steps=3, steps=120, eval_every=0,
                      checkpoint_every=40, env_overrides={}), id="antenna-guide"),
    # still exploring when interrupted (eps ~ 0.66): the first resumed action depends on the
    # restored exploration rate
    pytest.param(dict(env="two-particle", steps=200, env_overrides=None,
                      eval_every=50, eval_episodes=2, exploration_fraction=1.0,
                      exploration_final_eps=0.5), id="two-particle-exploring"),
    # batched environments (BatchedBeliefEnv in VecMonitor): mid-episode beliefs of every
    # sub-environment, 4 envs -> 1 update per vector step (train_freq 4), n-step returns
    pytest.param(dict(n_envs=4, n_steps=3, steps=200, eval_every=0), id="vec-lightdark"),
    # the guide's cycle over 3 sub-environments (3 updates every 4 vector steps)
    pytest.param(dict(env="antenna", guide="range-descent", n_envs=3, n_steps=3, steps=120,
                      eval_every=0, checkpoint_every=40, env_overrides={}), id="vec-antenna-guide"),
])
def test_interrupted_variants_resume_exactly(tmp_path, variant):
    """n-step returns, the guided Antenna run and the two-particle system, interrupted in
    process (SIGINT from the log at a step that is not a save point) and resumed."""
    changes = dict(variant, log_every=1)
    ref = _run(tmp_path / "a", tmp_path / "a.pt", log=lambda s: None, **changes)
    stop = 2 * changes["steps"] // 3 + 1
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path / "b", tmp_path / "b.pt", log=_interrupt_at(stop), **changes)
    state = resume_state.read(tmp_path / "b")
    assert stop <= state.step < changes["steps"]
    assert state.meta["sb3"]["num_timesteps"] > state.meta["sb3"]["n_updates"] > 0
    if changes.get("guide"):
        assert state.meta["rng"]["guide"] is not None
    if changes.get("n_envs", 1) > 1:
        assert state.meta["env"]["kind"] == "batched-belief"
        assert state.meta["env"]["n_envs"] == changes["n_envs"]
        assert any(k > 0 for k in state.meta["env"]["k"])          # mid-episode beliefs
    if changes.get("buffer_size") == 64:
        assert state.meta["replay"]["full"] and state.meta["replay"]["pos"] > 0
    res = _run(tmp_path / "b", tmp_path / "b.pt", resume=True, log=lambda s: None, **changes)
    assert res.steps == ref.steps
    _assert_same_weights(ref.path, res.path)
    _assert_same_state(tmp_path / "a", tmp_path / "b")


def test_a_save_that_dies_before_state_json_leaves_the_previous_state(tmp_path, monkeypatch):
    """Data files are written under fresh names first; state.json is replaced last."""
    work = tmp_path / "work"
    _run(work, tmp_path / "x.pt", steps=60, eval_every=0)
    before = (work / resume_state.STATE_FILE).read_bytes()
    old = resume_state.read(work)

    def die(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(resume_state, "atomic_write_json", die)
    with pytest.raises(KeyboardInterrupt):
        _run(work, tmp_path / "x.pt", steps=90, eval_every=0, resume=True)
    monkeypatch.undo()
    assert (work / resume_state.STATE_FILE).read_bytes() == before
    again = resume_state.read(work)
    assert again.step == old.step == 60
    assert len(list(work.glob("tensors-*.pt"))) == 2          # the orphan of the failed save
    res = _run(work, tmp_path / "x.pt", steps=90, eval_every=0, resume=True)
    assert len(list(work.glob("tensors-*.pt"))) == 1
    assert resume_state.read(work).step == res.steps >= 90


def test_resume_with_nothing_to_resume_starts_fresh_and_says_so(tmp_path):
    lines = []
    res = _run(tmp_path / "empty", tmp_path / "e.pt", resume=True, steps=40, eval_every=0,
               checkpoint_every=0, log=lines.append)
    assert res.steps == 40
    assert any("nothing to resume" in s for s in lines)


def test_resume_refuses_other_learning_settings_or_seed(tmp_path):
    work = tmp_path / "work"
    _run(work, tmp_path / "x.pt", steps=40, eval_every=0)
    with pytest.raises(beliefcert.InvalidParameterError, match="learning_rate .recorded 0.0005"):
        _run(work, tmp_path / "x.pt", steps=80, resume=True, learning_rate=1e-3)
    with pytest.raises(beliefcert.InvalidParameterError, match="seed 5, not 6"):
        _run(work, tmp_path / "x.pt", steps=80, resume=True, seed=6)
    with pytest.raises(CheckpointError, match="run of 'lightdark', not 'antenna'"):
        _run(work, tmp_path / "x.pt", steps=80, resume=True, env="antenna")
    # what is logged / evaluated / saved may change, and steps extends the run
    res = _run(work, tmp_path / "x.pt", steps=80, resume=True, eval_every=40, log_every=0)
    assert res.steps == 80 and [e["step"] for e in res.evaluations] == [80]


def test_a_run_folder_in_use_is_refused(tmp_path):
    from beliefcert.io import FolderLock, FolderLockedError

    with FolderLock(tmp_path / "work"):
        with pytest.raises(FolderLockedError, match="in use"):
            _run(tmp_path / "work", tmp_path / "x.pt", steps=10)


@pytest.mark.parametrize("bad, field", [
    (dict(gamma=1.0), "gamma"), (dict(learning_rate=float("nan")), "learning_rate"),
    (dict(buffer_size=0), "buffer_size"), (dict(n_steps=0), "n_steps"),
    (dict(exploration_fraction=1.5), "exploration_fraction"), (dict(head_hidden=()), "head_hidden"),
    (dict(enc_hidden=(8, -1)), "enc_hidden width"), (dict(obs_particles=0), "obs_particles"),
    (dict(checkpoint_every=-5), "checkpoint_every"), (dict(seed=-1), "seed"),
    (dict(save_replay="yes"), "save_replay"), (dict(out="model.txt"), "unsupported format"),
])
def test_bad_training_settings_are_refused_before_any_work(tmp_path, bad, field):
    kw = dict(steps=10, out=tmp_path / "x.pt", work_dir=tmp_path / "work")
    kw.update(bad)
    with pytest.raises(beliefcert.InvalidParameterError, match=field):
        train("lightdark", progress=False, **kw)
    assert not (tmp_path / "work").exists()


def test_resume_without_a_saved_replay_buffer_says_it_is_not_exact(tmp_path):
    work = tmp_path / "work"
    _run(work, tmp_path / "x.pt", steps=60, eval_every=0, save_replay=False)
    state = resume_state.read(work)
    assert not state.meta["replay"]["saved"]
    assert not any(k.startswith("replay.") for k in state.arrays)
    lines = []
    res = _run(work, tmp_path / "x.pt", steps=80, eval_every=0, save_replay=False, resume=True,
               log=lines.append)
    assert res.steps == 80
    assert any("no replay buffer" in s and "differs from an uninterrupted run" in s for s in lines)
