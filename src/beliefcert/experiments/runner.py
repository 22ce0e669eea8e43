"""Run a named experiment (a paper table or figure) and write JSON, Markdown and plots.

What a run guarantees (issue 12):

* **Nothing half-written.**  Every file (cells, ``<table>.json``/``.md``, figure ``.png``/
  ``.gif``/``.json``) is written to a temporary file beside it and renamed into place
  (`beliefcert.io`), so a killed run leaves each file either as it was or complete.  Temporary
  files a killed run left behind are removed by the next run in that folder.
* **Nothing lost.**  Each finished cell is saved at once under ``<out>/<table>/cells/`` in a
  file named by its configuration (``<slug>__e<episodes>_s<seed>.json``), so an interrupted
  run resumes where it stopped and runs with different ``--episodes``/``--seed`` never
  overwrite each other's cells.  The older name ``<slug>.json`` is still read when its stored
  key matches, so caches written before the rename still count.
* **Nothing trusted blindly.**  A cached cell is used only when its key (episodes, seed,
  options as given and with every default resolved, problem fingerprint, ...) matches and
  its result passes `check_cell_result` (the right types, finite rates in [0, 1] that agree with the per-episode records, the
  per-episode seeds of ``SeedSequence(seed)``).  A file that is not such a cell (truncated,
  empty, not JSON, NaN, the wrong shape) is reported by path in one line, moved aside to
  ``<file>.corrupt-<n>`` and recomputed.
* **One run per folder.**  The output folder is locked (`beliefcert.io.FolderLock`) for the
  whole run; a second run into it fails at once with `FolderLockedError` (CLI exit 2).
* **Fail before the work.**  Episodes, workers, seed, ``only`` and the output folder are
  checked before anything runs.
* **A partial table says so.**  A ``--only`` run updates its cells and rebuilds the table from
  every valid cached cell of the same configuration; cells not computed yet are listed under
  ``"missing"`` in the JSON and as "not computed" rows in the Markdown.  A complete table on
  disk is never replaced by an incomplete one: that goes to ``<table>.partial.json/.md``.
"""
from __future__ import annotations

import json
import math
import numbers
import os
import re
import time
from pathlib import Path

import numpy as np

from .. import validate
from ..errors import BeliefCertError, InvalidParameterError, UnknownNameError
from ..io import (FolderLock, atomic_write_json, atomic_write_text, check_output_dir,
                  check_output_path, json_safe)
from . import COMPOSITES, FIGURES, TABLES, Figure, Table

#: cell files larger than this are not read (a 100-episode cell is about 30 kB)
MAX_CELL_BYTES = 256 * 2**20

#: the temporary files of `beliefcert.io.atomic_path`: ".<name>.<random>.tmp<suffix>"
_TEMP_RE = re.compile(r"^\..+\.[A-Za-z0-9_]+\.tmp(\.[A-Za-z0-9]+)?$")


def _fmt(x) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"


def _name(cell) -> str:
    """The environment name of a cell or figure (``env``: a registered name or a problem
    object, whose ``name`` is used)."""
    from ..evaluate import problem_name
    return problem_name(cell.env)


def _slug(cell) -> str:
    raw = f"{_name(cell)}_{cell.label}"
    return "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in raw)


def cell_path(cell_dir: Path, cell, episodes: int, seed: int) -> Path:
    """The cache file of ``cell`` evaluated with ``episodes`` episodes from ``seed``."""
    return Path(cell_dir) / f"{_slug(cell)}__e{int(episodes)}_s{int(seed)}.json"


def stream_path(cell_dir: Path, cell, episodes: int, seed: int) -> Path:
    """The per-episode JSON-lines stream of a cell being computed (removed once the cell file
    is written; see `beliefcert.stream`)."""
    return cell_path(cell_dir, cell, episodes, seed).with_suffix(".jsonl")


class _LazyExecutor:
    """The run's executor, made on first use (a table whose cells are all cached starts no
    Ray instance) and closed when the run ends."""

    def __init__(self, name: str, address: str | None, workers: int):
        self.name, self.address, self.workers, self.ex = name, address, workers, None

    def get(self):
        if self.name == "local":
            return "local"
        if self.ex is None:
            from ..executors import make_executor
            from ..resources import usable_cores

            ncpu = min(self.workers, usable_cores()) if self.workers > 1 else None
            self.ex = make_executor(self.name, self.address, num_cpus=ncpu)
        return self.ex

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        if self.ex is not None:
            self.ex.close()
            self.ex = None


def legacy_cell_path(cell_dir: Path, cell) -> Path:
    """The file name used before cells were keyed by episodes and seed (still read)."""
    return Path(cell_dir) / f"{_slug(cell)}.json"


def parameter_hash(prob) -> str:
    """sha256 prefix of a problem's parameters (its dataclass fields, as sorted JSON; arrays
    as lists; a non-dataclass problem by its ``repr``)."""
    import dataclasses
    import hashlib

    if dataclasses.is_dataclass(prob):
        params = {f.name: getattr(prob, f.name) for f in dataclasses.fields(prob)}
    else:
        params = repr(prob)
    text = json.dumps(params, sort_keys=True,
                      default=lambda v: v.tolist() if isinstance(v, np.ndarray) else repr(v)).encode()
    return hashlib.sha256(text).hexdigest()[:16]


def fingerprint(cell) -> dict:
    """What a cached cell's numbers depend on besides its options: the problem's parameters
    (after ``env_overrides``) and, for BCLF controllers, the checkpoint file (sha256 prefixes),
    plus the package version.  A cell whose fingerprint changed is recomputed.  ``cell.env``
    is a registered name or a problem object; for an object the fingerprint also records its
    class (``module:qualname``); for a name it is exactly as before."""
    import hashlib

    from .. import __version__
    from ..control import registry
    from ..evaluate import make_problem, problem_class

    prob = make_problem(cell.env, cell.env_overrides)
    fp = {"version": __version__, "problem": parameter_hash(prob)}
    if not isinstance(cell.env, str):      # a problem object: its class too (names: unchanged)
        fp["class"] = problem_class(prob)
    if "model" in registry.spec(cell.controller).options:
        from ..learning.checkpoint import default_model_path
        model = Path(cell.options.get("model") or default_model_path(prob))
        fp["model"] = hashlib.sha256(model.read_bytes()).hexdigest()[:16] if model.is_file() else None
    return fp


def resolved_options(controller: str, options: dict) -> dict:
    """Every option of ``controller`` as a run with ``options`` uses it: the given ones over
    the defaults of its options dataclass (`beliefcert.control.registry.resolve_options`), as
    JSON data."""
    from ..control import registry
    return json.loads(json.dumps(registry.resolve_options(controller, **options), default=str))


def config_key(cell, **extra) -> dict:
    """What any cached result of ``cell`` depends on, as JSON data (non-finite values as text,
    `beliefcert.io.nonfinite_as_text`): the controller, its options as given *and* with every
    default resolved (`resolved_options`), the overrides and the `fingerprint`, plus
    ``extra`` (a cell's episodes and seed, a run's seed).  With the defaults in the key,
    changing one in code (say ``OursOptions.eta``) makes every result that relied on it stale
    instead of reusing numbers computed under the old default."""
    from ..io import nonfinite_as_text
    key = {**extra, "options": cell.options,
           "resolved": resolved_options(cell.controller, cell.options),
           "env_overrides": cell.env_overrides, "controller": cell.controller,
           "fingerprint": fingerprint(cell)}
    return json.loads(json.dumps(nonfinite_as_text(key), default=str))


def cell_key(cell, episodes: int, seed: int) -> dict:
    """The key stored with a cell (`config_key` with its episodes and seed): a cached result
    is reused only when it is equal (as JSON).  Cells written before ``resolved`` was part of
    the key still count when the options their result records (``result.options``, the
    resolved options of that run) stand for today's (`stored_key`)."""
    return config_key(cell, episodes=episodes, seed=seed)


def stored_key(data: dict, controller: str) -> dict:
    """The key of the cell file ``data`` (``{"key": ..., "result": ...}``) in today's format.

    A key written before ``resolved`` was part of it (every cell shipped under ``results/``
    up to this change) gets it from the options the result records, which `evaluate` has
    always stored fully resolved; `ControllerOptions.from_record` maps options renamed since
    to their new names and fills options added since with the value that reproduces the
    behaviour from before they existed.  So such a cell matches exactly when it was computed
    with the option values a run would use today."""
    key = data["key"]
    if "resolved" in key:
        return key
    recorded = data["result"].get("options") if isinstance(data["result"], dict) else None
    if not isinstance(recorded, dict):
        return key                        # not comparable: stays unequal to today's key
    from ..control import registry
    try:
        cls = registry.spec(controller).options_class
    except BeliefCertError:
        return key
    return {**key, "resolved": cls.from_record(recorded)}


# ------------------------------------------------------------------ cell files
class _Unusable(Exception):
    """A cell file that is not a valid cell (the message says why)."""


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_real(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)


def check_cell_result(result, cell, key: dict) -> None:
    """Raise ``ValueError`` (saying what is wrong) unless ``result`` is a valid evaluation of
    ``cell`` under ``key``: the fields the table uses have the right types, every number is
    finite, the rates lie in [0, 1] and equal the means of the per-episode records, the path
    length statistics and infeasible count agree with them, and the per-episode seeds are the
    ones `beliefcert.evaluate.episode_seeds` gives for the key's (seed, episodes)."""
    from ..evaluate import episode_seeds

    if not isinstance(result, dict):
        raise ValueError(f"result is a {type(result).__name__}, not an object")
    if result.get("env") != _name(cell) or result.get("controller") != cell.controller:
        raise ValueError(f"result is for {result.get('env')!r}/{result.get('controller')!r}, "
                         f"not {_name(cell)!r}/{cell.controller!r}")
    if not isinstance(result.get("options"), dict):
        raise ValueError("result.options is not an object")
    for name in ("episodes", "seed"):
        if name in result and result[name] != key[name]:
            raise ValueError(f"result.{name} = {result[name]!r} but the key says {key[name]!r}")
    per = result.get("per_episode")
    if not isinstance(per, list) or len(per) != key["episodes"]:
        raise ValueError(f"per_episode is not a list of {key['episodes']} records")
    seeds = episode_seeds(key["seed"], key["episodes"])
    for i, (e, s) in enumerate(zip(per, seeds)):
        if not isinstance(e, dict):
            raise ValueError(f"per_episode[{i}] is not an object")
        if e.get("seed") != s:
            raise ValueError(f"per_episode[{i}].seed = {e.get('seed')!r}, expected {s}")
        for flag in ("reached", "avoided", "success"):
            if not isinstance(e.get(flag), bool):
                raise ValueError(f"per_episode[{i}].{flag} is not true/false")
        if e["success"] != (e["reached"] and e["avoided"]):
            raise ValueError(f"per_episode[{i}]: success != reached and avoided")
        if not _is_real(e.get("path_length")) or e["path_length"] < 0:
            raise ValueError(f"per_episode[{i}].path_length is not a finite number >= 0")
        if not _is_int(e.get("n_infeasible")) or e["n_infeasible"] < 0:
            raise ValueError(f"per_episode[{i}].n_infeasible is not an integer >= 0")
    for rate, flag in (("reach", "reached"), ("avoid", "avoided"), ("success", "success")):
        v = result.get(rate)
        if not _is_real(v) or not 0.0 <= v <= 1.0:
            raise ValueError(f"{rate} = {v!r} is not a number in [0, 1]")
        if not _close(v, float(np.mean([e[flag] for e in per]))):
            raise ValueError(f"{rate} = {v!r} disagrees with the per-episode records")
    pl = np.array([e["path_length"] for e in per if e["success"]], dtype=float)
    for name, want in (("path_length_mean", pl.mean() if pl.size else None),
                       ("path_length_std", pl.std() if pl.size else None)):
        v = result.get(name)
        if want is None:
            if v is not None:
                raise ValueError(f"{name} = {v!r} but no episode succeeded")
        elif not _is_real(v) or not _close(v, float(want)):
            raise ValueError(f"{name} = {v!r} disagrees with the per-episode records")
    n_inf = result.get("n_infeasible")
    if not _is_int(n_inf) or n_inf != sum(e["n_infeasible"] for e in per):
        raise ValueError(f"n_infeasible = {n_inf!r} disagrees with the per-episode records")


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a number in strict JSON")


def read_cell(path: Path, cell, key: dict) -> tuple[str, dict | None, str]:
    """Look at one cell file: ``("ok", result, "")`` when it is a valid cell for ``key``,
    ``("absent", None, "")``, ``("stale", None, why)`` for a valid cell file of another
    configuration (left alone or overwritten by the recomputation), or ``("corrupt", None,
    why)`` for anything that is not a cell file (never raises)."""
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        return "absent", None, ""
    try:
        if not path.is_file():
            raise _Unusable("not a regular file")
        size = path.stat().st_size
        if size == 0:
            raise _Unusable("empty file")
        if size > MAX_CELL_BYTES:
            raise _Unusable(f"{size} bytes, more than a cell file can hold")
        try:
            data = json.loads(path.read_bytes().decode("utf-8"), parse_constant=_reject_constant)
        except UnicodeDecodeError:
            raise _Unusable("not UTF-8 text") from None
        except ValueError as exc:       # JSONDecodeError, NaN/Infinity
            raise _Unusable(f"not valid JSON: {exc}") from None
        except RecursionError:
            raise _Unusable("JSON nested too deeply") from None
        if not isinstance(data, dict) or not isinstance(data.get("key"), dict) \
                or "result" not in data:
            raise _Unusable("not a cell file (expected an object with 'key' and 'result')")
        if stored_key(data, cell.controller) != key:
            return "stale", None, "written for another configuration"
        try:
            check_cell_result(data["result"], cell, key)
        except ValueError as exc:
            raise _Unusable(str(exc)) from None
        return "ok", data["result"], ""
    except _Unusable as exc:
        return "corrupt", None, str(exc)
    except OSError as exc:
        return "corrupt", None, f"unreadable: {exc.strerror or exc}"


def _set_aside(path: Path) -> Path:
    n = 1
    while True:
        aside = path.with_name(f"{path.name}.corrupt-{n}")
        if not aside.exists() and not aside.is_symlink():
            os.replace(path, aside)
            return aside
        n += 1


def _cached(cell_dir: Path, cell, key: dict, echo) -> dict | None:
    """The valid cached result of ``cell`` for ``key``, or None; unusable files are reported
    (one line each) and moved aside so they are recomputed."""
    for path in (cell_path(cell_dir, cell, key["episodes"], key["seed"]), legacy_cell_path(cell_dir, cell)):
        status, result, why = read_cell(path, cell, key)
        if status == "ok":
            return result
        if status == "corrupt":
            why = why if len(why) <= 160 else why[:157] + "..."
            aside = _set_aside(path)
            echo(f"  warning: cell file {path} is unusable ({why}); moved it to {aside.name}, "
                 f"recomputing")
    return None


def _remove_temps(folder: Path) -> None:
    """Remove the temporary files a killed run left in ``folder`` (we hold its lock)."""
    if not folder.is_dir():
        return
    for p in folder.iterdir():
        if _TEMP_RE.match(p.name) and p.is_file() and not p.is_symlink():
            try:
                p.unlink()
            except OSError:
                pass


# ------------------------------------------------------------------ tables
def _select(table: Table, only) -> list[int]:
    if only is None:
        return list(range(len(table.cells)))
    if isinstance(only, str):
        only = [only]
    try:
        only = list(only)
    except TypeError:
        raise InvalidParameterError(f"only must be a list of strings, got {only!r}") from None
    if not only or any(not isinstance(o, str) or not o.strip() for o in only):
        raise InvalidParameterError(f"only must be a non-empty list of non-empty strings, got {only!r}")
    chosen = [i for i, c in enumerate(table.cells)
              if any(o in f"{_name(c)} {c.controller} {c.label}" for o in only)]
    if not chosen:
        envs = sorted({_name(c) for c in table.cells})
        ctrls = sorted({c.controller for c in table.cells})
        labels = list(dict.fromkeys(c.label for c in table.cells))
        raise InvalidParameterError(
            f"only {only!r} matches no cell of {table.name} (a cell is selected when one of the "
            f"strings occurs in 'ENV CONTROLLER LABEL'); envs: {', '.join(envs)}; controllers: "
            f"{', '.join(ctrls)}; labels: {', '.join(labels)}")
    return chosen


def _check_table_args(table: Table, episodes, workers, seed) -> tuple[int, int, int]:
    episodes = table.episodes if episodes is None else validate.count("episodes", episodes)
    return episodes, validate.count("workers", workers), validate.seed(seed)


def _check_out(out) -> Path:
    if not isinstance(out, (str, os.PathLike)) or str(out) == "":
        raise InvalidParameterError(f"out must be a folder path, got {out!r}")
    return check_output_dir(out, what="output folder")


def _is_complete_table(path: Path, name: str) -> bool:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return (isinstance(data, dict) and data.get("name") == name and isinstance(data.get("rows"), list)
            and not data.get("missing"))


def run_table(table: Table, out: Path, *, episodes: int | None = None, workers: int = 1,
              seed: int = 0, only: list[str] | None = None, echo=print,
              executor: str = "local", address: str | None = None) -> dict:
    """Evaluate every cell (or those whose label/env/controller contains an ``only`` string)
    and write ``<out>/<table>.json`` and ``.md``; returns the table dictionary.

    ``episodes`` (None: the table's, else an integer >= 1), ``workers`` (>= 1), ``seed``,
    ``only`` and ``out`` are checked before any work.  Each finished cell is saved under
    ``out/<table>/cells/``; a rerun with the same episodes, seed, options and `fingerprint`
    (problem parameters, checkpoint, version) reuses it, so an interrupted reproduction resumes
    where it stopped.  The table is rebuilt from every valid cached cell of this configuration,
    so a ``only`` run never drops the other cells; cells without a result are listed under
    ``"missing"``.  A code change that alters behaviour without changing the fingerprint needs
    the stale cells deleted by hand.

    While a cell runs, its finished episodes stream to ``cells/<cell>.jsonl`` beside the cell
    file (`beliefcert.stream`), so a run killed inside a cell loses only the episodes in
    flight: the rerun resumes that cell from its stream.  A stream of another configuration or
    a damaged one is moved aside (``.old-<n>``) and the cell restarted; a truncated last line
    is moved to ``.truncated-<n>``.  Once the cell file is written the stream is deleted (the
    cell file holds every per-episode record).

    ``executor`` (``local`` or ``ray``, with ``address``) says where the episodes run; one Ray
    instance serves every cell of the run (see `beliefcert.executors`)."""
    from ..evaluate import evaluate
    from ..executors import check_executor

    episodes, workers, seed = _check_table_args(table, episodes, workers, seed)
    executor, address = check_executor(executor, address)
    chosen = _select(table, only)
    slugs = [_slug(c) for c in table.cells]
    if len(set(slugs)) != len(slugs):
        dup = sorted({s for s in slugs if slugs.count(s) > 1})
        raise InvalidParameterError(f"table {table.name}: cells share the file name(s) {dup}")
    out = _check_out(out)
    table_dir, cell_dir = out / table.name, out / table.name / "cells"
    json_path, md_path = out / f"{table.name}.json", out / f"{table.name}.md"
    partial_json, partial_md = out / f"{table.name}.partial.json", out / f"{table.name}.partial.md"
    for p in (json_path, md_path, partial_json, partial_md):
        check_output_path(p, what="table file")
    for d in (table_dir, cell_dir):
        check_output_dir(d, what="cell folder")

    with FolderLock(out), _LazyExecutor(executor, address, workers) as lazy:
        for d in (out, table_dir, cell_dir):
            _remove_temps(d)
        cell_dir.mkdir(parents=True, exist_ok=True)
        keys = [cell_key(c, episodes, seed) for c in table.cells]
        results: dict[int, dict] = {}
        for i in chosen:
            cell, key = table.cells[i], keys[i]
            js = _cached(cell_dir, cell, key, echo)
            if js is not None:
                echo(f"  {_name(cell):<10} {cell.label:<20} (cached) reach={js['reach']:.2f} "
                     f"avoid={js['avoid']:.2f} success={js['success']:.2f}")
            else:
                live = stream_path(cell_dir, cell, episodes, seed)
                t0 = time.perf_counter()
                res = evaluate(cell.env, cell.controller, episodes=episodes, seed=seed, workers=workers,
                               options=cell.options, env_overrides=cell.env_overrides, progress=True,
                               executor=lazy.get(), stream=live, restart_stream=True)
                js = json.loads(json.dumps(res.to_json(), default=str))
                try:
                    check_cell_result(js, cell, key)
                except ValueError as exc:               # pragma: no cover - a bug, not an input
                    raise BeliefCertError(f"cell {_name(cell)}/{cell.label}: the evaluation gave an "
                                          f"invalid result ({exc}); not cached") from None
                # wall_s: this computation's wall time (episodes resumed from a stream not included)
                atomic_write_json(cell_path(cell_dir, cell, episodes, seed),
                                  {"key": key, "result": js, "wall_s": round(time.perf_counter() - t0, 2)})
                live.unlink(missing_ok=True)         # the cell file now holds every episode
                echo(f"  {_name(cell):<10} {cell.label:<20} reach={res.reach:.2f} avoid={res.avoid:.2f} "
                     f"success={res.success:.2f}")
            results[i] = js
        for i, cell in enumerate(table.cells):        # the cells this run did not touch
            if i not in results:
                js = _cached(cell_dir, cell, keys[i], echo)
                if js is not None:
                    results[i] = js

        rows, missing = [], []
        for i, cell in enumerate(table.cells):
            js = results.get(i)
            if js is None:
                missing.append({"env": _name(cell), "label": cell.label, "controller": cell.controller})
                continue
            rows.append({"env": _name(cell), "label": cell.label, "controller": cell.controller,
                         "options": js["options"], "reach": js["reach"], "avoid": js["avoid"],
                         "success": js["success"], "path_length_mean": js["path_length_mean"],
                         "path_length_std": js["path_length_std"], "n_infeasible": js["n_infeasible"],
                         "paper": table.paper.get((_name(cell), cell.label))})
        result = {"name": table.name, "title": table.title, "episodes": episodes, "seed": seed,
                  "rows": rows}
        if missing:
            result["missing"] = missing
        md = markdown(result, table)
        text = json.dumps(result, indent=1, default=str, allow_nan=False)
        if missing and _is_complete_table(json_path, table.name):
            atomic_write_text(partial_json, text)
            atomic_write_text(partial_md, md)
            echo(f"  table incomplete ({len(missing)} of {len(table.cells)} cells not computed for "
                 f"{episodes} episodes, seed {seed}): kept the complete {json_path.name}, wrote "
                 f"{partial_json.name} and {partial_md.name}")
        else:
            atomic_write_text(json_path, text)
            atomic_write_text(md_path, md)
            for p in (partial_json, partial_md):
                if p.is_file():
                    p.unlink()
    return result


def markdown(result: dict, table: Table | None = None) -> str:
    """The table as Markdown; cells listed under ``result["missing"]`` appear as "not
    computed" rows (in the order of ``table``'s cells when it is given, else at the end)."""
    missing = result.get("missing") or []
    lines = [f"**{result['title']}** ({result['episodes']} episodes, seed {result['seed']})", ""]
    if missing:
        total = len(result["rows"]) + len(missing)
        lines += [f"_Incomplete: {len(missing)} of {total} cells not computed yet._", ""]
    lines += ["| env | controller | reach | avoid | success | path length (successful) | paper (reach / avoid / SR or PL) |",
              "|---|---|---|---|---|---|---|"]
    entries = [(r["env"], r["label"], r) for r in result["rows"]] + \
              [(m["env"], m["label"], None) for m in missing]
    if table is not None:
        order = {(_name(c), c.label): i for i, c in enumerate(table.cells)}
        entries.sort(key=lambda e: order.get((e[0], e[1]), len(order)))
    for env, label, r in entries:
        if r is None:
            paper = table.paper.get((env, label)) if table is not None else None
            paper = "-" if paper is None else " / ".join(_fmt(v) for v in paper)
            lines.append(f"| {env} | {label} | not computed | | | | {paper} |")
            continue
        pl = "-" if r["path_length_mean"] is None else f"{r['path_length_mean']:.2f} +- {r['path_length_std']:.2f}"
        paper = "-" if r["paper"] is None else " / ".join(_fmt(v) for v in r["paper"])
        lines.append(f"| {r['env']} | {r['label']} | {_fmt(r['reach'])} | {_fmt(r['avoid'])} | "
                     f"{_fmt(r['success'])} | {pl} | {paper} |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ figures
def figure_key(fig: Figure) -> dict:
    """What a figure's episode depends on (stored in its JSON as ``"key"``)."""
    from . import Cell
    from .composite import run_key

    return {**run_key(Cell(fig.env, fig.controller, fig.name, fig.options, fig.env_overrides),
                      fig.seed), "record_particles": FIGURE_PARTICLES}


#: particles recorded per snapshot for a figure's plot and animation
FIGURE_PARTICLES = 300


def figure_is_current(fig: Figure, out) -> bool:
    """True when ``out`` holds the figure's PNG, GIF and a JSON written for its current
    `figure_key` (so `beliefcert reproduce all` need not simulate it again)."""
    out = Path(out)
    paths = [out / f"{fig.name}{ext}" for ext in (".png", ".gif", ".json")]
    if not all(p.is_file() and p.stat().st_size > 0 for p in paths):
        return False
    from .composite import check_outcome_metrics

    try:
        data = json.loads(paths[2].read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    if not (isinstance(data, dict) and data.get("key") == figure_key(fig)):
        return False
    try:       # what the summary reads of it (a damaged one is drawn again, not read)
        check_outcome_metrics(data.get("metrics"))
    except ValueError:
        return False
    return True


def run_figure(fig: Figure, out: Path, echo=print, *, reuse: bool = False) -> dict:
    """Simulate the figure's episode and write ``<out>/<name>.png``, ``.gif`` and ``.json``
    (paths checked before the simulation; the folder locked while it runs).  The JSON holds
    the episode's time series and its ``"key"`` (`figure_key`); with ``reuse`` a figure whose
    files are current (`figure_is_current`) is not simulated again."""
    from ..evaluate import make_problem
    from ..plots import animate_episode, plot_episode
    from ..sim import simulate

    out = _check_out(out)
    targets = [out / f"{fig.name}{ext}" for ext in (".png", ".gif", ".json")]
    for p in targets:
        check_output_path(p, what="figure file")
    with FolderLock(out):
        _remove_temps(out)
        if reuse and figure_is_current(fig, out):
            js = json.loads(targets[2].read_text(encoding="utf-8"))
            echo(f"  {fig.name}: current (cached), {js.get('metrics')}")
            return js
        problem = make_problem(fig.env, fig.env_overrides)
        traj = simulate(problem, fig.controller, seed=fig.seed, controller_options=fig.options,
                        record_particles=FIGURE_PARTICLES)
        plot_episode(traj, str(targets[0]))
        animate_episode(traj, str(targets[1]))
        js = json.loads(json.dumps(traj.to_json(), default=str))
        js["key"] = figure_key(fig)
        js = json_safe(js)
        atomic_write_json(targets[2], js)
    echo(f"  wrote {out / fig.name}.png/.gif/.json: {traj.metrics}")
    return js


def reproduce(name: str, out: str = "out/reproduce", *, episodes: int | None = None,
              workers: int = 1, seed: int = 0, only: list[str] | None = None, echo=print,
              executor: str = "local", address: str | None = None, results=None) -> dict:
    """Run the named table or figure into the folder ``out``; returns its result dictionary.

    Everything is checked before the work (see `run_table`): an unknown name raises
    `UnknownNameError`, a bad count, seed, ``only`` or output folder `InvalidParameterError`,
    a folder in use by another run `beliefcert.io.FolderLockedError`.  ``episodes`` and
    ``only`` apply to tables; a figure is one fixed episode and refuses them (a composite
    figure: ``episodes`` only for fig-conflict's counts, ``workers`` for its evaluations;
    ``results``: where fig-boxplot finds the cached tables, default the parent of ``out``).
    ``executor`` and ``address``: where a table's episodes run (`beliefcert.executors`); a
    figure runs here.  ``"all"`` runs every table and figure (`summary.run_all`; ``out`` is
    the results folder: tables there, figures in ``out/figures``)."""
    if name == "all":
        if episodes is not None or only is not None:
            raise InvalidParameterError("all runs every table at its own episode count; episodes "
                                        "and only apply to one table")
        from .summary import run_all
        return run_all(out, workers=workers, seed=seed, echo=echo, executor=executor, address=address)
    if name in TABLES:
        return run_table(TABLES[name], out, episodes=episodes, workers=workers, seed=seed,
                         only=only, echo=echo, executor=executor, address=address)
    if name in FIGURES:
        if episodes is not None or only is not None:
            raise InvalidParameterError(
                f"{name} is a figure (one episode, seed {FIGURES[name].seed}); episodes and only "
                f"apply to tables ({', '.join(sorted(TABLES))})")
        return run_figure(FIGURES[name], out, echo=echo)
    if name in COMPOSITES:
        if only is not None:
            raise InvalidParameterError(f"{name} is a figure; only applies to tables "
                                        f"({', '.join(sorted(TABLES))})")
        from .composite import run_composite
        return run_composite(COMPOSITES[name], out, episodes=episodes, workers=workers,
                             results=results, echo=echo)
    raise UnknownNameError("experiment", name, ["all"] + sorted(TABLES) + sorted(FIGURES) + sorted(COMPOSITES))
