"""The composite figures of issue 10 (fig-conflict, fig-boxplot, fig-antenna-all, fig-envs) and
`beliefcert reproduce all`: each through its real code path at a tiny budget, plus the conflict
monitor's property on a fixed trapped start."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from beliefcert import sim
from beliefcert.cli import main
from beliefcert.errors import InvalidParameterError
from beliefcert.experiments import (ALL, COMPOSITES, FIGURES, TABLES, Cell, Composite, Figure,
                                    Table, composite, names, runner, summary)
from beliefcert.experiments.scenarios import BumperRightBump

REPO = Path(__file__).resolve().parents[1]
QUIET = {"echo": lambda s: None}


def _forbid_simulation(monkeypatch):
    """Make any new episode fail: what runs after this must come from caches."""
    def boom(*a, **k):
        raise AssertionError("simulated although the result was cached")
    monkeypatch.setattr(sim, "simulate", boom)
    monkeypatch.setattr(sys.modules["beliefcert.evaluate"], "evaluate", boom)


# ------------------------------------------------------------------ the scenario
def test_right_bump_start_is_the_uniform_belief_pushed_east_to_the_wall():
    p = BumperRightBump()
    rng = np.random.default_rng(0)
    X = p.sample_initial(4000, rng)
    low = X[:, 1] < p.notch_y
    assert np.all(X[low, 0] == p.notch_x) and np.all(X[~low, 0] == p.width)
    assert p.contact(X).all()                       # the bump is measured from every particle
    assert 0.2 < low.mean() < 0.8                   # bimodal: both walls carry mass
    assert (p.init_y0 <= X[:, 1]).all() and (X[:, 1] <= p.init_y1).all()
    assert p.initial_state(rng)[0] in (p.notch_x, p.width)
    assert getattr(p, "bclf_model") == "bumper"     # Bumper's shipped BCLF is used


# ------------------------------------------------------------------ the conflict monitor
def _conflict_runs(seed):
    spec = COMPOSITES["fig-conflict"]
    off_cell, on_cell = composite.conflict_cells(spec)
    out = {}
    for cell in (off_cell, on_cell):
        out[cell.label] = sim.simulate(cell.env, cell.controller, seed=seed, controller_options=cell.options)
    return out["monitor off"], out["monitor on"]


def test_conflict_monitor_off_stays_trapped_and_on_escapes():
    """On the fixed start of fig-conflict (seed 3, the first figure seed its rule selects):
    without the monitor the robot stays trapped until the timeout and W_b never returns to
    its early level; with it the monitor acts, W_b falls, the belief localises and the robot
    reaches the goal safely.  Catches a monitor that never fires (``_stuck`` always False),
    one that keeps the stagnating input (resolve_conflict returning u_ref) and a start that
    is not a trap."""
    off, on = _conflict_runs(3)
    assert off.metrics.terminated == "timeout" and not off.metrics.reached
    assert "conflict" not in off.mode
    W_off = off.W[np.isfinite(off.W)]
    half = len(W_off) // 2
    assert W_off[half:].min() > 0.5 * W_off[: half].min()      # no progress in the second half
    assert on.metrics.reached and on.metrics.avoided
    first = on.mode.index("conflict")                          # the monitor acted ...
    assert np.nanmin(on.W[first:]) < 0.5 * np.nanmin(on.W[1:first + 1])   # ... and W_b fell
    assert "ref" in on.mode[first:]                            # the belief localised after it


# ------------------------------------------------------------------ fig-conflict
def _tiny_conflict(**params):
    base = {"options": {"bclf": "finite", "eta": 0.1}, "figure_seeds": (3, 5), "count_seed": 11,
            "episodes": 2, "env_overrides": {"horizon": 1.0}}
    return Composite("fig-conflict", "tiny conflict", "conflict", params={**base, **params})


def test_fig_conflict_smoke_and_rerun_from_caches(tmp_path, monkeypatch):
    spec = _tiny_conflict()
    res = composite.run_composite(spec, tmp_path, workers=1, **QUIET)
    assert res["figure_seed"] in (3, 4)
    for name in ("fig-conflict.png", "fig-conflict.json", "fig-conflict-counts.json", "fig-conflict-counts.md"):
        assert (tmp_path / name).stat().st_size > 0
    assert (tmp_path / "fig-conflict.png").read_bytes()[:4] == b"\x89PNG"
    counts = json.loads((tmp_path / "fig-conflict-counts.json").read_text())
    assert [r["label"] for r in counts["rows"]] == ["monitor off", "monitor on"]
    assert counts["rows"][0]["options"]["conflict_time"] == 0.0
    assert counts["rows"][1]["options"]["conflict_time"] > 0
    for r in counts["rows"]:
        assert r["episodes"] == 2 and 0 <= r["trapped"] <= 2 and 0 <= r["avoided"] <= 2
        assert r["trapped"] + r["reached"] <= 2        # a trapped episode has not reached
    md = (tmp_path / "fig-conflict-counts.md").read_text()
    assert "| monitor off |" in md and "| monitor on |" in md and "seed 11" in md
    # the same figure again: every run and both count cells come from the caches
    _forbid_simulation(monkeypatch)
    monkeypatch.setattr(composite, "cached_run", _reading_only(composite.cached_run))
    again = composite.run_composite(spec, tmp_path, workers=1, **QUIET)
    assert again["counts"] == res["counts"] and again["figure_seed"] == res["figure_seed"]


def _reading_only(real):
    def wrapped(path, cell, seed, echo=print):
        rec, cached = real(path, cell, seed, echo)
        assert cached, f"{path} was simulated again"
        return rec, cached
    return wrapped


def test_fig_conflict_episodes_override_and_refusals(tmp_path):
    with pytest.raises(InvalidParameterError, match="episodes"):
        composite.run_composite(_tiny_conflict(), tmp_path, episodes=0, **QUIET)
    with pytest.raises(InvalidParameterError, match="no episode count"):
        composite.run_composite(COMPOSITES["fig-envs"], tmp_path, episodes=3, **QUIET)


def test_the_figure_seed_rule_and_the_count_seed_are_disjoint():
    prm = COMPOSITES["fig-conflict"].params
    lo, hi = prm["figure_seeds"]
    assert not lo <= prm["count_seed"] < hi
    from beliefcert.evaluate import episode_seeds
    assert not set(episode_seeds(prm["count_seed"], prm["episodes"])) & set(range(lo, hi))


# ------------------------------------------------------------------ fig-boxplot
BOX = Table("tiny-bumper", "tiny bumper", (
    Cell("bumper", "sc", "SC", env_overrides={"horizon": 0.4}),
    Cell("bumper", "ref+bcbf", "u_ref+BCBF", env_overrides={"horizon": 0.4})),
    episodes=2, paper={("bumper", "SC"): (0.95, 0.97, 7.54)}, paper_fields=("reach", "avoid", "path_length"))


def test_fig_boxplot_reads_the_cached_cells_and_simulates_nothing(tmp_path, monkeypatch):
    runner.run_table(BOX, tmp_path, **QUIET)
    spec = Composite("fig-boxplot", "tiny box", "boxplot", params={"table_obj": BOX})
    _forbid_simulation(monkeypatch)
    res = composite.run_composite(spec, tmp_path / "figures", results=tmp_path, **QUIET)
    cells = {c.label: json.loads(runner.cell_path(tmp_path / BOX.name / "cells", c, 2, 0).read_text())["result"]
             for c in BOX.cells}
    for row in res["rows"]:
        per = cells[row["label"]]["per_episode"]
        assert row["paths"] == [e["path_length"] for e in per if e["success"]]
    assert res["rows"][0]["paper_pl"] == 7.54 and res["rows"][1]["paper_pl"] is None
    assert (tmp_path / "figures" / "fig-boxplot.png").read_bytes()[:4] == b"\x89PNG"


def test_fig_boxplot_without_the_table_names_the_command(tmp_path):
    spec = Composite("fig-boxplot", "tiny box", "boxplot", params={"table_obj": BOX})
    with pytest.raises(InvalidParameterError, match="reproduce tiny-bumper"):
        composite.run_composite(spec, tmp_path / "figures", results=tmp_path, **QUIET)


def test_fig_boxplot_on_the_shipped_cells(tmp_path, monkeypatch):
    """The shipped table-bumper cells are current: the real fig-boxplot draws all nine."""
    _forbid_simulation(monkeypatch)
    res = composite.run_composite(COMPOSITES["fig-boxplot"], tmp_path, results=REPO / "results", **QUIET)
    assert [r["label"] for r in res["rows"]] == [c.label for c in TABLES["table-bumper"].cells]


# ------------------------------------------------------------------ fig-antenna-all
def test_fig_antenna_all_covers_every_antenna_cell_of_the_main_table():
    cells = composite.antenna_cells(COMPOSITES["fig-antenna-all"])
    table = [c for c in TABLES["table-comparison"].cells if c.env == "antenna"]
    assert cells == table and {c.controller for c in cells} >= {"cpomcpow", "cpft-dpw", "ref", "ref+bcbf",
                                                                 "ref+bclf", "ours"}


def test_fig_antenna_all_smoke(tmp_path, monkeypatch):
    short = {"horizon": 0.2}
    cells = [Cell("antenna", "ref", "u_ref", env_overrides=short),
             Cell("antenna", "cpomcpow", "CPOMCPOW", {"queries": 20, "depth": 3}, short),
             Cell("antenna", "ours", "Ours", env_overrides=short)]
    spec = Composite("fig-antenna-all", "tiny panels", "panels", seed=1, params={"cells": cells})
    res = composite.run_composite(spec, tmp_path, **QUIET)
    assert [r["label"] for r in res["runs"]] == ["u_ref", "CPOMCPOW", "Ours"]
    recs = [json.loads(p.read_text())["record"] for p in sorted((tmp_path / "fig-antenna-all" / "episodes").iterdir())]
    starts = {tuple(np.round(r["x_fine"][0], 9)) for r in recs}
    assert len(starts) == 1                                    # the same true start in every panel
    assert (tmp_path / "fig-antenna-all.png").read_bytes()[:4] == b"\x89PNG"
    _forbid_simulation(monkeypatch)
    assert composite.run_composite(spec, tmp_path, **QUIET)["runs"] == res["runs"]


# ------------------------------------------------------------------ fig-envs
def test_fig_envs(tmp_path):
    res = composite.run_composite(COMPOSITES["fig-envs"], tmp_path, **QUIET)
    assert [e["env"] for e in res["envs"]] == ["lightdark", "antenna", "bumper"]
    assert (tmp_path / "fig-envs.png").read_bytes()[:4] == b"\x89PNG"


# ------------------------------------------------------------------ reproduce all
TINY = Table("table-tiny", "tiny table", (
    Cell("lightdark", "ref", "u_ref", env_overrides={"horizon": 0.6}),
    Cell("lightdark", "ref+bcbf", "u_ref+BCBF", env_overrides={"horizon": 0.6})),
    episodes=2, paper={("lightdark", "u_ref"): (0.51, 1.0, 0.51)})
TINY_FIG = Figure("fig-tiny", "tiny figure", "lightdark", "ref", seed=1, env_overrides={"horizon": 0.6})


def test_reproduce_all_runs_everything_then_reuses_every_cache(tmp_path, monkeypatch):
    monkeypatch.setitem(TABLES, TINY.name, TINY)
    monkeypatch.setitem(FIGURES, TINY_FIG.name, TINY_FIG)
    todo = [TINY.name, TINY_FIG.name, "fig-envs"]
    first = summary.run_all(tmp_path, names=todo, **QUIET)
    assert [i["name"] for i in first["items"]] == todo
    assert first["items"][0]["cached_cells"] == 0 and first["items"][1]["cached"] is False
    md = (tmp_path / "summary.md").read_text()
    for c in TINY.cells:                                       # every cell, ours beside the paper
        assert f"| lightdark | {c.label} |" in md
    assert "(0.51)" in md and "beliefcert reproduce table-tiny --out" in md
    assert "beliefcert reproduce fig-tiny --out" in md and "fig-envs" in md
    _forbid_simulation(monkeypatch)
    second = summary.run_all(tmp_path, names=todo, **QUIET)
    assert second["items"][0]["cached_cells"] == 2 and second["items"][1]["cached"] is True
    assert json.loads((tmp_path / "table-tiny.json").read_text())["rows"] == \
        json.loads(json.dumps(runner.run_table(TINY, tmp_path, **QUIET)["rows"]))


def test_reproduce_all_refuses_table_options(tmp_path):
    with pytest.raises(InvalidParameterError, match="all runs every table"):
        runner.reproduce("all", str(tmp_path), episodes=3)


def test_all_names_every_table_and_figure():
    assert set(ALL) | {"table-comparison-ours"} == set(names())
    assert ALL.index("fig-boxplot") > ALL.index("table-bumper")


def test_the_shipped_caches_are_current():
    """`reproduce all` on the shipped results recomputes no table cell."""
    for name in ("table-comparison", "table-bumper"):
        ok, n, _ = summary._cells_status(name, REPO / "results", 0)
        assert ok == n, f"{name}: only {ok} of {n} shipped cells are current"
    stale = [f for f in FIGURES if not runner.figure_is_current(FIGURES[f], REPO / "results" / "figures")]
    assert not stale, f"shipped figures not written for their current key: {stale}"


# ------------------------------------------------------------------ README
def test_readme_results_blocks_are_rendered_from_results():
    text = (REPO / "README.md").read_text(encoding="utf-8")
    found = [m[1] for m in summary._BLOCK.findall(text)]
    assert sorted(found) == sorted(summary.readme_blocks(REPO / "results"))
    assert summary.render_readme(text, REPO / "results") == text, \
        "README results blocks are stale: run `beliefcert reproduce all --out results --readme README.md`"


def test_render_readme_replaces_only_the_blocks(tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    runner.run_table(TINY, results, **QUIET)
    (results / "table-comparison.json").write_text((results / "table-tiny.json").read_text())
    (results / "table-bumper.json").write_text((results / "table-tiny.json").read_text())
    text = "intro\n<!-- generated:table-comparison -->\nold\n<!-- /generated -->\noutro\n"
    new = summary.render_readme(text, results)
    assert new.startswith("intro\n<!-- generated:table-comparison -->\n| env |") and new.endswith(
        "<!-- /generated -->\noutro\n") and "old" not in new
    with pytest.raises(InvalidParameterError, match="no renderer"):
        summary.render_readme("<!-- generated:nope -->\nx\n<!-- /generated -->\n", results)


# ------------------------------------------------------------------ CLI
def test_cli_lists_and_runs_a_composite(tmp_path, capsys):
    assert main(["reproduce", "list"]) == 0
    listed = capsys.readouterr().out.split()
    assert {"all", "fig-conflict", "fig-boxplot", "fig-antenna-all", "fig-envs"} <= set(listed)
    assert main(["reproduce", "fig-envs", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "fig-envs.png").is_file()
    assert main(["reproduce", "fig-envs", "--out", str(tmp_path), "--readme", "README.md"]) == 2
    assert main(["reproduce", "fig-envs", "--out", str(tmp_path), "--only", "x"]) == 2


# ------------------------------------------------------------------ fig-reuse (examples/reuse_circle.py)
def test_fig_reuse_runs_the_example_then_reuses_its_json(tmp_path, monkeypatch):
    import beliefcert

    tiny = Composite("fig-reuse", COMPOSITES["fig-reuse"].title, "example",
                     params={"script": "reuse_circle.py", "episodes": 1, "horizon": 1.0})
    monkeypatch.setitem(COMPOSITES, "fig-reuse", tiny)
    res = runner.reproduce("fig-reuse", str(tmp_path))
    assert set(res["table"]) == {"IC1", "IC2"} and res["table"]["IC1"]["episodes"] == 1
    assert res["key"]["episodes"] == 1 and len(res["key"]["sha256"]) == 64
    for ext in (".png", ".json", ".md"):
        assert (tmp_path / f"fig-reuse{ext}").stat().st_size > 0
    assert composite.cache_status(tiny, tmp_path) == "current"
    _forbid_simulation(monkeypatch)
    monkeypatch.setattr(beliefcert, "simulate", sim.simulate)     # the example calls bc.simulate
    again = runner.reproduce("fig-reuse", str(tmp_path))
    assert again == json.loads((tmp_path / "fig-reuse.json").read_text())
    # another episode count is not the cached result
    with pytest.raises(AssertionError, match="simulated although"):
        runner.reproduce("fig-reuse", str(tmp_path), episodes=2)


def test_fig_reuse_without_the_script_names_it(tmp_path, monkeypatch):
    gone = Composite("fig-reuse", "x", "example", params={"script": "no_such_example.py"})
    monkeypatch.setitem(COMPOSITES, "fig-reuse", gone)
    with pytest.raises(InvalidParameterError, match="no_such_example.py"):
        runner.reproduce("fig-reuse", str(tmp_path))
    assert composite.cache_status(gone, tmp_path) == "script missing"
