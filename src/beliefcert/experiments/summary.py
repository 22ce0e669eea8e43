"""``beliefcert reproduce all``: every table and figure, then ``results/summary.md``.

`run_all` runs the experiments of `beliefcert.experiments.ALL` in order into one results
folder (tables in it, figures in ``<out>/figures``).  Nothing finished is recomputed: a table
reuses its cached cells (`runner.run_table`), a single-episode figure whose files were written
for its current key is kept (`runner.figure_is_current`), a composite figure reuses its cached
runs and cells (`composite`).  So a killed ``all`` resumes, and ``all`` on the shipped results
recomputes nothing that is current.

`render_summary` writes every cell of every table with the paper's number beside ours, the
figures' outcomes, and for every item the command that makes it and the wall time (this run's
and, for table cells, the time recorded when the cell was computed).  The README's results
tables are rendered from the same files by `readme_blocks` (`update_readme` rewrites the marked
blocks; `tests/test_summary.py` checks that the README matches).
"""
from __future__ import annotations

import json
import re
import time
from pathlib import Path

from ..errors import InvalidParameterError
from ..io import atomic_write_json, atomic_write_text
from . import ALL, COMPOSITES, FIGURES, TABLES


def _command(name: str, out: Path) -> str:
    if name in TABLES:
        return f"beliefcert reproduce {name} --out {out}"
    return f"beliefcert reproduce {name} --out {out / 'figures'}"


def _cells_status(name: str, out: Path, seed: int) -> tuple[int, int, float | None]:
    """(cells cached now, cells, sum of the recorded compute wall times or None)."""
    from .runner import cell_key, cell_path, legacy_cell_path, read_cell

    table = TABLES[name]
    cell_dir = out / name / "cells"
    n_ok, walls = 0, []
    for cell in table.cells:
        key = cell_key(cell, table.episodes, seed)
        for p in (cell_path(cell_dir, cell, table.episodes, seed), legacy_cell_path(cell_dir, cell)):
            if read_cell(p, cell, key)[0] == "ok":
                n_ok += 1
                try:
                    w = json.loads(p.read_text(encoding="utf-8")).get("wall_s")
                except (OSError, ValueError):
                    w = None
                walls.append(w)
                break
    total = sum(walls) if walls and all(isinstance(w, (int, float)) for w in walls) else None
    return n_ok, len(table.cells), total


def run_all(out="results", *, workers: int = 1, seed: int = 0, echo=print, executor: str = "local",
            address: str | None = None, names=None) -> dict:
    """Run every experiment of ``names`` (default `ALL`) into ``out`` and write
    ``<out>/summary.md`` and ``summary.json``; returns the summary dictionary."""
    from .. import validate
    from .composite import cache_status, run_composite
    from .runner import _check_out, figure_is_current, run_figure, run_table

    names = list(ALL if names is None else names)
    unknown = [n for n in names if n not in TABLES and n not in FIGURES and n not in COMPOSITES]
    if unknown:
        raise InvalidParameterError(f"unknown experiments {unknown}")
    workers, seed = validate.count("workers", workers), validate.seed(seed)
    out = _check_out(out)
    figs = _check_out(out / "figures")
    items = []
    for name in names:
        echo(f"[{name}]")
        t0 = time.perf_counter()
        item = {"name": name, "command": _command(name, out)}
        if name in TABLES:
            before = _cells_status(name, out, seed)[0]
            run_table(TABLES[name], out, workers=workers, seed=seed, echo=echo, executor=executor,
                      address=address)
            item["cached_cells"] = before
        elif name in FIGURES:
            item["cached"] = figure_is_current(FIGURES[name], figs)
            run_figure(FIGURES[name], figs, echo=echo, reuse=True)
        else:
            item["cached"] = cache_status(COMPOSITES[name], figs)
            run_composite(COMPOSITES[name], figs, workers=workers, results=out, echo=echo)
        item["wall_s"] = round(time.perf_counter() - t0, 1)
        items.append(item)
    summary = {"command": f"beliefcert reproduce all --out {out}", "seed": seed, "items": items,
               "wall_s": round(sum(i["wall_s"] for i in items), 1)}
    atomic_write_json(out / "summary.json", summary, indent=1)
    atomic_write_text(out / "summary.md", render_summary(out, summary))
    echo(f"wrote {out / 'summary.md'}")
    return summary


# ------------------------------------------------------------------ rendering
def _f(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def table_rows(name: str, results: Path) -> list[str]:
    """The Markdown rows (header included) of ``<results>/<name>.json``: each cell with the
    paper's number beside ours, as ``ours (paper)``."""
    table = TABLES[name]
    path = Path(results) / f"{name}.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InvalidParameterError(f"{path}: no table to render ({exc})") from None
    pl_paper = "path_length" in table.paper_fields
    lines = ["| env | controller | reach (paper) | avoid (paper) | success (paper) | "
             "path length, successful [m] (paper mean) |", "|---|---|---|---|---|---|"]
    for r in data["rows"]:
        paper = dict(zip(table.paper_fields, r["paper"])) if r.get("paper") else {}
        pl = "-" if r["path_length_mean"] is None else f"{r['path_length_mean']:.2f} +- {r['path_length_std']:.2f}"
        lines.append(
            f"| {r['env']} | {r['label']} | {_f(r['reach'])} ({_f(paper.get('reach'))}) | "
            f"{_f(r['avoid'])} ({_f(paper.get('avoid'))}) | {_f(r['success'])} "
            f"({_f(paper.get('success'))}) | {pl}" + (f" ({_f(paper.get('path_length'))})" if pl_paper else "")
            + " |")
    for m in data.get("missing", []):
        lines.append(f"| {m['env']} | {m['label']} | not computed | | | |")
    return lines


def table_caption(name: str, results: Path) -> str:
    data = json.loads((Path(results) / f"{name}.json").read_text(encoding="utf-8"))
    return f"{data['title']} ({data['episodes']} episodes per cell, seed {data['seed']})"


def _load(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def conflict_rows(results: Path) -> list[str]:
    """The monitor off/on counts of fig-conflict as Markdown rows (header included)."""
    data = _load(Path(results) / "figures" / "fig-conflict-counts.json")
    if data is None:
        return ["_fig-conflict has not been run._"]
    from .composite import counts_markdown
    return counts_markdown(data).rstrip("\n").split("\n")[2:]


def _figure_line(name: str, results: Path) -> str:
    from ..plots import outcome_text

    js = _load(Path(results) / "figures" / f"{name}.json")
    png = f"figures/{name}.png"
    if js is None:
        return f"| {name} | not run | |"
    if "metrics" in js:
        what = f"seed {js['metrics']['seed']}: {outcome_text(js['metrics'])}"
    elif name == "fig-conflict":
        what = (f"seed {js['figure_seed']} ({js['figure_seed_rule']}): monitor off "
                f"{outcome_text(js['off']['metrics'])}; on {outcome_text(js['on']['metrics'])}")
    elif "runs" in js:
        what = "; ".join(f"{r['label']}: {outcome_text(r['metrics'])}" for r in js["runs"])
    elif "rows" in js:
        what = f"{len(js['rows'])} cells of {js['table']} ({js['episodes']} episodes each)"
    else:
        what = ", ".join(e["env"] for e in js.get("envs", []))
    return f"| {name} | {what} | [{png}]({png}) |"


def _composite_compute(name: str, results: Path) -> str:
    """The compute time recorded in a composite figure's cached runs and count cells."""
    folder = Path(results) / "figures" / name
    runs = [(_load(p) or {}).get("record", {}).get("metrics", {}).get("wall_time")
            for p in sorted((folder / "episodes").glob("*.json"))]
    cells = [(_load(p) or {}).get("wall_s") for p in sorted((folder / "cells").glob("*.json"))]
    if not runs and not cells:
        return "-"
    parts = []
    if runs:
        known = [w for w in runs if isinstance(w, (int, float))]
        parts.append(f"{sum(known):.1f} ({len(runs)} runs)")
    if cells:
        known = [w for w in cells if isinstance(w, (int, float))]
        parts.append(f"{sum(known):.0f} ({len(cells)} count cells)" if len(known) == len(cells)
                     else f"{len(cells)} count cells: not recorded")
    return " + ".join(parts)


def render_summary(results, summary: dict | None = None) -> str:
    results = Path(results)
    if summary is None:
        summary = _load(results / "summary.json") or {"items": [], "command": "-", "wall_s": None}
    lines = ["# Reproduction summary", "",
             f"Written by `{summary['command']}` (one resumable run of every table and figure; "
             "cached cells, current figures and cached runs are reused, so \"this run\" is "
             "mostly reading caches).  \"Recorded compute time\": the wall time stored when "
             "the result was computed: a table cell's `wall_s` (cells computed before it was "
             "recorded: not recorded), a figure's episode simulation (`metrics.wall_time`, "
             "drawing not included), a composite figure's runs and count cells.", "",
             "| item | command | this run [s] | cached before the run | recorded compute time [s] |",
             "|---|---|---|---|---|"]
    for it in summary["items"]:
        name = it["name"]
        if name in TABLES:
            ok, n, wall = _cells_status(name, results, summary.get("seed", 0))
            cached = f"{it.get('cached_cells', '-')} of {n} cells"
            comp = "not recorded" if wall is None else f"{wall:.0f}"
        elif name in FIGURES:
            js = _load(results / "figures" / f"{name}.json") or {}
            wall = (js.get("metrics") or {}).get("wall_time")
            cached = "yes" if it.get("cached") else "no"
            comp = "-" if wall is None else f"{wall:.1f} (the episode)"
        else:
            cached, comp = it.get("cached", "-"), _composite_compute(name, results)
        lines.append(f"| {name} | `{it['command']}` | {it['wall_s']:.1f} | {cached} | {comp} |")
    lines += ["", f"Total wall time of this run: {summary['wall_s']} s.", ""]
    for name in [n for n in (it["name"] for it in summary["items"]) if n in TABLES]:
        lines += [f"## {table_caption(name, results)}", "", *table_rows(name, results), ""]
    if any(it["name"] == "fig-conflict" for it in summary["items"]):
        lines += ["## Fig. ConflictRes: counts, conflict monitor off vs on", "", *conflict_rows(results), ""]
    lines += ["## Figures", "", "| figure | outcome | file |", "|---|---|---|"]
    for it in summary["items"]:
        if it["name"] not in TABLES:
            lines.append(_figure_line(it["name"], results))
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ README
_BLOCK = re.compile(r"(<!-- generated:([a-z0-9-]+) -->\n)(.*?)(<!-- /generated -->)", re.S)


#: the generated blocks `readme_blocks` renders
README_BLOCKS = ("table-comparison", "table-bumper", "fig-conflict-counts")


def readme_blocks(results) -> dict[str, str]:
    """The README's generated blocks, rendered from the files in ``results``."""
    results = Path(results)
    return {"table-comparison": "\n".join(table_rows("table-comparison", results)) + "\n",
            "table-bumper": "\n".join(table_rows("table-bumper", results)) + "\n",
            "fig-conflict-counts": "\n".join(conflict_rows(results)) + "\n"}


def read_readme(path) -> str:
    """The text of the README at ``path``, checked as `update_readme` needs it: a readable
    UTF-8 file holding at least one ``<!-- generated:NAME -->`` block, every NAME one of
    `README_BLOCKS`.  Raises `InvalidParameterError` saying what is wrong.  Called by the CLI
    before ``reproduce all`` starts, so that a README that does not exist, is not text or
    has nothing to rewrite fails in a second, not after the whole run."""
    path = Path(path)
    what = f"--readme {str(path)!r}"
    if not path.exists():
        raise InvalidParameterError(f"{what} does not exist; name the README whose generated "
                                    f"blocks to rewrite")
    if not path.is_file():
        raise InvalidParameterError(f"{what} is not a regular file")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InvalidParameterError(f"{what} is not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:
        raise InvalidParameterError(f"{what} cannot be read ({exc.strerror or exc})") from None
    names = [m.group(2) for m in _BLOCK.finditer(text)]
    if not names:
        raise InvalidParameterError(
            f"{what} has no generated block to rewrite (a block is '<!-- generated:NAME -->' "
            f"... '<!-- /generated -->', NAME one of {', '.join(README_BLOCKS)})")
    unknown = sorted(set(names) - set(README_BLOCKS))
    if unknown:
        raise InvalidParameterError(f"{what}: README block(s) {', '.join(map(repr, unknown))} "
                                    f"have no renderer (valid: {', '.join(README_BLOCKS)})")
    return text


def render_readme(text: str, results) -> str:
    """``text`` with every ``<!-- generated:NAME -->`` block replaced by `readme_blocks`."""
    blocks = readme_blocks(results)

    def sub(m):
        name = m.group(2)
        if name not in blocks:
            raise InvalidParameterError(f"README block {name!r} has no renderer ({', '.join(blocks)})")
        return m.group(1) + blocks[name] + m.group(4)
    return _BLOCK.sub(sub, text)


def update_readme(path, results) -> bool:
    """Rewrite the generated blocks of the README at ``path``; True when it changed."""
    path = Path(path)
    text = read_readme(path)
    new = render_readme(text, results)
    if new != text:
        atomic_write_text(path, new)
    return new != text
