"""Run a named experiment (a paper table or figure) and write JSON, Markdown and plots."""
from __future__ import annotations

import json
import math
from pathlib import Path

from ..errors import UnknownNameError
from . import FIGURES, TABLES, Figure, Table


def _fmt(x) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"


def run_table(table: Table, out: Path, *, episodes: int | None = None, workers: int = 1,
              seed: int = 0, echo=print) -> dict:
    from ..evaluate import evaluate

    episodes = episodes or table.episodes
    rows = []
    for cell in table.cells:
        res = evaluate(cell.env, cell.controller, episodes=episodes, seed=seed, workers=workers,
                       options=cell.options, env_overrides=cell.env_overrides, progress=True)
        js = res.to_json()
        rows.append({"env": cell.env, "label": cell.label, "controller": cell.controller,
                     "options": js["options"], "reach": res.reach, "avoid": res.avoid,
                     "success": res.success, "path_length_mean": js["path_length_mean"],
                     "path_length_std": js["path_length_std"], "n_infeasible": js["n_infeasible"],
                     "paper": table.paper.get((cell.env, cell.label))})
        echo(f"  {cell.env:<10} {cell.label:<20} reach={res.reach:.2f} avoid={res.avoid:.2f} "
             f"success={res.success:.2f}")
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
