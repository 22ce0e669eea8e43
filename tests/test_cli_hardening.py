"""One deterministic test per CLI / entry-point defect of issue 12 (fail before the work,
resource guards, seeds, argument types, clean interrupts)."""
import importlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import beliefcert as bc
from beliefcert import resources
from beliefcert.cli import main

EV = importlib.import_module("beliefcert.evaluate")   # (bc.evaluate is the function)


@pytest.fixture
def no_run(monkeypatch):
    """Make any episode or evaluation fail the test: the command must stop before the work."""
    def boom(*a, **k):
        raise AssertionError("the work started although an argument was invalid")

    monkeypatch.setattr(importlib.import_module("beliefcert.sim"), "simulate", boom)
    monkeypatch.setattr(EV, "evaluate", boom)


def _err(capsys) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err           # one message, never a traceback
    assert lines[0].startswith("beliefcert: error:"), err
    return lines[0]


def _unwritable(tmp_path) -> str:
    """A place nobody can write to, root included: below a regular file."""
    f = tmp_path / "plain-file"
    f.write_text("x")
    return str(f / "out.json")


# ------------------------------------------------------------ outputs checked before the work
def test_json_to_an_unwritable_place_fails_before_the_run(tmp_path, capsys, no_run):
    bad = _unwritable(tmp_path)
    assert main(["simulate", "--env", "lightdark", "--json", bad]) == 2
    assert "--json" in _err(capsys)
    assert main(["evaluate", "--env", "lightdark", "--episodes", "2", "--json", bad, "--quiet"]) == 2
    assert "not a folder" in _err(capsys)
    assert main(["simulate", "--env", "lightdark", "--json", "/proc/beliefcert-x.json"]) == 2
    assert "cannot create files" in _err(capsys)


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into a read-only folder")
def test_json_into_a_read_only_folder_fails_before_the_run(tmp_path, capsys, no_run):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert main(["simulate", "--env", "lightdark", "--json", str(ro / "x.json")]) == 2
        assert "not writable" in _err(capsys)
    finally:
        ro.chmod(0o700)


@pytest.mark.parametrize("flag", ["--plot", "--animate"])
def test_unsupported_plot_or_animation_format_fails_before_the_run(flag, tmp_path, capsys, no_run):
    target = tmp_path / "x.xyz"
    assert main(["simulate", "--env", "lightdark", flag, str(target)]) == 2
    msg = _err(capsys)
    assert "'.xyz'" in msg and (".gif" in msg) and not target.exists()


def test_animation_must_be_a_gif(tmp_path, capsys, no_run):
    assert main(["simulate", "--env", "lightdark", "--animate", str(tmp_path / "a.png")]) == 2
    assert "use one of .gif" in _err(capsys)


def test_plot_without_extension_is_refused_not_completed(tmp_path, capsys, no_run):
    target = tmp_path / "xnoext"
    assert main(["simulate", "--env", "lightdark", "--plot", str(target)]) == 2
    assert "no extension" in _err(capsys)
    assert not target.exists() and not (tmp_path / "xnoext.png").exists()


def test_plot_in_another_format_says_the_real_file_name(tmp_path, capsys):
    svg = tmp_path / "run.svg"
    assert main(["simulate", "--env", "toy1d", "--set", "horizon=0.5", "--plot", str(svg)]) == 0
    assert f"wrote {svg}\n" in capsys.readouterr().out
    assert svg.read_text()[:200].lstrip().startswith("<?xml")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.svg"]   # no temporary left


def test_plot_formats_are_what_matplotlib_writes():
    from matplotlib.figure import Figure

    from beliefcert.io import plot_formats

    mpl = {"." + e for e in Figure().canvas.get_supported_filetypes()}
    got = set(plot_formats())
    assert {".png", ".svg", ".pdf"} <= got <= mpl and ".xyz" not in got


def test_animate_without_particle_snapshots_fails_before_the_run(tmp_path, capsys, no_run):
    assert main(["simulate", "--env", "lightdark", "--animate", str(tmp_path / "a.gif"),
                 "--record-particles", "0"]) == 2
    assert "--record-particles" in _err(capsys)


def test_analyze_outputs_are_checked_before_the_model_is_loaded(tmp_path, capsys, monkeypatch):
    from beliefcert.learning import two_particle

    def boom(*a, **k):
        raise AssertionError("model loaded although the output is invalid")

    monkeypatch.setattr(two_particle.TwoParticleBCLF, "load", classmethod(boom))
    assert main(["analyze", "two-particle", "--plot", str(tmp_path / "w.xyz")]) == 2
    assert "'.xyz'" in _err(capsys)
    assert main(["analyze", "two-particle", "--json", _unwritable(tmp_path)]) == 2
    _err(capsys)
    with pytest.raises(bc.InvalidParameterError, match="plot"):     # the API checks too
        two_particle.analyze(plot=str(tmp_path / "noext"))


def test_bench_demo_train_outputs_are_checked_first(tmp_path, capsys, monkeypatch):
    import beliefcert.bench
    import beliefcert.learning.train

    def boom(*a, **k):
        raise AssertionError("ran although the output is invalid")

    monkeypatch.setattr(beliefcert.bench, "run", boom)
    monkeypatch.setattr(beliefcert.learning.train, "train", boom)
    a_file = tmp_path / "f"
    a_file.write_text("x")
    assert main(["bench", "--only", "pf_step", "--json", str(tmp_path)]) == 2   # a folder
    assert "is a folder" in _err(capsys)
    assert main(["bench", "--only", ""]) == 2                        # would select every benchmark
    assert "empty benchmark name" in _err(capsys)
    assert main(["demo", "--out", str(a_file)]) == 2
    assert "not a folder" in _err(capsys)
    assert main(["demo", "--out", str(tmp_path / "d"), "--controllers", "ref,nope"]) == 2
    assert "unknown controller 'nope'" in _err(capsys) and not (tmp_path / "d").exists()
    assert main(["train", "--env", "lightdark", "--out", str(tmp_path)]) == 2
    _err(capsys)
    assert main(["train", "--env", "lightdark", "--out", str(tmp_path / "m.pt"),
                 "--work-dir", str(a_file)]) == 2
    assert "--work-dir" in _err(capsys)


def test_an_os_error_after_the_preflight_is_one_line_not_a_traceback(tmp_path, capsys, monkeypatch):
    import beliefcert.cli

    def full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(beliefcert.cli, "atomic_write_text", full)
    assert main(["simulate", "--env", "toy1d", "--set", "horizon=0.2",
                 "--json", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["beliefcert: error: [Errno 28] No space left on device"]


# ------------------------------------------------------------ resource guards
def test_a_billion_particles_is_refused_at_once(capsys, monkeypatch):
    monkeypatch.setattr(resources, "available_memory", lambda: 16 * 10**9)   # any machine < 64 GB
    t0 = time.perf_counter()
    assert main(["simulate", "--env", "lightdark", "--particles", "1000000000"]) == 2
    assert time.perf_counter() - t0 < 10
    msg = _err(capsys)
    assert "needs about 64.00 GB of memory, but only 16.00 GB is available" in msg


def test_particle_guard_uses_the_available_memory(monkeypatch):
    p = bc.make("lightdark", horizon=0.3)
    need = resources.episode_bytes(p, 100_000, filtered=False)
    monkeypatch.setattr(resources, "available_memory", lambda: need - 1)
    with pytest.raises(bc.InvalidParameterError, match="100,000 particles needs about"):
        bc.simulate(p, "ref", n_particles=100_000)
    monkeypatch.setattr(resources, "available_memory", lambda: need + 1)
    assert bc.simulate(p, "ref", n_particles=100_000).metrics.duration > 0


def test_episode_count_beyond_memory_is_refused_without_building_seeds(capsys):
    import tracemalloc

    tracemalloc.start()
    t0 = time.perf_counter()
    assert main(["evaluate", "--env", "lightdark", "--episodes", str(10**12), "--quiet"]) == 2
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert time.perf_counter() - t0 < 10 and peak < 50e6
    msg = _err(capsys)
    assert "1,000,000,000,000 episodes" in msg and "available" in msg


def test_workers_are_capped_with_one_warning(capsys, monkeypatch):
    ev = EV
    started = []
    real = ev.ProcessPoolExecutor

    def recording(*a, **k):
        started.append(k["max_workers"])
        return real(*a, **k)

    monkeypatch.setattr(ev, "ProcessPoolExecutor", recording)
    monkeypatch.setattr(resources, "usable_cores", lambda: 2)
    assert main(["evaluate", "--env", "lightdark", "--episodes", "3", "--workers", "1000",
                 "--set", "horizon=0.5", "--quiet"]) == 0
    assert started == [3]                          # min(1000, 4 x 2 cores, 3 episodes)
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert err == ["beliefcert: warning: workers=1000 capped at 3 (at most 4 per core on 2 "
                   "usable core(s), and no more than the 3 episode(s))"]


# ------------------------------------------------------------ seeds and counts
@pytest.mark.parametrize("seed", ["-1", str(2**63), str(10**30)])
def test_bad_seed_exits_2_with_the_valid_range(seed, capsys, no_run):
    assert main(["simulate", "--env", "lightdark", "--seed", seed]) == 2
    assert "--seed must be an integer in [0, 9223372036854775807]" in _err(capsys)
    assert main(["evaluate", "--env", "lightdark", "--seed", seed, "--episodes", "2"]) == 2
    _err(capsys)


def test_the_largest_seed_is_accepted():
    tr = bc.simulate(bc.make("toy1d", horizon=0.2), "ref", seed=2**63 - 1)
    assert tr.metrics.seed == 2**63 - 1


@pytest.mark.parametrize("seed", [1.5, -1, True, "x", None, 2**63])
def test_api_refuses_non_integer_or_negative_seeds(seed):
    p = bc.make("toy1d", horizon=0.2)
    with pytest.raises(bc.InvalidParameterError, match="seed"):
        bc.simulate(p, "ref", seed=seed)
    with pytest.raises(bc.InvalidParameterError, match="seed"):
        bc.evaluate("toy1d", "ref", episodes=1, seed=seed)
    with pytest.raises(bc.InvalidParameterError, match="seed"):
        bc.episode_seeds(seed, 2)


def test_an_integral_float_seed_is_that_integer_not_a_truncation():
    p = bc.make("toy1d", horizon=0.5)
    a, b = bc.simulate(p, "ref", seed=3.0), bc.simulate(p, "ref", seed=3)
    assert a.metrics.seed == 3 and np.array_equal(a.x_fine, b.x_fine)


def test_analyze_samples_zero_is_a_clear_error(capsys):
    assert main(["analyze", "two-particle", "--samples", "0"]) == 2
    assert "--samples must be an integer >= 1, got 0" in _err(capsys)
    from beliefcert.learning.two_particle import analyze
    for kw, field in [({"n": 0}, "samples"), ({"eta": 0.0}, "eta"), ({"c": 1.5}, "c"),
                      ({"seed": -3}, "seed"), ({"n": 10**12}, "memory")]:
        with pytest.raises(bc.InvalidParameterError, match=field):
            analyze(**kw)


@pytest.mark.parametrize("argv, needle", [
    (["evaluate", "--env", "lightdark", "--workers", "0"], "--workers must be an integer >= 1"),
    (["evaluate", "--env", "lightdark", "--episodes", "-3"], "--episodes must be an integer >= 1"),
    (["simulate", "--env", "lightdark", "--particles", "0"], "--particles must be an integer >= 1"),
    (["simulate", "--env", "lightdark", "--record-particles", "-1"], "--record-particles"),
    (["reproduce", "table-comparison", "--episodes", "0"], "--episodes must be an integer >= 1"),
    (["demo", "--workers", "-1"], "--workers"),
    (["train", "--env", "lightdark", "--steps", "0"], "--steps"),
    (["simulate", "--env", "lightdark", "--set", "name=foo"], "cannot be overridden"),
])
def test_bad_counts_exit_2_before_the_work(argv, needle, capsys, no_run):
    assert main(argv) == 2
    assert needle in _err(capsys)


@pytest.mark.parametrize("argv", [
    ["simulate", "--env", "lightdark", "--controller", "ref+bclf", "--eta", "nan"],
    ["simulate", "--env", "lightdark", "--controller", "ref+bcbf", "--delta-a-bar", "inf"],
    ["train", "--env", "lightdark", "--guide-prob", "nan"],
    ["analyze", "two-particle", "--eta", "-inf"],
    ["simulate", "--env", "lightdark", "--seed", "1.5"],
    ["simulate", "--env", "lightdark", "--seed=--"],     # argparse would hand on [] unchecked
    ["simulate", "--env=--"],
    ["simulate", "--env", "lightdark", "--controller", "ref+bclf", "--model", "m\x00.pt"],
])
def test_non_finite_or_non_integer_flags_are_parse_errors(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert "Traceback" not in capsys.readouterr().err


# ------------------------------------------------------------ argument types of the API
def test_simulate_refuses_a_missing_or_wrong_controller():
    p = bc.make("lightdark")
    for bad in (None, 3, object(), ["ref"]):
        with pytest.raises(bc.InvalidParameterError, match="controller name .* or a .*ControlStack"):
            bc.simulate(p, bad)
    with pytest.raises(bc.InvalidParameterError, match="ReachAvoidProblem"):
        bc.simulate("lightdark", "ref")


def test_simulate_refuses_bad_counts_and_options():
    from beliefcert.control.types import ControlStack

    p = bc.make("lightdark", horizon=0.2)
    for kw, field in [({"n_particles": 0}, "n_particles"), ({"n_particles": 2.5}, "n_particles"),
                      ({"record_particles": -1}, "record_particles"),
                      ({"controller_options": "eta=1"}, "controller_options")]:
        with pytest.raises(bc.InvalidParameterError, match=field):
            bc.simulate(p, "ref", **kw)
    with pytest.raises(bc.InvalidParameterError, match="already built"):
        bc.simulate(p, ControlStack(name="ref"), controller_options={"eta": 1.0})


# ------------------------------------------------------------ clean interrupts
def _children(pid: int) -> set[int]:
    out = set()
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for t in tasks:
        try:
            out |= {int(c) for c in Path(f"/proc/{pid}/task/{t}/children").read_text().split()}
        except OSError:
            pass
    return out


def _running(pid: int) -> bool:
    """The process exists and is not a zombie (an exited child not yet reaped by init)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _interrupt_once_workers_run(args: list, delay: float) -> tuple[int, str, set]:
    """Start ``beliefcert ARGS`` in its own process group, wait until two workers exist and
    ``delay`` more seconds, send SIGINT to the group (what Ctrl-C does); returns the exit
    status, stderr and the worker pids seen."""
    env = dict(os.environ, PYTHONPATH=str(Path(bc.__file__).parents[1]))
    proc = subprocess.Popen([sys.executable, "-m", "beliefcert", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True, env=env)
    seen: set[int] = set()
    try:
        t0 = time.time()
        while len(seen) < 2 and time.time() - t0 < 60 and proc.poll() is None:
            seen |= _children(proc.pid)
            time.sleep(0.02)
        time.sleep(delay)
        seen |= _children(proc.pid)
        assert proc.poll() is None, "the run ended before it could be interrupted"
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    return proc.returncode, err.decode(), seen


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs /proc")
@pytest.mark.parametrize("controller, delay", [
    ("ref", 0.5),     # while both workers run episodes
    ("ours", 0.2),    # while the workers start (their initializer imports torch, ~1 s): the
])                    # case that printed ~70-150 lines of worker tracebacks before
def test_ctrl_c_with_workers_prints_one_line_and_leaves_no_worker(controller, delay):
    rc, err, seen = _interrupt_once_workers_run(
        ["evaluate", "--env", "lightdark", "--controller", controller, "--episodes", "400",
         "--workers", "2", "--quiet"], delay)
    assert rc == 130
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines == ["interrupted"], err
    assert len(seen) >= 2                          # the workers had started
    time.sleep(0.2)
    assert [c for c in seen if _running(c)] == []


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs /proc")
def test_ctrl_c_during_reproduce_prints_one_line_besides_progress(tmp_path):
    import re

    rc, err, seen = _interrupt_once_workers_run(
        ["reproduce", "table-comparison", "--episodes", "400", "--workers", "2", "--only",
         "u_ref", "--out", str(tmp_path / "rep")], 0.5)
    assert rc == 130
    progress = re.compile(r"\d+/\d+ \[")                 # tqdm's "12/400 [00:01<...]"
    lines = [ln for ln in re.split(r"[\r\n]", err) if ln.strip() and not progress.search(ln)]
    assert lines == ["interrupted"], err
    assert len(seen) >= 2
    time.sleep(0.2)
    assert [c for c in seen if _running(c)] == []


def test_workers_ignore_sigint_and_the_parent_terminates_them_on_interrupt(monkeypatch):
    """In-process: a KeyboardInterrupt in the parent's collection loop cancels the queue and
    terminates every worker; the interrupt is re-raised."""
    ev = EV
    pools = []
    real = ev.ProcessPoolExecutor

    def recording(*a, **k):
        pools.append(real(*a, **k))
        return pools[-1]

    monkeypatch.setattr(ev, "ProcessPoolExecutor", recording)
    seen = []

    def collect_then_interrupt(results):
        seen.extend(pools[0]._processes.values())
        assert len(results) >= 1
        raise KeyboardInterrupt

    init = ("lightdark", {"horizon": 0.3}, "ref", {}, None, 0)
    t0 = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        ev._run_pool(2, 400, init, collect_then_interrupt)
    assert time.perf_counter() - t0 < 20           # did not run the other 390-odd episodes
    assert len(seen) == 2 and not any(p.is_alive() for p in seen)
    assert all(p.exitcode is not None for p in seen)


class _HalfBuilt:
    """Like a progress bar hit by Ctrl-C inside its constructor: ``__del__`` needs an attribute
    ``__init__`` never set (seen in CI: tqdm's ``'tqdm_asyncio' object has no attribute 'pos'``)."""

    def __init__(self):
        raise KeyboardInterrupt

    def __del__(self):
        abs(self.pos)


def test_ctrl_c_inside_a_constructor_prints_no_unraisable_traceback(capsys, monkeypatch):
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", seen.append)
    cli = importlib.import_module("beliefcert.cli")
    monkeypatch.setattr(cli, "_check_args", lambda args: _HalfBuilt())
    assert cli.main(["list"]) == 130
    assert capsys.readouterr().err == "interrupted\n"
    assert seen == []                                   # the half-built object's error was dropped
    assert sys.unraisablehook == seen.append            # and the caller's hook is back
    class _Later:
        def __del__(self):
            raise RuntimeError("after the interrupt")
    _Later()
    assert len(seen) == 1                               # later errors reach the caller's hook again
