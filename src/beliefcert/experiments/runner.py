"""Run a named experiment (a paper table or figure) and write JSON, Markdown and plots."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import UnknownNameError
from . import FIGURES, TABLES, Figure, Table


def _fmt(x) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"


def _slug(cell) -> str:
    raw = f"{cell.env}_{cell.label}"
    return "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in raw)


def fingerprint(cell) -> dict:
    """What a cached cell's numbers depend on besides its options: the problem's parameters
    (after ``env_overrides``) and, for BCLF controllers, the checkpoint file (sha256 prefixes),
    plus the package version.  A cell whose fingerprint changed is recomputed."""
    import dataclasses
    import hashlib

    from .. import __version__, problems
    from ..control import registry

    prob = problems.make(cell.env, **cell.env_overrides)
    if dataclasses.is_dataclass(prob):
        params = {f.name: getattr(prob, f.name) for f in dataclasses.fields(prob)}
    else:                                                        # pragma: no cover
        params = repr(prob)
    text = json.dumps(params, sort_keys=True,
                      default=lambda v: v.tolist() if isinstance(v, np.ndarray) else repr(v)).encode()
    fp = {"version": __version__, "problem": hashlib.sha256(text).hexdigest()[:16]}
    if "model" in registry.spec(cell.controller).options:
        from ..learning.checkpoint import default_model_path
        model = Path(cell.options.get("model") or default_model_path(prob))
        fp["model"] = hashlib.sha256(model.read_bytes()).hexdigest()[:16] if model.is_file() else None
    return fp


def run_table(table: Table, out: Path, *, episodes: int | None = None, workers: int = 1,
              seed: int = 0, only: list[str] | None = None, echo=print) -> dict:
    """Evaluate every cell (or those whose label/env/controller contains an ``only`` string).

    Each finished cell is saved under ``out/<table>/cells/``; a rerun with the same episodes,
    seed, options and `fingerprint` (problem parameters, checkpoint, version) reuses it, so an
    interrupted reproduction resumes where it stopped.  A code change that alters behaviour
    without changing those needs the stale cells deleted by hand."""
    from ..evaluate import evaluate

    episodes = episodes or table.episodes
    cell_dir = out / table.name / "cells"
    cell_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for cell in table.cells:
        if only and not any(o in f"{cell.env} {cell.controller} {cell.label}" for o in only):
            continue
        key = {"episodes": episodes, "seed": seed, "options": cell.options,
               "env_overrides": cell.env_overrides, "controller": cell.controller,
               "fingerprint": fingerprint(cell)}
        path = cell_dir / f"{_slug(cell)}.json"
        cached = json.loads(path.read_text()) if path.exists() else None
        if cached is not None and cached.get("key") == json.loads(json.dumps(key)):
            js = cached["result"]
            echo(f"  {cell.env:<10} {cell.label:<20} (cached) reach={js['reach']:.2f} "
                 f"avoid={js['avoid']:.2f} success={js['success']:.2f}")
        else:
            res = evaluate(cell.env, cell.controller, episodes=episodes, seed=seed, workers=workers,
                           options=cell.options, env_overrides=cell.env_overrides, progress=True)
            js = res.to_json()
            path.write_text(json.dumps({"key": key, "result": js}, default=str))
            echo(f"  {cell.env:<10} {cell.label:<20} reach={res.reach:.2f} avoid={res.avoid:.2f} "
                 f"success={res.success:.2f}")
        rows.append({"env": cell.env, "label": cell.label, "controller": cell.controller,
                     "options": js["options"], "reach": js["reach"], "avoid": js["avoid"],
                     "success": js["success"], "path_length_mean": js["path_length_mean"],
                     "path_length_std": js["path_length_std"], "n_infeasible": js["n_infeasible"],
                     "paper": table.paper.get((cell.env, cell.label))})
    result = {"name": table.name, "title": table.title, "episodes": episodes, "seed": seed, "rows": rows}
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{table.name}.json").write_text(json.dumps(result, indent=1, default=str))
    (out / f"{table.name}.md").write_text(markdown(result))
    return result


def markdown(result: dict) -> str:
    lines = [f"**{result['title']}** ({result['episodes']} episodes, seed {result['seed']})", "",
             "| env | controller | reach | avoid | success | path length (successful) | paper (reach / avoid / SR or PL) |",
             "|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        pl = "-" if r["path_length_mean"] is None else f"{r['path_length_mean']:.2f} +- {r['path_length_std']:.2f}"
        paper = "-" if r["paper"] is None else " / ".join(_fmt(v) for v in r["paper"])
        lines.append(f"| {r['env']} | {r['label']} | {_fmt(r['reach'])} | {_fmt(r['avoid'])} | "
                     f"{_fmt(r['success'])} | {pl} | {paper} |")
    return "\n".join(lines) + "\n"


def run_figure(fig: Figure, out: Path, echo=print) -> dict:
    from .. import problems
    from ..plots import animate_episode, plot_episode
    from ..sim import simulate

    problem = problems.make(fig.env, **fig.env_overrides)
    traj = simulate(problem, fig.controller, seed=fig.seed, controller_options=fig.options,
                    record_particles=300)
    out.mkdir(parents=True, exist_ok=True)
    plot_episode(traj, str(out / f"{fig.name}.png"))
    animate_episode(traj, str(out / f"{fig.name}.gif"))
    (out / f"{fig.name}.json").write_text(json.dumps(traj.to_json(), default=str))
    echo(f"  wrote {out / fig.name}.png/.gif/.json: {traj.metrics}")
    return traj.to_json()


def reproduce(name: str, out: str = "out/reproduce", **kw) -> dict:
    """Run the named table or figure; returns its result dictionary."""
    path = Path(out)
    if name in TABLES:
        return run_table(TABLES[name], path, **kw)
    if name in FIGURES:
        return run_figure(FIGURES[name], path, echo=kw.get("echo", print))
    raise UnknownNameError("experiment", name, sorted(TABLES) + sorted(FIGURES))
