"""Per-episode JSON-lines streams (`beliefcert.stream`): written as episodes finish, resumed
after a kill to the same final result, truncated tails and foreign headers handled."""
import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

from beliefcert.errors import InvalidParameterError
from beliefcert.evaluate import episode_seed, evaluate
from beliefcert.io import FolderLockedError
from beliefcert.stream import EpisodeStream, StreamWarning

ENV = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"),
           MPLBACKEND="Agg")


def _lines(path):
    return Path(path).read_text().splitlines()


def _per(res):
    return res.to_json()["per_episode"]


@pytest.fixture(scope="module")
def long_reference():
    """An uninterrupted 12-episode evaluation (long enough to be killed midway)."""
    return evaluate("lightdark", "ref", episodes=12, seed=3)


@pytest.fixture(scope="module")
def reference():
    """An uninterrupted 5-episode Lightdark `ref` evaluation (seed 3)."""
    return evaluate("lightdark", "ref", episodes=5, seed=3)


def _wait_lines(path, n, proc, timeout=120):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            pytest.fail(f"the run ended before it was killed: {proc.communicate()}")
        if Path(path).exists() and len(_lines(path)) >= n:
            return
        time.sleep(0.05)
    pytest.fail("no stream lines appeared")


def test_stream_records_every_episode_and_resumes_identically(tmp_path, reference):
    f = tmp_path / "s.jsonl"
    res = evaluate("lightdark", "ref", episodes=5, seed=3, stream=f)
    assert _per(res) == _per(reference)
    lines = [json.loads(x) for x in _lines(f)]
    head, recs = lines[0], lines[1:]
    assert head["format"] == "beliefcert-episodes"
    assert head["config"]["seed"] == 3 and head["config"]["episodes"] == 5
    assert head["config"]["env"] == "lightdark" and "fingerprint" in head["config"]
    assert sorted(r["i"] for r in recs) == list(range(5))
    assert all(r["seed"] == episode_seed(3, r["i"]) for r in recs)
    # a rerun runs nothing: every episode (wall_time included) comes from the file
    again = evaluate("lightdark", "ref", episodes=5, seed=3, stream=f)
    walls = {r["i"]: r["metrics"]["wall_time"] for r in recs}
    assert [m.wall_time for m in again.per_episode] == [walls[i] for i in range(5)]
    assert _per(again) == _per(reference)
    assert len(_lines(f)) == 6


def test_killed_evaluation_resumes_from_its_stream(tmp_path, long_reference):
    reference = long_reference
    f, js = tmp_path / "k.jsonl", tmp_path / "k.json"
    cmd = [sys.executable, "-m", "beliefcert", "evaluate", "--env", "lightdark", "--episodes", "12",
           "--seed", "3", "--stream", str(f), "--quiet", "--json", str(js)]
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_lines(f, 3, proc)                  # header + 2 episodes
    proc.kill()
    proc.wait()
    kept = [json.loads(x) for x in _lines(f)[1:]]
    assert 2 <= len(kept) < 12 and not js.exists()
    done = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    out = json.loads(js.read_text())
    assert out["per_episode"] == _per(reference)
    assert out["success"] == reference.success
    # the episodes of the killed run were reused, not run again (their wall times are kept)
    final = {json.loads(x)["i"]: json.loads(x) for x in _lines(f)[1:]}
    assert len(final) == 12 and len(_lines(f)) == 13
    for r in kept:
        assert final[r["i"]] == r


def test_truncated_last_line_is_set_aside(tmp_path, reference):
    f = tmp_path / "t.jsonl"
    evaluate("lightdark", "ref", episodes=5, seed=3, stream=f)
    data = f.read_bytes()
    cut = data.rstrip(b"\n").rfind(b"\n") + 1
    f.write_bytes(data[:cut + 40])           # the last episode line half written
    with pytest.warns(StreamWarning, match="incomplete"):
        res = evaluate("lightdark", "ref", episodes=5, seed=3, stream=f)
    assert _per(res) == _per(reference)
    aside = tmp_path / "t.jsonl.truncated-1"
    assert aside.read_bytes() == data[cut:cut + 40]
    recs = [json.loads(x) for x in _lines(f)[1:]]
    assert sorted(r["i"] for r in recs) == list(range(5))


def test_foreign_header_is_refused_unless_restarted(tmp_path, reference):
    f = tmp_path / "f.jsonl"
    evaluate("lightdark", "ref", episodes=5, seed=4, stream=f)
    before = f.read_bytes()
    with pytest.raises(InvalidParameterError, match="another configuration.*seed"):
        evaluate("lightdark", "ref", episodes=5, seed=3, stream=f)
    assert f.read_bytes() == before                 # refused: nothing touched
    from beliefcert.cli import main
    assert main(["evaluate", "--env", "lightdark", "--episodes", "5", "--seed", "3",
                 "--stream", str(f), "--quiet"]) == 2
    with pytest.warns(StreamWarning, match="old-1"):
        res = evaluate("lightdark", "ref", episodes=5, seed=3, stream=f, restart_stream=True)
    assert _per(res) == _per(reference)
    assert (tmp_path / "f.jsonl.old-1").read_bytes() == before
    assert json.loads(_lines(f)[0])["config"]["seed"] == 3


@pytest.mark.parametrize("damage", ["seed", "index", "duplicate", "json", "header"])
def test_damaged_stream_lines_are_refused_by_line(tmp_path, damage):
    f = tmp_path / "d.jsonl"
    evaluate("lightdark", "ref", episodes=3, seed=3, stream=f)
    lines = _lines(f)
    rec = json.loads(lines[1])
    if damage == "seed":
        rec["seed"] += 1
        lines[1] = json.dumps(rec)
    elif damage == "index":
        rec["i"] = 3
        lines[1] = json.dumps(rec)
    elif damage == "duplicate":
        lines.insert(2, lines[1])
    elif damage == "json":
        lines[2] = "{not json"
    else:
        lines[0] = json.dumps({"hello": 1})
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(InvalidParameterError, match="line 1|line 2|line 3" if damage != "header"
                       else "not a beliefcert episode stream"):
        evaluate("lightdark", "ref", episodes=3, seed=3, stream=f)


def test_a_stream_in_use_is_locked(tmp_path):
    f = tmp_path / "l.jsonl"
    cfg = {"env": "x", "seed": 0, "episodes": 1}
    with EpisodeStream(f, cfg):
        with pytest.raises(FolderLockedError, match="in use"):
            EpisodeStream(f, cfg)
    with EpisodeStream(f, cfg) as again:            # released on close
        assert again.resumed == {}


def test_reproduce_killed_inside_a_cell_resumes_that_cell(tmp_path):
    """A reproduction killed in the middle of a cell keeps the cell's finished episodes in
    cells/<cell>.jsonl; the rerun reuses them and ends with the uninterrupted table."""
    only = ["lightdark ref u_ref"]
    ref_out = tmp_path / "ref"
    from beliefcert.experiments.runner import reproduce
    reproduce("table-comparison-ours", str(ref_out), episodes=12, seed=3, workers=1,
              only=only, echo=lambda s: None)
    cells = ref_out / "table-comparison-ours" / "cells"
    assert not list(cells.glob("*.jsonl"))          # removed once the cell is written

    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "beliefcert", "reproduce", "table-comparison-ours", "--episodes",
           "12", "--seed", "3", "--workers", "1", "--only", *only, "--out", str(out)]
    live = out / "table-comparison-ours" / "cells" / "lightdark_u_ref__e12_s3.jsonl"
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_lines(live, 3, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    kept = [json.loads(x) for x in _lines(live)[1:]]
    assert 2 <= len(kept) < 12
    done = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"{len(kept)} of 12 episodes done" in done.stderr     # resumed, not restarted
    got = json.loads((out / "table-comparison-ours.json").read_text())
    assert got == json.loads((ref_out / "table-comparison-ours.json").read_text())
    cell = "table-comparison-ours/cells/lightdark_u_ref__e12_s3.json"
    def stored(path):               # the cell without its wall time (a measurement, not a result)
        data = json.loads(path.read_text())
        data.pop("wall_s")
        return data
    assert stored(out / cell) == stored(ref_out / cell)
    assert (out / "table-comparison-ours.md").read_text() == \
        (ref_out / "table-comparison-ours.md").read_text()
    assert not live.exists()


_CFG = {"env": "x", "seed": 0, "episodes": 1}


def _other_stream_with_a_cut_tail(tmp_path) -> bytes:
    g = tmp_path / "other.jsonl"
    with EpisodeStream(g, dict(_CFG, seed=1)):
        pass
    return g.read_bytes() + b'{"i": 0, "seed": 12'


@pytest.mark.parametrize("content", [
    lambda tmp: json.dumps({"reach": 0.5, "per_episode": []}, indent=1).encode(),  # a --json result
    lambda tmp: b'{"reach": 0.5}',                         # one line, no newline at all
    lambda tmp: b"PK\x03\x04\x00\x00\x08\x00" * 64 + b"\nweights\x00\x01",   # a checkpoint (zip)
    _other_stream_with_a_cut_tail,                         # another configuration's stream
], ids=["json-result", "one-line", "binary", "other-config"])
def test_a_file_that_is_not_this_stream_is_refused_untouched(tmp_path, content):
    """A file handed to --stream by mistake is refused as it is: before the fix its last
    incomplete line was cut off (moved to .truncated-1) before the header was looked at, so a
    checkpoint or a --json result lost its tail, and a file without a newline was moved aside
    and replaced by a new stream."""
    f = tmp_path / "mistake.pt"
    data = content(tmp_path)
    f.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("error", StreamWarning)
        with pytest.raises(InvalidParameterError, match="not a beliefcert episode stream|another configuration"):
            EpisodeStream(f, _CFG)
    assert f.read_bytes() == data
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("mistake")) == ["mistake.pt"]


def test_a_header_cut_while_written_is_set_aside_and_written_again(tmp_path):
    f = tmp_path / "h.jsonl"
    with EpisodeStream(f, _CFG):
        pass
    header = f.read_bytes()
    f.write_bytes(header[:25])                       # killed while writing the header
    with pytest.warns(StreamWarning, match="incomplete"):
        with EpisodeStream(f, _CFG) as s:
            assert s.resumed == {}
    assert f.read_bytes() == header
    assert (tmp_path / "h.jsonl.truncated-1").read_bytes() == header[:25]
