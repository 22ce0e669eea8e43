"""Per-episode JSON-lines streams: results written as they arrive, and resumed from.

A stream file holds one header line and then one line per finished episode::

    {"format": "beliefcert-episodes", "version": 1, "config": {env, controller, options,
     env_overrides, seed, episodes, n_particles, fingerprint}}
    {"i": 7, "seed": 1234567, "metrics": {...EpisodeMetrics...}}
    ...

Lines are appended in the order episodes finish (any order; the index says which), each
batch flushed and ``fsync``-ed before the next one is run for, so a killed run loses only the
episodes in flight.  Opening an existing stream for the same configuration resumes it: every
valid line is reused and only the missing indices are run; the final result is identical to
an uninterrupted run's (episode ``i`` always has seed ``episode_seed(seed, i)``; floats
round-trip exactly through JSON).

* A **truncated last line** (no final newline: the run was killed while writing it) is cut
  off and kept in ``<file>.truncated-<n>``, with a `StreamWarning`, once the header line has
  shown the file to be this configuration's stream (or the whole file is the start of that
  header); any other file is refused untouched.
* A stream of **another configuration**, a file that is not a stream, or a complete line that
  is not a valid episode of this configuration (wrong seed, out-of-range or repeated index,
  missing or mistyped metric) is refused with `InvalidParameterError` (CLI exit 2) naming
  the file and the line, unless ``restart=True``: then the file is moved aside to
  ``<file>.old-<n>`` (nothing is deleted) and a new stream is started.
* The file is locked (``fcntl.flock``) while a run appends to it: a second run on the same
  file fails at once with `FolderLockedError`.
"""
from __future__ import annotations

import dataclasses
import json
import math
import numbers
import os
import warnings
from pathlib import Path

from .errors import InvalidParameterError
from .sim import BELIEF_GOAL, BELIEF_GOAL_LEGACY, EpisodeMetrics

FORMAT = "beliefcert-episodes"
VERSION = 1
#: stream files larger than this are not read (one episode line is about 350 bytes)
MAX_STREAM_BYTES = 2 * 2**30

_BOOL = ("reached", "avoided", "success", "entered_goal")
_INT = ("seed", "n_measurements", "n_recoveries", "n_infeasible", "n_filter_modified")
_FLOAT = ("path_length", "duration", "wall_time")
_FIELDS = tuple(f.name for f in dataclasses.fields(EpisodeMetrics))


class StreamWarning(UserWarning):
    """A damaged tail of a stream file was set aside."""


class _Bad(Exception):
    pass


def plain_metrics(m: EpisodeMetrics) -> dict:
    """The metrics as JSON-ready Python scalars (numpy scalars converted)."""
    d = dataclasses.asdict(m)
    for k in _BOOL:
        d[k] = bool(d[k])
    for k in _INT:
        d[k] = int(d[k])
    for k in _FLOAT:
        d[k] = float(d[k])
    d["terminated"] = str(d["terminated"])
    d["t_goal"] = None if d["t_goal"] is None else float(d["t_goal"])
    return d


def _real(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)


def metrics_from(d, where: str) -> EpisodeMetrics:
    """`EpisodeMetrics` from a stream line's ``metrics`` object (raises `_Bad`)."""
    if not isinstance(d, dict) or set(d) != set(_FIELDS):
        got = sorted(d) if isinstance(d, dict) else type(d).__name__
        raise _Bad(f"{where}: metrics must have exactly the fields {list(_FIELDS)}, got {got}")
    for k in _BOOL:
        if not isinstance(d[k], bool):
            raise _Bad(f"{where}: metrics.{k} is not true/false")
    for k in _INT:
        if not isinstance(d[k], int) or isinstance(d[k], bool) or d[k] < 0:
            raise _Bad(f"{where}: metrics.{k} is not an integer >= 0")
    for k in _FLOAT:
        if not _real(d[k]) or d[k] < 0:
            raise _Bad(f"{where}: metrics.{k} is not a finite number >= 0")
    if not isinstance(d["terminated"], str):
        raise _Bad(f"{where}: metrics.terminated is not a string")
    if d["t_goal"] is not None and not _real(d["t_goal"]):
        raise _Bad(f"{where}: metrics.t_goal is not a finite number or null")
    if d["success"] != (d["reached"] and d["avoided"]):
        raise _Bad(f"{where}: success != reached and avoided")
    vals = dict(d)
    if vals["terminated"] == BELIEF_GOAL_LEGACY:   # a line written before the rename
        vals["terminated"] = BELIEF_GOAL
    for k in _FLOAT:
        vals[k] = float(vals[k])
    if vals["t_goal"] is not None:
        vals["t_goal"] = float(vals["t_goal"])
    return EpisodeMetrics(**vals)


def _reject_constant(name):
    raise ValueError(f"{name} is not a number in strict JSON")


def _aside(path: Path, tag: str) -> Path:
    n = 1
    while True:
        p = path.with_name(f"{path.name}.{tag}-{n}")
        if not p.exists() and not p.is_symlink():
            return p
        n += 1


def _diff(a: dict, b: dict) -> list[str]:
    keys = sorted(set(a) | set(b)) if isinstance(a, dict) and isinstance(b, dict) else ["config"]
    return [k for k in keys if not isinstance(a, dict) or a.get(k) != b.get(k)]


class EpisodeStream:
    """An open, locked stream file: ``resumed`` holds the episodes it already had."""

    def __init__(self, path, config: dict, *, restart: bool = False):
        self.path = Path(path)
        self.config = json.loads(json.dumps(config, default=str))
        self.resumed: dict[int, EpisodeMetrics] = {}
        self.set_aside: list[Path] = []
        self._fh = None
        try:
            self._open(restart)
        except BaseException:
            self.close()
            raise

    # ---------------------------------------------------------------- opening
    def _lock(self):
        import fcntl

        from .io import FolderLockedError

        p = self.path
        if p.is_symlink() or (p.exists() and not p.is_file()):
            raise InvalidParameterError(f"stream file {str(p)!r} is not a regular file")
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            fh = open(p, "a+b")
        except OSError as exc:
            raise InvalidParameterError(f"cannot open stream file {str(p)!r}: "
                                        f"{exc.strerror or exc}") from None
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            raise FolderLockedError(f"stream file {str(p)!r} is in use by another run") from None
        self._fh = fh

    def _open(self, restart: bool) -> None:
        self._lock()
        try:
            self._read()
        except _Bad as exc:
            if not restart:
                raise InvalidParameterError(
                    f"{exc}; delete or move the file, or rerun with --restart-stream "
                    f"(restart_stream=True) to set it aside and start over") from None
            self._fh.close()
            self._fh = None
            aside = _aside(self.path, "old")
            os.replace(self.path, aside)
            self.set_aside.append(aside)
            warnings.warn(f"{exc}; moved it to {aside.name} and started a new stream",
                          StreamWarning, stacklevel=4)
            self.resumed = {}
            self._lock()
            self._write_header()

    def _read(self) -> None:
        """Check the file, then resume from it.  Nothing is changed before the header line
        has shown the file to be this configuration's stream: an incomplete last line is set
        aside only then (a file given as --stream by mistake, a checkpoint or a --json result
        without a final newline, is refused as it is, not cut at its last newline)."""
        fh, where = self._fh, str(self.path)
        size = os.fstat(fh.fileno()).st_size
        if size > MAX_STREAM_BYTES:
            raise _Bad(f"stream file {where!r} has {size} bytes, more than a stream may hold")
        fh.seek(0)
        data = fh.read()
        cut = data.rfind(b"\n") + 1
        complete, tail = data[:cut], data[cut:]
        if not complete:
            # no complete line: empty, or a run stopped while writing this header
            if tail and not self._header_line().startswith(tail):
                raise _Bad(f"{where!r} is not a beliefcert episode stream (no header line)")
            if tail:
                self._set_tail_aside(tail, cut)
            self._write_header()
            return
        lines = complete.split(b"\n")[:-1]
        try:
            head = json.loads(lines[0].decode("utf-8"), parse_constant=_reject_constant)
        except (UnicodeDecodeError, ValueError, RecursionError):
            raise _Bad(f"{where!r} is not a beliefcert episode stream (line 1 is not JSON)") from None
        if not isinstance(head, dict) or head.get("format") != FORMAT:
            raise _Bad(f"{where!r} is not a beliefcert episode stream (no header line)")
        if head.get("version") != VERSION:
            raise _Bad(f"{where!r}: stream version {head.get('version')!r}, expected {VERSION}")
        if head.get("config") != self.config:
            raise _Bad(f"{where!r} holds episodes of another configuration (differs in: "
                       f"{', '.join(_diff(head.get('config'), self.config))})")
        if tail:
            self._set_tail_aside(tail, cut)
        from .evaluate import episode_seed

        episodes, seed = int(self.config["episodes"]), int(self.config["seed"])
        for n, raw in enumerate(lines[1:], start=2):
            at = f"{where}, line {n}"
            try:
                rec = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
            except (UnicodeDecodeError, ValueError, RecursionError):
                raise _Bad(f"{at}: not valid JSON") from None
            if not isinstance(rec, dict) or set(rec) != {"i", "seed", "metrics"}:
                raise _Bad(f"{at}: not an episode line (expected i, seed, metrics)")
            i = rec["i"]
            if not isinstance(i, int) or isinstance(i, bool) or not 0 <= i < episodes:
                raise _Bad(f"{at}: episode index {i!r} is not in [0, {episodes})")
            if i in self.resumed:
                raise _Bad(f"{at}: episode {i} appears twice")
            want = episode_seed(seed, i)
            if rec["seed"] != want:
                raise _Bad(f"{at}: episode {i} has seed {rec['seed']!r}, expected {want}")
            m = metrics_from(rec["metrics"], at)
            if m.seed != want:
                raise _Bad(f"{at}: metrics.seed {m.seed} is not the episode seed {want}")
            self.resumed[i] = m

    def _header_line(self) -> bytes:
        head = {"format": FORMAT, "version": VERSION, "config": self.config}
        return (json.dumps(head, allow_nan=False) + "\n").encode("utf-8")

    def _write_header(self) -> None:
        self._append([self._header_line().decode("utf-8")[:-1]])

    def _set_tail_aside(self, tail: bytes, cut: int) -> None:
        """Move an incomplete last line (a run stopped while writing it) to
        ``<file>.truncated-<n>`` and cut the stream back to its last complete line."""
        fh = self._fh
        aside = _aside(self.path, "truncated")
        aside.write_bytes(tail)
        fh.truncate(cut)
        fh.flush()
        os.fsync(fh.fileno())
        self.set_aside.append(aside)
        warnings.warn(f"stream file {self.path}: its last line was incomplete (a run was "
                      f"stopped while writing it); moved it to {aside.name}", StreamWarning,
                      stacklevel=6)

    # ---------------------------------------------------------------- writing
    def _append(self, lines: list[str]) -> None:
        fh = self._fh
        fh.seek(0, os.SEEK_END)
        fh.write("".join(line + "\n" for line in lines).encode("utf-8"))
        fh.flush()
        os.fsync(fh.fileno())

    def write(self, items) -> None:
        """Append ``[(index, EpisodeMetrics), ...]`` (one line each, then one fsync)."""
        lines = []
        for i, m in items:
            d = plain_metrics(m)
            lines.append(json.dumps({"i": int(i), "seed": d["seed"], "metrics": d},
                                    allow_nan=False))
        if lines:
            self._append(lines)

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
