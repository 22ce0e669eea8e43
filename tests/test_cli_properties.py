"""Property-based tests of the command line (hypothesis): random and hostile values for every
documented flag of simulate / evaluate / reproduce / analyze / train / bench give exit 0, or
exit 2 with one message -- never a traceback (exit 1 or an exception out of `main`), never a
hang (an alarm stops an example after `LIMIT_S` seconds).

Each example runs `beliefcert.cli.main` in-process on a tiny budget (Lightdark, horizon 0.4 s,
1-3 episodes).  The memory the guards see is capped at `MEMORY` so that "huge but would fit"
counts are refused like impossible ones instead of running for minutes.  Output names are
relative to a scratch folder.

The examples are derandomized (the same ones each run, so the suite is fast and stable); set
``BELIEFCERT_HUNT=N`` to draw N times as many, randomly, in a bug hunt.
"""
import contextlib
import io
import os
import signal
from pathlib import Path
from unittest import mock

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from beliefcert import resources
from beliefcert.cli import main

MEMORY = 64 * 2**20        #: what the resource guards see as available in these tests
LIMIT_S = 60               #: an example running longer than this is a hang

#: hostile values every flag is tried with (strings, as they come from a shell)
HOSTILE = ["nan", "NaN", "inf", "-inf", "-1", "0", "-0", "1.5", "1e3", "1e309", "", " ", "abc",
           "None", "[]", "0x10", "--", "=", "\t", "1e-300", "-1e-300", str(2**63), str(2**64),
           str(-2**63), "9" * 30, "1,5", "½", "ﾟ", "\x7f"]
hostile = st.one_of(st.sampled_from(HOSTILE), st.integers(-5, 5).map(str),
                    st.floats(-2, 2, allow_nan=False).map(repr),
                    st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"),
                            max_size=6))
#: counts that may be valid: small, negative, or beyond any memory (never "large but runnable")
counts = st.one_of(st.sampled_from(HOSTILE), st.integers(-3, 3).map(str))
#: output names, relative to the scratch folder (plus places nobody can write)
paths = st.one_of(
    st.sampled_from(["out.json", "x.xyz", "noext", "", ".", "..", "/", "sub/dir/f.png", "a.gif",
                     "p.svg", "a" * 300 + ".png", "/proc/x.png", "plain-file/x.json", "a-dir",
                     "a-dir/", "plain-file", "f\x00.png", "UPPER.PNG", ".png", "x.JSON"]),
    st.tuples(st.text(st.characters(whitelist_categories=("L", "N"), whitelist_characters="-_ ."),
                      min_size=1, max_size=8),
              st.sampled_from(["", ".png", ".gif", ".json", ".pdf", ".xyz"])).map("".join))

HUNT = int(os.environ.get("BELIEFCERT_HUNT", "0") or 0)
SETTINGS = dict(deadline=None, derandomize=not HUNT, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def examples(n: int) -> int:
    return n * max(1, HUNT)


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli-properties")
    (d / "plain-file").write_text("not a folder")
    (d / "a-dir").mkdir()
    return d


class Hang(Exception):
    pass


def _alarm(signum, frame):
    raise Hang(f"an example ran longer than {LIMIT_S} s")


def run(argv: list[str], scratch: Path) -> tuple[int, str]:
    """main(argv) in ``scratch``; returns (exit status, stderr) and checks the contract."""
    out, err = io.StringIO(), io.StringIO()
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(LIMIT_S)
    try:
        with contextlib.chdir(scratch), mock.patch.object(resources, "available_memory",
                                                          lambda: MEMORY), \
                contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as e:                 # argparse: a malformed flag
                assert e.code == 2, (argv, e.code, err.getvalue())
                event("argparse exit 2")
                return 2, err.getvalue()
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    text = err.getvalue()
    event(f"exit {code}")
    assert code in (0, 2), (argv, code, text)
    assert "Traceback" not in text, (argv, text)
    lines = [ln for ln in text.splitlines()
             if ln.strip() and not ln.startswith("beliefcert: warning:")]
    if code == 2:
        assert len(lines) == 1 and lines[0].startswith("beliefcert: error: "), (argv, text)
    else:
        assert lines == [], (argv, text)
    return code, text


BASE_SIM = ["--env", "lightdark", "--set", "horizon=0.4", "--particles", "200"]
#: flag -> (strategy of values, controller that accepts it)
SIM_FLAGS = {
    "--env": (st.one_of(hostile, st.sampled_from(["toy1d", "lightdark", "LIGHTDARK", "space-"])), "ref"),
    "--controller": (st.one_of(hostile, st.sampled_from(["ref", "ref+bcbf", "REF", "ref+"])), None),
    "--seed": (st.one_of(hostile, st.integers(-2**64, 2**64).map(str)), "ref"),
    "--particles": (counts, "ref"),
    "--set": (st.one_of(hostile, st.tuples(
        st.sampled_from(["horizon", "dt", "meas_period", "n_particles", "eps", "delta_l",
                         "u_high", "goal_center", "name", "bogus", "", "process_noise"]),
        hostile).map("=".join)), "ref"),
    "--bclf": (st.one_of(hostile, st.sampled_from(["finite", "asymptotic"])), "ref+bclf"),
    "--eta": (hostile, "ref+bclf"),
    "--c": (hostile, "ref+bclf"),
    "--delta-a-bar": (hostile, "ref+bcbf"),
    "--model": (paths, "ref+bclf"),
    "--opt": (st.one_of(hostile, st.tuples(st.sampled_from(["gamma", "delta_a", "bogus", ""]),
                                           hostile).map("=".join)), "ref+bcbf"),
    "--plot": (paths, "ref"),
    "--animate": (paths, "ref"),
    "--json": (paths, "ref"),
    "--record-particles": (counts, "ref"),
}


@settings(max_examples=examples(45), **SETTINGS)
@given(data=st.data())
def test_simulate_flags(scratch, data):
    flag = data.draw(st.sampled_from(sorted(SIM_FLAGS)), label="flag")
    values, controller = SIM_FLAGS[flag]
    value = data.draw(values, label="value")
    argv = ["simulate", *BASE_SIM]
    if controller is not None:
        argv += ["--controller", controller]
    if flag == "--animate":
        argv += ["--record-particles", "20"]
    run(argv + [f"{flag}={value}"], scratch)


EVAL_FLAGS = {
    "--episodes": counts, "--workers": counts, "--seed": st.one_of(hostile, st.integers(-9, 2**64).map(str)),
    "--particles": counts, "--json": paths, "--env": hostile, "--controller": hostile,
    "--set": st.tuples(st.sampled_from(["horizon", "dt", "n_particles", "bogus"]), hostile).map("=".join),
}


@settings(max_examples=examples(25), **SETTINGS)
@given(flag=st.sampled_from(sorted(EVAL_FLAGS)), data=st.data())
def test_evaluate_flags(scratch, flag, data):
    value = data.draw(EVAL_FLAGS[flag], label="value")
    argv = ["evaluate", "--env", "lightdark", "--controller", "ref", "--episodes", "2",
            "--set", "horizon=0.4", "--quiet", f"{flag}={value}"]
    run(argv, scratch)


@settings(max_examples=examples(20), **SETTINGS)
@given(name=st.one_of(hostile, st.sampled_from(["list", "table-", "fig-", "table-nope"])),
       flag=st.sampled_from(["--episodes", "--workers", "--seed", "--out", "--only"]),
       data=st.data())
def test_reproduce_flags(scratch, name, flag, data):
    value = data.draw(paths if flag == "--out" else hostile, label="value")
    code, _ = run(["reproduce", name, "--out", "rep", f"{flag}={value}"], scratch)
    if name == "list":
        assert code in (0, 2)


ANALYZE_FLAGS = {"--samples": counts, "--eta": hostile, "--c": hostile,
                 "--seed": st.one_of(hostile, st.integers(-9, 2**64).map(str)),
                 "--plot": paths, "--json": paths, "--model": paths}


@settings(max_examples=examples(16), **SETTINGS)
@given(flag=st.sampled_from(sorted(ANALYZE_FLAGS)), data=st.data())
def test_analyze_flags(scratch, flag, data):
    value = data.draw(ANALYZE_FLAGS[flag], label="value")
    run(["analyze", "two-particle", "--samples", "40", f"{flag}={value}"], scratch)


TRAIN_FLAGS = {"--steps": counts, "--seed": hostile, "--out": paths, "--work-dir": paths,
               "--guide": st.one_of(hostile, st.sampled_from(["none", "range-descent"])),
               "--guide-prob": hostile, "--env": hostile}


@settings(max_examples=examples(10), **SETTINGS)
@given(flag=st.sampled_from(sorted(TRAIN_FLAGS)), data=st.data())
def test_train_flags(scratch, flag, data):
    value = data.draw(TRAIN_FLAGS[flag], label="value")
    argv = ["train", "--env", "lightdark", "--steps", "3", "--out", "m.pt", "--work-dir",
            "run", "--quiet", f"{flag}={value}"]
    run(argv, scratch)


@settings(max_examples=examples(8), **SETTINGS)
@given(flag=st.sampled_from(["--only", "--json"]), data=st.data())
def test_bench_flags(scratch, flag, data):
    if flag == "--only":       # a valid name runs that benchmark, so keep to names that fail
        value = data.draw(st.one_of(st.sampled_from(["", " ", "nope", "--", "="]), st.text(max_size=4)
                                    .filter(lambda s: not s.strip() or s.strip()[0] not in "pbqe")))
        run(["bench", f"--only={value}"], scratch)
    else:
        value = data.draw(paths)
        run(["bench", "--only", "pf_step_space_N8000", f"--json={value}"], scratch)


#: planner flags; a valid huge --queries is a request for a long run, so counts stay small
NOT_INTEGERS = [h for h in HOSTILE if not h.lstrip("-").isdigit()]
PLANNER_FLAGS = {"--queries": st.one_of(st.sampled_from(NOT_INTEGERS), st.integers(-3, 12).map(str)),
                 "--depth": st.one_of(st.sampled_from(NOT_INTEGERS), st.integers(-3, 12).map(str)),
                 "--dt": hostile, "--ucb-c": hostile}


@settings(max_examples=examples(8), **SETTINGS)
@given(controller=st.sampled_from(["cpomcpow", "cpft-dpw"]),
       flag=st.sampled_from(sorted(PLANNER_FLAGS)), data=st.data())
def test_planner_flags(scratch, controller, flag, data):
    value = data.draw(PLANNER_FLAGS[flag], label="value")
    run(["simulate", "--env", "lightdark", "--controller", controller, "--queries", "4",
         "--depth", "3", "--set", "horizon=0.2", f"{flag}={value}"], scratch)
