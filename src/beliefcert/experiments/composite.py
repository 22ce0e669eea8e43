"""The paper's composite figures (issue 10): several runs or cached results in one figure.

* ``fig-conflict`` (Fig. ConflictRes): the same post-bump start (`scenarios.BumperRightBump`)
  with the BCLF conflict monitor off (``conflict_time = 0``) and on (the default 1 s), plus the
  counts over 100 episodes from such starts (trapped / reached / avoided), monitor off vs on.
* ``fig-boxplot`` (Fig. boxplots_merged): path lengths of every cell of ``table-bumper``, read
  from its cached cells (nothing is simulated).
* ``fig-antenna-all`` (Fig. AntennaSim): every Antenna controller of ``table-comparison`` from
  the same seed (same true start and initial belief), one panel each.
* ``fig-envs`` (Fig. envs): Lightdark, Antenna and Bumper with their goal and avoid sets and the
  initial belief.

**Caching.**  Each simulated run is saved as a *run record* (plain JSON: metrics, time series,
the true path, the first and last particle snapshots) under ``<out>/<figure>/episodes/`` with the
key it was computed for (controller, options, seed, problem fingerprint, checkpoint, version,
see `runner.fingerprint`); a rerun reuses a record whose key matches, so a figure is redrawn
without simulating and an interrupted run resumes.  The conflict counts are `Cell`s cached as
table cells are (`runner`), in ``<out>/<figure>/cells/``.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from ..errors import BeliefCertError, InvalidParameterError
from ..io import FolderLock, atomic_write_json, atomic_write_text, check_output_dir, check_output_path
from . import TABLES, Cell, Composite

#: particles kept per snapshot in a run record
SNAPSHOT = 400


# ------------------------------------------------------------------ run records
def run_record(traj, label: str = "") -> dict:
    """A trajectory as plain JSON: enough to redraw any of these figures."""
    def snap(P):
        P = np.asarray(P, float)
        step = max(1, len(P) // SNAPSHOT)
        return P[::step][:SNAPSHOT].round(4).tolist()

    W = [None if not math.isfinite(w) else float(w) for w in np.asarray(traj.W, float)]
    R = [None if not math.isfinite(r) else float(r) for r in np.asarray(traj.R_eps, float)]
    return {"env": traj.problem.name, "controller": traj.controller, "label": label,
            "seed": int(traj.metrics.seed), "metrics": traj.metrics.to_dict(),
            "t": np.asarray(traj.t, float).round(6).tolist(), "W": W, "R_eps": R,
            "mode": list(traj.mode), "mean": np.asarray(traj.mean, float).round(5).tolist(),
            "true_state": np.asarray(traj.true_state, float).round(5).tolist(),
            "x_fine": np.asarray(traj.x_fine, float).round(5).tolist(),
            "particles_first": snap(traj.particles[0]) if traj.particles else [],
            "particles_last": snap(traj.particles[-1]) if traj.particles else []}


def run_key(cell: Cell, seed: int) -> dict:
    """What a run record depends on (compared as JSON): `runner.config_key` with the seed,
    so, as for a table cell, a default changed in code makes the runs and figures that
    relied on it stale."""
    from .runner import config_key

    return config_key(cell, seed=int(seed))


def _read_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return None


#: the outcome fields of a run record's metrics the figures read, with their types
_METRICS = {"success": bool, "reached": bool, "avoided": bool, "terminated": str,
            "duration": float, "path_length": float, "seed": int}


def check_outcome_metrics(m) -> None:
    """Raise ValueError unless ``m`` holds the outcome fields the figures and the summary
    read (`_METRICS`, of their types; numbers finite)."""
    if not isinstance(m, dict):
        raise ValueError("'metrics' is not an object")
    for k, kind in _METRICS.items():
        v = m.get(k)
        ok = (isinstance(v, bool) if kind is bool else isinstance(v, str) if kind is str
              else isinstance(v, int) and not isinstance(v, bool) and v >= 0 if kind is int
              else isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v))
        if not ok:
            raise ValueError(f"metrics {k!r} must be {kind.__name__}, got {v!r}")


def check_run_record(rec) -> None:
    """Raise ValueError saying what is wrong unless ``rec`` is a run record as `run_record`
    writes it: what the figures draw from it (metrics' outcome fields of the right types,
    the time series of one length, the paths and particle snapshots finite 2-D arrays).  A
    cached record is drawn without being simulated again, so a damaged one (NaN, a list
    where a number belongs, a field missing) must be refused here, not met by a plot."""
    if not isinstance(rec, dict):
        raise ValueError("the record is not an object")
    check_outcome_metrics(rec.get("metrics"))
    for k in ("label", "controller", "env"):
        if not isinstance(rec.get(k), str):
            raise ValueError(f"{k!r} must be a text")
    t = rec.get("t")
    if not isinstance(t, list) or not t:
        raise ValueError("'t' must be a non-empty list")
    for k in ("t", "W", "R_eps", "mode"):
        v = rec.get(k)
        if not isinstance(v, list) or len(v) != len(t):
            raise ValueError(f"{k!r} must be a list as long as 't' ({len(t)})")
        if k == "mode":
            ok = all(isinstance(x, str) for x in v)
        else:
            ok = all((x is None and k != "t") or (isinstance(x, (int, float))
                     and not isinstance(x, bool) and math.isfinite(x)) for x in v)
        if not ok:
            raise ValueError(f"{k!r} holds an entry that is not a "
                             f"{'text' if k == 'mode' else 'finite number'}")
    for k in ("mean", "true_state", "x_fine", "particles_first", "particles_last"):
        v = rec.get(k)
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{k!r} is not an array of numbers") from None
        empty_ok = k.startswith("particles") and isinstance(v, list) and not v
        if not empty_ok and (a.ndim != 2 or a.shape[0] < 1 or not np.isfinite(a).all()):
            raise ValueError(f"{k!r} must be a finite 2-D array, got shape {a.shape}")


def cached_run(path: Path, cell: Cell, seed: int, echo=print) -> tuple[dict, bool]:
    """The run record of ``cell`` at ``seed``: read from ``path`` when its key matches and
    the record passes `check_run_record`, else simulated (particle snapshots recorded) and
    written there; a file that is no valid record is reported (one line) before it is
    replaced.  Returns ``(record, cached)``."""
    from ..evaluate import make_problem
    from ..sim import simulate

    key = run_key(cell, seed)
    data = _read_json(path)
    why = None
    if data is None and (path.exists() or path.is_symlink()):
        why = "not readable JSON"
    elif data is not None and not (isinstance(data, dict) and isinstance(data.get("key"), dict)):
        why = "not a run file (expected an object with 'key' and 'record')"
    elif isinstance(data, dict) and data.get("key") == key:
        try:
            check_run_record(data.get("record"))
            return data["record"], True
        except ValueError as exc:
            why = str(exc)
    if why is not None:
        echo(f"  warning: cached run {path} is unusable ({why[:160]}); recomputing it")
    problem = make_problem(cell.env, cell.env_overrides)
    traj = simulate(problem, cell.controller, seed=seed, controller_options=cell.options,
                    record_particles=SNAPSHOT)
    rec = run_record(traj, cell.label)
    atomic_write_json(path, {"key": key, "record": rec})
    echo(f"  {cell.label:<22} seed {seed}: {_outcome(rec['metrics'])} "
         f"({traj.metrics.wall_time:.1f} s)")
    return rec, False


def _outcome(m: dict) -> str:
    from ..plots import outcome_text
    return outcome_text(m)


def _slugify(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in text)


def _targets(out: Path, name: str, exts=(".png", ".json")) -> list[Path]:
    paths = [out / f"{name}{ext}" for ext in exts]
    for p in paths:
        check_output_path(p, what="figure file")
    return paths


# ------------------------------------------------------------------ fig-conflict
def conflict_cells(spec: Composite) -> tuple[Cell, Cell]:
    """The two configurations of Fig. ConflictRes: monitor off (``conflict_time = 0``) and on."""
    from .scenarios import BumperRightBump

    prm = spec.params
    env = BumperRightBump(**prm.get("env_overrides", {}))
    opts = dict(prm.get("options", {}))
    return (Cell(env, "ours", "monitor off", {**opts, "conflict_time": 0.0}),
            Cell(env, "ours", "monitor on", {**opts, "conflict_time": float(prm.get("conflict_time", 1.0))}))


def is_trapped(m: dict) -> bool:
    """Trapped: the episode ran to the timeout (the belief never entered S_b) and the true
    state is not in the goal at the end."""
    return m["terminated"] == "timeout" and not m["reached"]


def _count_row(label: str, res: dict, options: dict) -> dict:
    per = res["per_episode"]
    n = len(per)
    ok = [e["path_length"] for e in per if e["success"]]
    return {"label": label, "options": options, "episodes": n,
            "trapped": sum(is_trapped(e) for e in per),
            # trapped episodes in which the safety filter changed the input at least once (the
            # paper's trap is the filter blocking u_ref)
            "trapped_filter_acted": sum(is_trapped(e) and e["n_filter_modified"] > 0 for e in per),
            "reached": sum(e["reached"] for e in per),
            "avoided": sum(e["avoided"] for e in per), "success": sum(e["success"] for e in per),
            "path_length_median_successful": float(np.median(ok)) if ok else None}


def _run_count_cells(cells, cell_dir: Path, episodes: int, seed: int, workers: int, echo) -> list[dict]:
    """Evaluate (or read from the cache) each cell: the table runner's cell files and streams."""
    from ..evaluate import evaluate
    from .runner import _cached, cell_key, cell_path, check_cell_result, stream_path

    cell_dir.mkdir(parents=True, exist_ok=True)
    results = []
    for cell in cells:
        key = cell_key(cell, episodes, seed)
        js = _cached(cell_dir, cell, key, echo)
        if js is None:
            live = stream_path(cell_dir, cell, episodes, seed)
            t0 = time.perf_counter()
            res = evaluate(cell.env, cell.controller, episodes=episodes, seed=seed, workers=workers,
                           options=cell.options, progress=True, stream=live, restart_stream=True)
            js = json.loads(json.dumps(res.to_json(), default=str))
            try:
                check_cell_result(js, cell, key)
            except ValueError as exc:               # pragma: no cover - a bug, not an input
                raise BeliefCertError(f"{cell.label}: invalid evaluation ({exc})") from None
            atomic_write_json(cell_path(cell_dir, cell, episodes, seed),
                              {"key": key, "result": js, "wall_s": round(time.perf_counter() - t0, 2)})
            live.unlink(missing_ok=True)
            echo(f"  {cell.label:<12} {episodes} episodes: reach={js['reach']:.2f} avoid={js['avoid']:.2f}")
        else:
            echo(f"  {cell.label:<12} (cached) reach={js['reach']:.2f} avoid={js['avoid']:.2f}")
        results.append(js)
    return results


def counts_markdown(counts: dict) -> str:
    lines = [f"**{counts['title']}**", "",
             f"{counts['episodes']} episodes from the post-bump start, evaluation seed "
             f"{counts['seed']} (episode seeds `SeedSequence({counts['seed']}).spawn({counts['episodes']})`); "
             f"trapped = timeout with the true state outside the goal; \"filter acted\": trapped "
             f"episodes in which the safety filter changed the input at least once.", "",
             "| conflict monitor | trapped | trapped, filter acted | reached | avoided | success | median path (successful) [m] |",
             "|---|---|---|---|---|---|---|"]
    for r in counts["rows"]:
        pl = "-" if r["path_length_median_successful"] is None else f"{r['path_length_median_successful']:.2f}"
        n = r["episodes"]
        lines.append(f"| {r['label']} | {r['trapped']}/{n} | {r.get('trapped_filter_acted', '-')}/{r['trapped']} | "
                     f"{r['reached']}/{n} | {r['avoided']}/{n} | "
                     f"{r['success']}/{n} | {pl} |")
    return "\n".join(lines) + "\n"


def run_conflict(spec: Composite, out: Path, *, episodes: int | None = None, workers: int = 1,
                 echo=print) -> dict:
    """Fig. ConflictRes and its counts.

    **Figure seed** (a rule, not a choice): the first seed in ``params["figure_seeds"]`` whose
    run with the monitor off is trapped and whose run with the monitor on reaches the goal;
    if none in the range does, the first seed whose off-run is trapped (the figure then shows
    that the monitor did not help, and the title says so).  **Count seeds**: the evaluation
    seed ``params["count_seed"]`` (episode seeds spawned from it), disjoint from the figure
    range's seeds.  ``episodes`` overrides ``params["episodes"]`` (the smoke test's tiny budget)."""
    from ..evaluate import make_problem
    from ..plots import plot_conflict

    prm = spec.params
    episodes = int(prm.get("episodes", 100) if episodes is None else episodes)
    lo, hi = prm.get("figure_seeds", (0, 50))
    png, js_path = _targets(out, spec.name)
    cjson, cmd = _targets(out, f"{spec.name}-counts", (".json", ".md"))
    run_dir = out / spec.name / "episodes"
    check_output_dir(run_dir, what="run folder")
    off_cell, on_cell = conflict_cells(spec)
    chosen, scanned = None, []
    for seed in range(int(lo), int(hi)):
        off, _ = cached_run(run_dir / f"s{seed}_off.json", off_cell, seed, echo)
        if not is_trapped(off["metrics"]):
            scanned.append({"seed": seed, "off_trapped": False})
            continue
        on, _ = cached_run(run_dir / f"s{seed}_on.json", on_cell, seed, echo)
        scanned.append({"seed": seed, "off_trapped": True, "on_reached": on["metrics"]["reached"]})
        if chosen is None:
            chosen = (seed, off, on)
        if on["metrics"]["reached"]:
            chosen = (seed, off, on)
            break
    if chosen is None:
        raise BeliefCertError(f"{spec.name}: no seed in [{lo}, {hi}) is trapped with the monitor "
                              f"off; nothing to illustrate")
    seed, off, on = chosen
    results = _run_count_cells((off_cell, on_cell), out / spec.name / "cells", episodes,
                               int(prm.get("count_seed", 7000)), workers, echo)
    counts = {"name": f"{spec.name}-counts", "title": f"{spec.title}: counts, monitor off vs on",
              "episodes": episodes, "seed": int(prm.get("count_seed", 7000)),
              "rows": [_count_row(c.label, r, c.options) for c, r in zip((off_cell, on_cell), results)]}
    atomic_write_json(cjson, counts, indent=1)
    atomic_write_text(cmd, counts_markdown(counts))
    problem = make_problem(off_cell.env)
    plot_conflict(problem, off, on, str(png), counts=counts["rows"])
    result = {"name": spec.name, "title": spec.title, "figure_seed": seed,
              "figure_seed_rule": f"first seed in [{lo}, {hi}) trapped with the monitor off and "
                                  f"reaching with it on", "scanned": scanned,
              "escaped": bool(on["metrics"]["reached"]), "off": off, "on": on, "counts": counts}
    atomic_write_json(js_path, result)
    echo(f"  wrote {png.name}, {js_path.name} (seed {seed}; off: {_outcome(off['metrics'])}; "
         f"on: {_outcome(on['metrics'])}) and {cmd.name}")
    return result


# ------------------------------------------------------------------ fig-boxplot
def run_boxplot(spec: Composite, out: Path, *, results: Path, echo=print) -> dict:
    """Path-length box plots of every cell of ``params["table"]`` from its cached cells under
    ``results``.  A cell without a valid cached result of the table's configuration (episodes,
    seed, fingerprint) is an error naming the command that computes it."""
    from ..plots import plot_boxplot
    from .runner import _name, cell_key, cell_path, legacy_cell_path, read_cell

    prm = spec.params
    table = prm.get("table_obj") or TABLES[prm.get("table", "table-bumper")]
    episodes, seed = int(prm.get("episodes", table.episodes)), int(prm.get("seed", 0))
    png, js_path = _targets(out, spec.name)
    cell_dir = Path(results) / table.name / "cells"
    rows, missing = [], []
    for cell in table.cells:
        key = cell_key(cell, episodes, seed)
        res = None
        for p in (cell_path(cell_dir, cell, episodes, seed), legacy_cell_path(cell_dir, cell)):
            status, r, _ = read_cell(p, cell, key)
            if status == "ok":
                res = r
                break
        if res is None:
            missing.append(cell.label)
            continue
        paper = table.paper.get((_name(cell), cell.label))
        rows.append({"label": cell.label, "success": res["success"], "reach": res["reach"],
                     "avoid": res["avoid"],
                     "paths": [e["path_length"] for e in res["per_episode"] if e["success"]],
                     "paper_pl": None if paper is None else paper[2]})
    if missing:
        raise InvalidParameterError(
            f"{spec.name} draws the cached cells of {table.name} ({episodes} episodes, seed {seed}) "
            f"from {cell_dir}, but {len(missing)} are missing or stale: {', '.join(missing)}; run "
            f"`beliefcert reproduce {table.name} --out {results}` first")
    plot_boxplot(rows, str(png), title=f"{spec.title} ({episodes} episodes per cell, seed {seed}; "
                                       f"successful episodes only)")
    result = {"name": spec.name, "title": spec.title, "table": table.name, "episodes": episodes,
              "seed": seed, "rows": rows}
    atomic_write_json(js_path, result)
    echo(f"  wrote {png.name}, {js_path.name} from {len(rows)} cached cells of {table.name}")
    return result


# ------------------------------------------------------------------ fig-antenna-all
def antenna_cells(spec: Composite) -> list[Cell]:
    prm = spec.params
    if "cells" in prm:
        return list(prm["cells"])
    env = prm.get("env", "antenna")
    return [c for c in TABLES[prm.get("table", "table-comparison")].cells if c.env == env]


def run_panels(spec: Composite, out: Path, *, echo=print) -> dict:
    """Every controller from the same seed, one panel each (outcome in the title)."""
    from ..evaluate import make_problem
    from ..plots import plot_panels

    cells = antenna_cells(spec)
    png, js_path = _targets(out, spec.name)
    run_dir = out / spec.name / "episodes"
    check_output_dir(run_dir, what="run folder")
    records = []
    for cell in cells:
        rec, _ = cached_run(run_dir / f"{_slugify(cell.label)}_s{spec.seed}.json", cell, spec.seed, echo)
        records.append(rec)
    problem = make_problem(cells[0].env, cells[0].env_overrides)
    plot_panels(problem, records, str(png), title=f"{spec.title} (seed {spec.seed}: same true "
                                                  f"start and initial belief in every panel)")
    result = {"name": spec.name, "title": spec.title, "seed": spec.seed,
              "runs": [{"label": r["label"], "controller": r["controller"], "metrics": r["metrics"]}
                       for r in records]}
    atomic_write_json(js_path, result)
    echo(f"  wrote {png.name}, {js_path.name}")
    return result


# ------------------------------------------------------------------ fig-envs
def run_envs(spec: Composite, out: Path, *, echo=print) -> dict:
    """The environments with goal and avoid sets and the initial belief (seed ``spec.seed``:
    the belief and the true state of episode seed ``spec.seed``, drawn as `simulate` draws
    them)."""
    from ..belief import ParticleBelief
    from ..evaluate import make_problem
    from ..plots import plot_envs
    from ..sim import episode_streams

    png, js_path = _targets(out, spec.name)
    items, summary = [], []
    for env in spec.params.get("envs", ("lightdark", "antenna", "bumper")):
        p = make_problem(env, spec.params.get("env_overrides", {}).get(env, {}))
        r_true, _, r_belief, _ = episode_streams(spec.seed)
        x0 = p.initial_state(r_true)
        X = ParticleBelief.initial(p, r_belief).X
        step = max(1, len(X) // 1000)
        items.append({"problem": p, "particles": X[::step], "state": x0,
                      "title": f"Constrained {p.name.capitalize()} (N = {len(X)} particles)"})
        summary.append({"env": p.name, "n_particles": len(X), "true_state": x0.tolist()})
    plot_envs(items, str(png), title=spec.title)
    result = {"name": spec.name, "title": spec.title, "seed": spec.seed, "envs": summary}
    atomic_write_json(js_path, result)
    echo(f"  wrote {png.name}, {js_path.name}")
    return result


# ------------------------------------------------------------------ an example script
EXAMPLES = Path(__file__).resolve().parents[3] / "examples"


def _example_key(spec: Composite, episodes: int) -> dict:
    import hashlib

    from .. import __version__

    script = EXAMPLES / spec.params["script"]
    if not script.is_file():
        raise InvalidParameterError(
            f"{spec.name} runs {script}, which is not there (it ships with the source tree, "
            f"not with an installed wheel: run from a checkout of the repository)")
    return {"script": spec.params["script"], "sha256": hashlib.sha256(script.read_bytes()).hexdigest(),
            "episodes": episodes, "horizon": spec.params.get("horizon"), "version": __version__}


def run_example(spec: Composite, out: Path, *, episodes: int | None = None, echo=print) -> dict:
    """Run ``examples/<script>``'s ``reproduce(out, episodes, progress=True)`` (its figure,
    JSON and Markdown table named after the composite), unless ``out/<name>.json`` already
    records the same script (SHA-256), episode count and library version."""
    import importlib.util

    episodes = int(spec.params.get("episodes", 20)) if episodes is None else episodes
    png, js_path = _targets(out, spec.name)
    key = _example_key(spec, episodes)
    prev = _read_json(js_path)
    if isinstance(prev, dict) and prev.get("key") == key and png.is_file():
        echo(f"  {spec.name}: cached ({js_path.name} records the same script, episodes and version)")
        return prev
    script = EXAMPLES / spec.params["script"]
    mod_spec = importlib.util.spec_from_file_location(f"_beliefcert_example_{script.stem}", script)
    module = importlib.util.module_from_spec(mod_spec)
    import sys

    sys.modules[mod_spec.name] = module     # (dataclasses look their module up while defining)
    try:
        mod_spec.loader.exec_module(module)
    except BaseException:
        sys.modules.pop(mod_spec.name, None)
        raise
    kw = {"horizon": spec.params["horizon"]} if "horizon" in spec.params else {}
    result = module.reproduce(out, episodes=episodes, progress=True, **kw)
    result = {**result, "key": key}
    atomic_write_json(js_path, result)
    echo(f"  wrote {png.name}, {js_path.name}, {spec.name}.md")
    return result


# ------------------------------------------------------------------ dispatch
def run_composite(spec: Composite, out, *, episodes: int | None = None, workers: int = 1,
                  results=None, echo=print) -> dict:
    """Run one composite figure into the folder ``out`` (locked while it runs).  ``results``:
    the folder of the cached tables (fig-boxplot; default: the parent of ``out``)."""
    from .. import validate
    from .runner import _check_out, _remove_temps

    if episodes is not None:
        if spec.kind not in ("conflict", "example"):
            raise InvalidParameterError(f"{spec.name} has no episode count (episodes applies to "
                                        f"tables, fig-conflict's counts and fig-reuse's table)")
        episodes = validate.count("episodes", episodes)
    workers = validate.count("workers", workers)
    out = _check_out(out)
    results = out.parent if results is None else Path(results)
    with FolderLock(out):
        _remove_temps(out)
        if spec.kind == "conflict":
            return run_conflict(spec, out, episodes=episodes, workers=workers, echo=echo)
        if spec.kind == "boxplot":
            return run_boxplot(spec, out, results=results, echo=echo)
        if spec.kind == "panels":
            return run_panels(spec, out, echo=echo)
        if spec.kind == "envs":
            return run_envs(spec, out, echo=echo)
        if spec.kind == "example":
            return run_example(spec, out, episodes=episodes, echo=echo)
    raise InvalidParameterError(f"unknown composite kind {spec.kind!r}")  # pragma: no cover


def cache_status(spec: Composite, out) -> str:
    """What of a composite figure is cached in ``out`` now (for `summary`): its current run
    records and count cells; the seeds of fig-conflict are those its last JSON scanned."""
    from .runner import cell_key, cell_path, read_cell

    out = Path(out)
    run_dir = out / spec.name / "episodes"

    def current(path, cell, seed):
        data = _read_json(path)
        return isinstance(data, dict) and data.get("key") == run_key(cell, seed)

    if spec.kind == "envs":
        return "nothing to cache (drawn directly)"
    if spec.kind == "example":
        data = _read_json(out / f"{spec.name}.json")
        try:
            key = _example_key(spec, int(spec.params.get("episodes", 20)))
        except InvalidParameterError:
            return "script missing"
        return "current" if isinstance(data, dict) and data.get("key") == key else "not current"
    if spec.kind == "boxplot":
        return "draws the cached table cells"
    if spec.kind == "panels":
        cells = antenna_cells(spec)
        n = sum(current(run_dir / f"{_slugify(c.label)}_s{spec.seed}.json", c, spec.seed) for c in cells)
        return f"{n} of {len(cells)} runs"
    off_cell, on_cell = conflict_cells(spec)
    prev = _read_json(out / f"{spec.name}.json") or {}
    runs = [(s["seed"], k) for s in prev.get("scanned", []) for k in ("off", "on")
            if k == "off" or s.get("off_trapped")]
    n_runs = sum(current(run_dir / f"s{seed}_{k}.json", off_cell if k == "off" else on_cell, seed)
                 for seed, k in runs)
    episodes, seed = int(spec.params.get("episodes", 100)), int(spec.params.get("count_seed", 7000))
    n_cells = sum(read_cell(cell_path(out / spec.name / "cells", c, episodes, seed), c,
                            cell_key(c, episodes, seed))[0] == "ok" for c in (off_cell, on_cell))
    return f"{n_runs} of {len(runs)} runs (last scan), {n_cells} of 2 count cells"
