"""Fault test of `beliefcert reproduce`: killed at random moments, resumed, identical (issue 12).

The CLI runs in a subprocess on two cheap cells of the real table-comparison-ours (Lightdark,
u_ref and u_ref+BCBF, 4 episodes each).  It is interrupted with SIGKILL and SIGINT at
seeded-random moments (several times into the same folder), then rerun to completion.  After
every interruption every file in the folder is complete (parses), apart from the hidden
temporary files of a write that was cut short; after the final run those are gone, and the
table and every cell's per-episode records equal those of an uninterrupted run.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
TABLE = "table-comparison-ours"
ONLY = ["lightdark ref u_ref", "lightdark ref+bcbf"]
TEMP = re.compile(r"^\..+\.tmp(\.[A-Za-z0-9]+)?$")
pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO / "src") + os.pathsep + env.get("PYTHONPATH", "")
    env["MPLBACKEND"] = "Agg"
    return env


def _cmd(out: Path) -> list[str]:
    return [sys.executable, "-m", "beliefcert", "reproduce", TABLE, "--episodes", "4",
            "--workers", "1", "--only", *ONLY, "--out", str(out)]


def _run(out: Path) -> subprocess.CompletedProcess:
    proc = subprocess.run(_cmd(out), capture_output=True, text=True, timeout=300, env=_env())
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _interrupt(out: Path, sig: int, delay: float) -> int:
    proc = subprocess.Popen(_cmd(out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=_env())
    try:
        proc.wait(timeout=delay)
    except subprocess.TimeoutExpired:
        proc.send_signal(sig)
    return proc.wait(timeout=120)


def _files(out: Path) -> list[Path]:
    return sorted(p for p in out.rglob("*") if p.is_file())


def _check_complete(out: Path, *, temps_allowed: bool) -> None:
    """Every file parses: JSON as strict JSON, Markdown as a whole table; the lock is a pid."""
    for p in _files(out):
        if TEMP.match(p.name):
            assert temps_allowed, f"temporary file left after a full run: {p}"
            continue
        text = p.read_text(encoding="utf-8")
        if p.name == ".lock":
            assert re.fullmatch(r"(pid \d+\n)?", text), text
        elif p.suffix == ".json":
            json.loads(text, parse_constant=lambda c: pytest.fail(f"{p}: {c} in JSON"))
        elif p.suffix == ".md":
            assert text.startswith("**") and text.endswith("|\n"), p
        elif p.suffix == ".jsonl":      # the episode stream of a cell cut short (issue 11)
            assert temps_allowed, f"episode stream left after a full run: {p}"
            for line in text.split("\n")[:-1]:         # complete lines parse; a last
                json.loads(line)                         # line cut by SIGKILL may not
        elif re.search(r"\.jsonl\.truncated-\d+$", p.name):
            continue                    # a cut-off last stream line, set aside by a rerun
        else:
            pytest.fail(f"unexpected file {p}")


def _outcome(out: Path) -> tuple[dict, dict]:
    table = json.loads((out / f"{TABLE}.json").read_text())
    cells = {p.name: json.loads(p.read_text())["result"]["per_episode"]
             for p in (out / TABLE / "cells").glob("*.json")}
    return table, cells


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    # a first run fills the compile caches (numba, geometry kernels): on a fresh machine it is
    # several times slower than the runs the test interrupts, whose delays are drawn as
    # fractions of ``wall``, so ``wall`` is timed on a second, warm run
    _run(tmp_path_factory.mktemp("warm"))
    out = tmp_path_factory.mktemp("clean")
    t0 = time.monotonic()
    _run(out)
    wall = time.monotonic() - t0
    _check_complete(out, temps_allowed=False)
    table, cells = _outcome(out)
    assert [r["label"] for r in table["rows"]] == ["u_ref", "u_ref+BCBF"] and len(cells) == 2
    assert all(len(v) == 4 for v in cells.values())
    return table, cells, wall, (out / f"{TABLE}.md").read_text()


def test_killed_and_interrupted_runs_resume_to_the_uninterrupted_result(uninterrupted, tmp_path):
    table, cells, wall, md = uninterrupted
    rng = np.random.default_rng(1000)
    out = tmp_path / "out"
    sigs = [signal.SIGKILL, signal.SIGINT, signal.SIGKILL, signal.SIGINT]
    codes = []
    for sig in rng.permutation(sigs):
        delay = float(rng.uniform(0.3, 1.05) * wall)          # anywhere in the run
        codes.append(_interrupt(out, int(sig), delay))
        assert codes[-1] in (0, 130, -signal.SIGKILL, -signal.SIGINT), codes
        if out.exists():
            _check_complete(out, temps_allowed=True)
        if codes[-1] == 0:          # finished before the signal (a quieter moment): start the
            shutil.rmtree(out)      # folder over, so that the next signal lands mid-run
    assert any(rc != 0 for rc in codes), codes                # some run was cut short
    _run(out)
    _check_complete(out, temps_allowed=False)
    got_table, got_cells = _outcome(out)
    assert got_table == table
    assert got_cells == cells
    assert (out / f"{TABLE}.md").read_text() == md


def test_sigint_prints_one_line_exits_130_and_keeps_the_finished_cell(uninterrupted, tmp_path):
    out = tmp_path / "out"
    first = out / TABLE / "cells" / "lightdark_u_ref__e4_s0.json"
    proc = subprocess.Popen(_cmd(out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env())
    deadline = time.monotonic() + 120
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr[-3000:]
    assert "Traceback" not in stderr
    # progress bars (tqdm, on stderr) aside, at most a couple of lines
    text = re.sub(r"\S+/\S+: +\d+%\|[^|]*\| *\d+/\d+ \[[^\]]*\]", "\n", stderr)
    lines = [ln for ln in re.split(r"[\r\n]+", text) if ln.strip()]
    assert 1 <= len(lines) <= 2, lines
    assert "interrupted" in lines[-1]
    _check_complete(out, temps_allowed=True)
    assert json.loads(first.read_text())["result"]["per_episode"] == uninterrupted[1][first.name]
    proc = _run(out)                                        # the finished cell is reused
    assert re.search(r"lightdark +u_ref +\(cached\)", proc.stdout)
    assert _outcome(out) == (uninterrupted[0], uninterrupted[1])
