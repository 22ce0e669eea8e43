"""`beliefcert reproduce` against bad cache files, bad arguments and a second run (issue 12).

A tiny two-cell table on a short Lightdark horizon keeps every test well under a second of
evaluation; the module computes it once and copies the folder for each test.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from beliefcert.cli import main
from beliefcert.errors import InvalidParameterError
from beliefcert.experiments import Cell, Figure, Table
from beliefcert.experiments import runner
from beliefcert.experiments.runner import cell_path, legacy_cell_path, reproduce, run_table
from beliefcert.io import FolderLock, FolderLockedError

SHORT = {"horizon": 2.0}
TINY = Table("tiny", "tiny table",
             (Cell("lightdark", "ref", "u_ref", env_overrides=SHORT),
              Cell("lightdark", "ref+bcbf", "u_ref+BCBF", env_overrides=SHORT)),
             episodes=2, paper={("lightdark", "u_ref"): (0.5, 1.0, 0.5)})
REPO = Path(__file__).resolve().parents[1]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO / "src") + os.pathsep + env.get("PYTHONPATH", "")
    env["MPLBACKEND"] = "Agg"
    return env


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    result = run_table(TINY, out, echo=lambda s: None)
    return out, result


@pytest.fixture
def fresh(reference, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(reference[0], out)
    return out


def _cell_file(out, i, episodes=2, seed=0):
    return cell_path(out / "tiny" / "cells", TINY.cells[i], episodes, seed)


def _valid_cell_text(out, i=0):
    return _cell_file(out, i).read_text()


def _truncate(t):
    return t[: len(t) // 2]


def _missing_reach(t):
    d = json.loads(t)
    del d["result"]["reach"]
    return json.dumps(d)


def _nan_reach(t):
    d = json.loads(t)
    d["result"]["reach"] = float("nan")
    return json.dumps(d)                  # writes the non-standard literal NaN


def _tampered_rate(t):
    d = json.loads(t)                     # a rate that disagrees with the episodes
    d["result"]["success"] = 1.0 if d["result"]["success"] < 1.0 else 0.0
    return json.dumps(d)


def _result_is_list(t):
    d = json.loads(t)
    d["result"] = []
    return json.dumps(d)


def _episode_flag_is_string(t):
    d = json.loads(t)
    d["result"]["per_episode"][0]["reached"] = "yes"
    return json.dumps(d)


def _foreign_seed(t):
    d = json.loads(t)                     # a cell of another seed under this seed's key
    d["result"]["per_episode"][1]["seed"] += 1
    return json.dumps(d)


CORRUPTIONS = {
    "truncated": _truncate,
    "empty": lambda t: "",
    "not-json": lambda t: "this is not a cell\n",
    "json-list": lambda t: "[1, 2, 3]",
    "json-number": lambda t: "42",
    "result-wrong-type": _result_is_list,
    "missing-field": _missing_reach,
    "nan": _nan_reach,
    "inconsistent-rate": _tampered_rate,
    "wrong-type-in-episode": _episode_flag_is_string,
    "foreign-seed": _foreign_seed,
    "nested-too-deeply": lambda t: "[" * 100_000 + "]" * 100_000,
}


@pytest.mark.parametrize("kind", sorted(CORRUPTIONS))
def test_a_corrupt_cell_is_reported_set_aside_and_recomputed(reference, fresh, kind):
    ref_out, ref_result = reference
    path = _cell_file(fresh, 0)
    good = path.read_text()
    bad = CORRUPTIONS[kind](good)
    path.write_text(bad)
    lines = []
    result = run_table(TINY, fresh, echo=lines.append)
    warnings = [ln for ln in lines if "unusable" in ln]
    assert len(warnings) == 1 and str(path) in warnings[0] and ".corrupt-1" in warnings[0]
    assert (path.parent / f"{path.name}.corrupt-1").read_text() == bad      # kept for inspection
    # recomputed (not "cached") with the uninterrupted run's numbers; the other cell is cached
    assert [("(cached)" in ln) for ln in lines if "unusable" not in ln] == [False, True]
    assert result["rows"] == ref_result["rows"] and "missing" not in result
    assert json.loads(path.read_text())["result"]["per_episode"] == json.loads(good)["result"]["per_episode"]
    assert json.loads((fresh / "tiny.json").read_text()) == json.loads((ref_out / "tiny.json").read_text())
    lines.clear()
    run_table(TINY, fresh, echo=lines.append)                  # and now it is a good cache
    assert len(lines) == 2 and all("(cached)" in ln for ln in lines)


def test_unreadable_cell_files_of_other_kinds(fresh):
    path = _cell_file(fresh, 1)
    path.write_bytes(b"\xff\xfe\x00garbage")                  # not UTF-8
    legacy = legacy_cell_path(fresh / "tiny" / "cells", TINY.cells[0])
    _cell_file(fresh, 0).unlink()
    legacy.mkdir()                                             # a folder where a file belongs
    lines = []
    run_table(TINY, fresh, echo=lines.append)
    warnings = [ln for ln in lines if "unusable" in ln]
    assert len(warnings) == 2
    assert any("not UTF-8" in w and str(path) in w for w in warnings)
    assert any("not a regular file" in w and str(legacy) in w for w in warnings)
    assert (legacy.parent / f"{legacy.name}.corrupt-1").is_dir() and not legacy.exists()
    a_second = _cell_file(fresh, 1)
    a_second.write_text("")
    run_table(TINY, fresh, echo=lines.append)                  # numbering continues, nothing lost
    assert (a_second.parent / f"{a_second.name}.corrupt-2").exists()


def test_a_corrupt_cell_through_the_cli_is_one_line_and_exit_0(fresh, capsys, monkeypatch):
    path = _cell_file(fresh, 1)
    path.write_text('{"key": {"episodes": 2')
    monkeypatch.setitem(runner.TABLES, "tiny", TINY)      # the CLI runs registered tables
    rc = main(["reproduce", "tiny", "--workers", "1", "--out", str(fresh)])
    out, err = capsys.readouterr()
    assert rc == 0 and "Traceback" not in out + err
    assert sum(str(path) in ln for ln in out.splitlines()) == 1


def test_legacy_cell_names_are_read_when_their_key_matches(reference, fresh):
    """Cells written before the names carried episodes/seed (the shipped results/) still count;
    a legacy file of another configuration is left alone."""
    cells = fresh / "tiny" / "cells"
    for i, cell in enumerate(TINY.cells):
        os.replace(_cell_file(fresh, i), legacy_cell_path(cells, cell))
    lines = []
    result = run_table(TINY, fresh, echo=lines.append)
    assert all("(cached)" in ln for ln in lines) and len(lines) == 2
    assert result["rows"] == reference[1]["rows"]
    assert not _cell_file(fresh, 0).exists()                   # read in place, not rewritten
    before = legacy_cell_path(cells, TINY.cells[0]).read_text()
    lines.clear()
    run_table(TINY, fresh, episodes=3, echo=lines.append)      # another configuration
    assert not any("(cached)" in ln for ln in lines)
    assert legacy_cell_path(cells, TINY.cells[0]).read_text() == before
    assert _cell_file(fresh, 0, episodes=3).exists()


def test_different_episodes_and_seeds_keep_separate_cells(reference, fresh):
    run_table(TINY, fresh, episodes=3, seed=5, echo=lambda s: None)
    for i in range(2):
        two = json.loads(_cell_file(fresh, i).read_text())
        three = json.loads(_cell_file(fresh, i, episodes=3, seed=5).read_text())
        assert two["key"]["episodes"] == 2 and len(two["result"]["per_episode"]) == 2
        assert three["key"]["seed"] == 5 and len(three["result"]["per_episode"]) == 3
    lines = []
    assert run_table(TINY, fresh, echo=lines.append)["rows"] == reference[1]["rows"]
    assert all("(cached)" in ln for ln in lines)


def test_only_never_replaces_a_complete_table(reference, fresh):
    ref_out, ref_result = reference
    complete_json = (fresh / "tiny.json").read_bytes()
    complete_md = (fresh / "tiny.md").read_text()
    # same configuration: the other cell comes from the cache, the table stays complete
    res = run_table(TINY, fresh, only=["BCBF"], echo=lambda s: None)
    assert res["rows"] == ref_result["rows"] and "missing" not in res
    assert json.loads((fresh / "tiny.json").read_bytes()) == json.loads(complete_json)
    # another configuration with one cell: incomplete, so it goes beside the complete table
    lines = []
    res = run_table(TINY, fresh, episodes=3, only=["BCBF"], echo=lines.append)
    assert [r["label"] for r in res["rows"]] == ["u_ref+BCBF"]
    assert res["missing"] == [{"env": "lightdark", "label": "u_ref", "controller": "ref"}]
    assert (fresh / "tiny.json").read_bytes() == complete_json
    assert (fresh / "tiny.md").read_text() == complete_md
    partial = json.loads((fresh / "tiny.partial.json").read_text())
    assert partial["missing"] == res["missing"] and partial["episodes"] == 3
    md = (fresh / "tiny.partial.md").read_text()
    assert "Incomplete: 1 of 2" in md and "| lightdark | u_ref | not computed |" in md
    assert md.index("u_ref | not computed") < md.index("u_ref+BCBF")   # in table order
    assert any("kept the complete tiny.json" in ln for ln in lines)
    # completing that configuration replaces the table and removes the partial files
    res = run_table(TINY, fresh, episodes=3, echo=lambda s: None)
    assert "missing" not in res and len(res["rows"]) == 2
    assert json.loads((fresh / "tiny.json").read_text())["episodes"] == 3
    assert not (fresh / "tiny.partial.json").exists() and not (fresh / "tiny.partial.md").exists()


def test_a_first_partial_run_writes_an_incomplete_table(tmp_path):
    res = run_table(TINY, tmp_path, only="u_ref+BCBF", echo=lambda s: None)
    data = json.loads((tmp_path / "tiny.json").read_text())
    assert data == json.loads(json.dumps(res))
    assert [m["label"] for m in data["missing"]] == ["u_ref"]
    md = (tmp_path / "tiny.md").read_text()
    assert "not computed" in md and "0.50 / 1.00 / 0.50" in md      # the paper column stays


def test_only_that_matches_nothing_is_an_error_listing_the_cells(tmp_path, capsys):
    with pytest.raises(InvalidParameterError, match="u_ref\\+BCBF") as exc:
        run_table(TINY, tmp_path / "o", only=["nothing-like-this"], echo=lambda s: None)
    assert "lightdark" in str(exc.value) and "ref+bcbf" in str(exc.value)
    assert not (tmp_path / "o").exists()
    for bad in ([], [""], [3]):
        with pytest.raises(InvalidParameterError, match="only"):
            run_table(TINY, tmp_path / "o", only=bad)
    rc = main(["reproduce", "table-comparison-ours", "--only", "zzz", "--out", str(tmp_path / "c")])
    err = capsys.readouterr().err
    assert rc == 2 and "zzz" in err and "u_ref+BCLF" in err and "antenna" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "c").exists()


@pytest.mark.parametrize("kw, field", [
    ({"episodes": 0}, "episodes"), ({"episodes": -3}, "episodes"), ({"episodes": 1.5}, "episodes"),
    ({"episodes": "many"}, "episodes"), ({"episodes": True}, "episodes"),
    ({"workers": 0}, "workers"), ({"workers": 2.5}, "workers"),
    ({"seed": -1}, "seed"), ({"seed": 0.5}, "seed"),
])
def test_bad_counts_and_seeds_fail_before_any_work(tmp_path, monkeypatch, kw, field):
    monkeypatch.setattr(_module("beliefcert.evaluate"), "evaluate", _no_work)
    with pytest.raises(InvalidParameterError, match=field):
        reproduce("table-comparison-ours", str(tmp_path / "o"), **kw)
    assert not (tmp_path / "o").exists()


def test_episodes_zero_on_the_cli_exits_2(tmp_path, capsys):
    rc = main(["reproduce", "table-comparison-ours", "--episodes", "0", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "episodes" in err and ">= 1" in err and not (tmp_path / "o").exists()


def test_episodes_none_means_the_tables_own(tmp_path):
    res = run_table(TINY, tmp_path, episodes=None, only=["BCBF"], echo=lambda s: None)
    assert res["episodes"] == TINY.episodes == 2
    assert _cell_file(tmp_path, 1).exists()


def _module(name):
    import importlib

    return importlib.import_module(name)      # the module (the package re-exports the function)


def _no_work(*a, **k):
    raise AssertionError("the work started before the arguments were checked")


def test_out_that_is_a_file_fails_before_the_work(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(_module("beliefcert.evaluate"), "evaluate", _no_work)
    monkeypatch.setattr(_module("beliefcert.sim"), "simulate", _no_work)
    f = tmp_path / "a-file"
    f.write_text("keep me")
    for name in ("table-comparison-ours", "fig-uq"):
        with pytest.raises(InvalidParameterError, match="not a folder"):
            reproduce(name, str(f))
        with pytest.raises(InvalidParameterError, match="not a folder"):
            reproduce(name, str(f / "below"))
    assert f.read_text() == "keep me"
    with pytest.raises(InvalidParameterError, match="out"):
        reproduce("table-comparison-ours", "")
    rc = main(["reproduce", "table-comparison-ours", "--only", "u_ref", "--out", str(f)])
    err = capsys.readouterr().err
    assert rc == 2 and str(f) in err and "not a folder" in err


def test_a_table_file_name_taken_by_a_folder_fails_before_the_work(tmp_path, monkeypatch):
    monkeypatch.setattr(_module("beliefcert.evaluate"), "evaluate", _no_work)
    (tmp_path / "tiny.json").mkdir()
    with pytest.raises(InvalidParameterError, match="tiny.json"):
        run_table(TINY, tmp_path)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_out_in_an_unwritable_place_fails_before_the_work(tmp_path, monkeypatch):  # pragma: no cover
    monkeypatch.setattr(_module("beliefcert.evaluate"), "evaluate", _no_work)
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(InvalidParameterError, match="not writable"):
            reproduce("table-comparison-ours", str(ro / "out"))
    finally:
        ro.chmod(0o700)


def test_a_figure_refuses_table_options(tmp_path):
    with pytest.raises(InvalidParameterError, match="figure"):
        reproduce("fig-uq", str(tmp_path), episodes=3)
    with pytest.raises(InvalidParameterError, match="figure"):
        reproduce("fig-uq", str(tmp_path), only=["x"])


def test_cells_with_the_same_file_name_are_refused(tmp_path):
    t = Table("dup", "dup", (Cell("lightdark", "ref", "a b"), Cell("lightdark", "ref+bcbf", "a+b")))
    with pytest.raises(InvalidParameterError, match="lightdark_a_b"):
        run_table(t, tmp_path)


def test_the_folder_is_locked_for_the_whole_run(reference, fresh):
    """While a run is in the middle of its cells, a second process (the CLI) into the same
    folder exits 2 naming the folder and the holder, and leaves every file as it was."""
    (_cell_file(fresh, 1)).unlink()                      # so this run computes one cell
    seen = []

    def echo(line):
        if not seen:                                     # after the first (cached) cell
            snapshot = {p: p.read_bytes() for p in fresh.rglob("*") if p.is_file()}
            proc = subprocess.run([sys.executable, "-m", "beliefcert", "reproduce",
                                   "table-comparison-ours", "--episodes", "1", "--workers", "1",
                                   "--only", "lightdark ref u_ref", "--out", str(fresh)],
                                  capture_output=True, text=True, timeout=120, env=_env())
            after = {p: p.read_bytes() for p in fresh.rglob("*") if p.is_file()}
            seen.append((proc, snapshot == after))
        seen.append(line)

    res = run_table(TINY, fresh, echo=echo)
    proc, untouched = seen[0]
    assert proc.returncode == 2, proc.stderr
    assert str(fresh) in proc.stderr and f"pid {os.getpid()}" in proc.stderr
    assert "Traceback" not in proc.stderr and untouched
    assert res["rows"] == reference[1]["rows"]
    with FolderLock(fresh):                               # released when the run ended
        pass


def test_a_held_lock_refuses_the_api_too(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c",
                               "import sys; from beliefcert.io import FolderLock\n"
                               f"with FolderLock({str(tmp_path)!r}):\n"
                               "    print('held', flush=True); sys.stdin.read()"],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=_env())
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(FolderLockedError, match=f"pid {holder.pid}"):
            run_table(TINY, tmp_path, echo=lambda s: None)
        assert not (tmp_path / "tiny").exists()
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)
    run_table(TINY, tmp_path, only=["BCBF"], echo=lambda s: None)   # free again


def test_a_lock_file_that_cannot_be_opened_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setattr(_module("beliefcert.evaluate"), "evaluate", _no_work)
    (tmp_path / ".lock").mkdir()
    with pytest.raises(InvalidParameterError, match="cannot lock"):
        run_table(TINY, tmp_path)


def test_leftover_temporary_files_are_removed(reference, fresh):
    cells = fresh / "tiny" / "cells"
    stale = [cells / ".lightdark_u_ref__e2_s0.json.ab12cd_3.tmp.json", fresh / ".tiny.json.zz9.tmp.json"]
    for p in stale:
        p.write_text('{"half": ')
    keep = fresh / "notes.tmp.txt"
    keep.write_text("mine")
    run_table(TINY, fresh, echo=lambda s: None)
    assert not any(p.exists() for p in stale) and keep.read_text() == "mine"


# ------------------------------------------------------------------ figures
def _traj():
    from beliefcert import make, simulate

    return simulate(make("lightdark", horizon=0.6), "ref", seed=1, record_particles=20)


def test_plots_check_the_format_and_write_atomically(tmp_path, monkeypatch):
    from matplotlib.figure import Figure as MplFigure

    from beliefcert.plots import animate_episode, plot_episode

    traj = _traj()
    for bad in ("x.xyz", "noext", "x.mp4"):
        with pytest.raises(InvalidParameterError, match="format"):
            plot_episode(traj, str(tmp_path / bad))
    with pytest.raises(InvalidParameterError, match="format"):
        animate_episode(traj, str(tmp_path / "a.png"))
    for name in ("p.png", "p.pdf", "p.svg"):
        plot_episode(traj, str(tmp_path / name))
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "p.pdf").read_bytes()[:5] == b"%PDF-"
    assert b"<svg" in (tmp_path / "p.svg").read_bytes()[:500]
    animate_episode(traj, str(tmp_path / "a.gif"))
    assert (tmp_path / "a.gif").read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    before = (tmp_path / "p.png").read_bytes()

    def half_then_fail(self, fname, **kw):
        Path(fname).write_bytes(b"\x89PNG half")
        raise KeyboardInterrupt

    monkeypatch.setattr(MplFigure, "savefig", half_then_fail)
    with pytest.raises(KeyboardInterrupt):
        plot_episode(traj, str(tmp_path / "p.png"))
    assert (tmp_path / "p.png").read_bytes() == before       # the old figure, not half a new one
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif", "p.pdf", "p.png", "p.svg"]


def test_run_figure_writes_complete_files(tmp_path):
    fig = Figure("fig-tiny", "tiny", "lightdark", "ref", seed=1, env_overrides={"horizon": 0.6})
    js = runner.run_figure(fig, tmp_path, echo=lambda s: None)
    assert json.loads((tmp_path / "fig-tiny.json").read_text()) == js
    assert (tmp_path / "fig-tiny.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "fig-tiny.gif").read_bytes()[:3] == b"GIF"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".lock", "fig-tiny.gif", "fig-tiny.json",
                                                          "fig-tiny.png"]


# ------------------------------------------------------------------ option defaults in the key
def _patch_default(monkeypatch, cls, name, value):
    """Change the default of option ``name`` of ``cls`` as an edit of options.py would."""
    import dataclasses

    from beliefcert.control import options as O
    table = cls.table()
    monkeypatch.setitem(O._TABLES, cls, {**table, name: dataclasses.replace(table[name], default=value)})


def test_changing_an_option_default_makes_the_cells_that_use_it_stale(reference, fresh, monkeypatch):
    """The key holds every resolved option, defaults included: a default changed in code
    recomputes the cells that ran under the old one (they give no explicit value) and keeps
    the others."""
    from beliefcert.control.options import RefBCBFOptions
    _patch_default(monkeypatch, RefBCBFOptions, "gamma", 7.0)
    lines = []
    run_table(TINY, fresh, echo=lines.append)
    assert [("(cached)" in ln) for ln in lines] == [True, False]       # ref cached, ref+bcbf not
    data = json.loads(_cell_file(fresh, 1).read_text())
    assert data["key"]["resolved"]["gamma"] == 7.0 and data["key"]["options"] == {}
    assert data["result"]["options"]["gamma"] == 7.0


def test_cells_keyed_before_the_resolved_options_count_while_their_recorded_options_match(
        reference, fresh, monkeypatch):
    """A cell file whose key has no ``resolved`` (every cell shipped under results/ before it
    was added) is judged by the resolved options its result records: reused while they equal
    today's, recomputed once a default it relied on changes."""
    for i in range(2):
        path = _cell_file(fresh, i)
        data = json.loads(path.read_text())
        del data["key"]["resolved"]
        path.write_text(json.dumps(data))
    lines = []
    run_table(TINY, fresh, echo=lines.append)
    assert all("(cached)" in ln for ln in lines) and len(lines) == 2
    from beliefcert.control.options import RefBCBFOptions
    _patch_default(monkeypatch, RefBCBFOptions, "delta_a_bar", 0.2)
    lines.clear()
    run_table(TINY, fresh, echo=lines.append)
    assert [("(cached)" in ln) for ln in lines] == [True, False]


def test_old_option_records_read_under_renames_and_options_added_since():
    """`from_record` maps a record of an earlier version onto today's options: ``c`` of a
    planner became ``ucb_c``, ``kernel`` and ``subsets`` did not exist (their 'before' values
    are auto and 0); a record under another value of an existing option stays different."""
    from beliefcert.control.options import CPOMCPOWOptions, OursOptions
    plan = CPOMCPOWOptions().as_dict()
    old = {("c" if k == "ucb_c" else k): v for k, v in plan.items() if k != "kernel"}
    assert CPOMCPOWOptions.from_record(old) == plan
    assert CPOMCPOWOptions.from_record({**old, "c": 50.0}) != plan
    ours = OursOptions().as_dict()
    old = {k: v for k, v in ours.items() if k != "subsets"}
    assert OursOptions.from_record(old) == ours                 # c is the BCLF's here, kept
    assert OursOptions.from_record({**old, "eta": 2.0}) != ours
    without_eta = {k: v for k, v in old.items() if k != "eta"}  # not declared as added
    assert OursOptions.from_record(without_eta) != ours


def test_changing_an_option_default_makes_figure_runs_stale(monkeypatch):
    """Figures and composite runs are keyed like cells: every resolved option is in the key,
    so an episode recorded under an old default is not reused (a run that gives the option
    explicitly keeps its key)."""
    from beliefcert.control.options import OursOptions
    from beliefcert.experiments import Cell
    from beliefcert.experiments.composite import run_key

    plain, explicit = Cell("antenna", "ours", "R"), Cell("antenna", "ours", "R", {"depart": 1.0})
    before = (run_key(plain, 1), run_key(explicit, 1))
    assert before[0]["resolved"]["depart"] is None
    _patch_default(monkeypatch, OursOptions, "depart", 2.0)
    assert run_key(plain, 1) != before[0] and run_key(plain, 1)["resolved"]["depart"] == 2.0
    assert run_key(explicit, 1) == before[1]
