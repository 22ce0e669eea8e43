"""Safe file output: atomic writes, output paths checked before the work, folder locks.

Every file the library writes goes through `atomic_write_text` / `atomic_write_bytes` or the
`atomic_path` context manager (for writers that want a file name, such as matplotlib): the
data is written to a temporary file in the destination folder and moved into place with
``os.replace``, so a reader (or a resumed run) sees either the old file or the complete new
one, never a truncated one.

`check_output_path` is called *before* a long run starts, so that an unwritable place or an
unsupported format fails in a second instead of after the results are computed.
`FolderLock` keeps two runs from writing into the same output folder at once.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Iterator

from .errors import InvalidParameterError


def _tmp_in(path: Path) -> Path:
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}",
                                dir=str(path.parent))
    os.close(fd)
    # mkstemp makes the file 0600; give it the mode a plain open() would (0666 less the umask)
    os.chmod(name, 0o666 & ~_umask())
    return Path(name)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix); on success rename it to ``path``.

    The parent folder is created; on an exception the temporary file is removed and ``path``
    is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_in(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file + fsync + rename)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def json_safe(obj):
    """``obj`` as strict JSON data: NaN and inf become None, numpy scalars Python numbers;
    dicts, lists and tuples are walked (tuples become lists)."""
    import math

    import numpy as np

    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def nonfinite_as_text(obj):
    """``obj`` with every non-finite float written as the text ``"inf"``, ``"-inf"`` or
    ``"nan"`` (dicts, lists and tuples walked; tuples become lists).

    For option and parameter values in records (``relocalize=inf``, ``depart=inf``,
    ``--set ig_hysteresis=inf``): strict JSON has no infinity, and `json_safe`'s None would
    read back as "the default"; the options and fields that admit inf also accept the text
    "inf", so the record stays what was run and compares equal to the next run's."""
    import math

    import numpy as np

    if isinstance(obj, dict):
        return {k: nonfinite_as_text(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [nonfinite_as_text(v) for v in obj]
    if isinstance(obj, (float, np.floating)) and not math.isfinite(obj):
        return "nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    return obj


def atomic_write_json(path: str | os.PathLike, obj, **kw) -> Path:
    """``json.dumps(obj, **kw)`` written atomically (NaN/inf are refused: strict JSON)."""
    kw.setdefault("allow_nan", False)
    return atomic_write_text(path, json.dumps(obj, **kw))


def check_output_path(path: str | os.PathLike, *, what: str = "output",
                      suffixes: tuple[str, ...] | None = None) -> Path:
    """Check, before any work, that ``path`` can be written; returns it as a `Path`.

    Raises `InvalidParameterError` when the path is an existing folder, when its suffix is
    not one of ``suffixes`` (lower-case, with the dot), or when the nearest existing parent is
    not a writable folder.  Nothing is created.
    """
    _check_name(path, what)
    p = Path(path)
    if str(path) == "" or p.name == "":
        raise InvalidParameterError(f"{what}: empty file name")
    if p.is_dir():
        raise InvalidParameterError(f"{what} {str(p)!r} is a folder, not a file")
    if suffixes is not None and p.suffix.lower() not in suffixes:
        raise InvalidParameterError(
            f"{what} {str(p)!r}: unsupported format {p.suffix or '(no extension)'!r}; "
            f"use one of {', '.join(suffixes)}")
    _check_writable_parent(p.parent, what, p)
    return p


def check_output_dir(path: str | os.PathLike, *, what: str = "output folder") -> Path:
    """Check that ``path`` is (or can be created as) a writable folder."""
    _check_name(path, what)
    p = Path(path)
    if str(path) == "":
        raise InvalidParameterError(f"{what}: empty folder name")
    if p.exists() and not p.is_dir():
        raise InvalidParameterError(f"{what} {str(p)!r} exists and is not a folder")
    if p.is_dir():
        if not os.access(p, os.W_OK | os.X_OK):
            raise InvalidParameterError(f"{what} {str(p)!r} is not writable")
        _probe(p, what, p)
        return p
    _check_writable_parent(p.parent, what, p)
    return p


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether two paths name one file: equal once made absolute with symbolic links and
    ``..`` resolved, or (both existing) the same inode (a hard link)."""
    if os.path.realpath(os.path.abspath(a)) == os.path.realpath(os.path.abspath(b)):
        return True
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):
        return False


def check_distinct_files(outputs: dict, inputs: dict | None = None) -> None:
    """Refuse, before any work, two outputs that name one file (the second write would
    replace the first) and an output that names a file an input flag reads (the output would
    replace it: ``--json m.pt --model m.pt``).  ``outputs`` and ``inputs`` map a flag to its
    path (None: not given); a flag in both (``--stream``, read and appended) is compared
    with the other flags only."""
    outs = [(k, v) for k, v in outputs.items() if v is not None and str(v) != ""]
    ins = [(k, v) for k, v in (inputs or {}).items() if v is not None and str(v) != ""]
    for i, (ka, a) in enumerate(outs):
        for kb, b in outs[i + 1:]:
            if same_file(a, b):
                raise InvalidParameterError(
                    f"{ka} and {kb} name the same file {str(a)!r} (the second write would "
                    f"replace the first); give each its own file")
        for kb, b in ins:
            if kb != ka and same_file(a, b):
                raise InvalidParameterError(
                    f"{ka} {str(a)!r} is the file {kb} reads (writing there would destroy it); "
                    f"give {ka} another file")


#: room a temporary name beside a file needs (``.<name>.<8 random>.tmp<suffix>``, `_tmp_in`)
_TMP_EXTRA = 16


def _check_name(path, what: str) -> None:
    """Names the operating system would refuse later: NUL bytes, names too long (with the
    temporary name `atomic_path` writes first), characters the file system cannot encode."""
    text = os.fspath(path) if isinstance(path, os.PathLike) else path
    if not isinstance(text, str):
        raise InvalidParameterError(f"{what} must be a path (a string), got {path!r}")
    if "\0" in text:
        raise InvalidParameterError(f"{what} {text!r}: a path cannot contain a NUL character")
    try:
        os.fsencode(text)
    except UnicodeError:
        raise InvalidParameterError(f"{what} {text!r}: not encodable as a file name") from None
    p = Path(text)
    try:
        name_max = os.pathconf(".", "PC_NAME_MAX")
        path_max = os.pathconf(".", "PC_PATH_MAX")
    except (OSError, ValueError, AttributeError):
        name_max, path_max = 255, 4096
    for part in p.parts:
        if len(os.fsencode(part)) + _TMP_EXTRA + len(os.fsencode(p.suffix)) > name_max:
            raise InvalidParameterError(
                f"{what}: the name {part[:40]!r}... is too long (at most about "
                f"{name_max - _TMP_EXTRA - len(p.suffix)} bytes)")
    if len(os.fsencode(str(p.absolute()))) + _TMP_EXTRA > path_max:
        raise InvalidParameterError(f"{what}: the path is too long (at most {path_max} bytes)")


def _probe(q: Path, what: str, target: Path) -> None:
    """Create and remove a file in folder ``q``: `os.access` trusts permission bits (and says
    yes to root everywhere, /proc included); the disk has the last word."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".beliefcert-probe.", dir=str(q))
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InvalidParameterError(
            f"{what} {str(target)!r}: cannot create files in {str(q)!r} ({exc.strerror})") from None


def _check_writable_parent(parent: Path, what: str, target: Path) -> None:
    q = parent if str(parent) else Path(".")
    while not q.exists():
        if q.parent == q:
            break
        q = q.parent
    if not q.is_dir():
        raise InvalidParameterError(f"{what} {str(target)!r}: {str(q)!r} is not a folder")
    if not os.access(q, os.W_OK | os.X_OK):
        raise InvalidParameterError(f"{what} {str(target)!r}: {str(q)!r} is not writable")
    _probe(q, what, target)


#: file suffixes an animation may have: `beliefcert.plots.animate_episode` writes with
#: matplotlib's PillowWriter as a GIF
ANIMATION_FORMATS = (".gif",)


def plot_formats() -> tuple[str, ...]:
    """File suffixes a figure may have: what ``Figure.savefig`` of this matplotlib can write
    (``.pgf`` only when its TeX system is installed, since it fails without one).  Used by
    the preflight of ``--plot``: a name without one of these suffixes is refused, never
    completed with a guessed ``.png``."""
    import shutil

    import matplotlib
    from matplotlib.figure import Figure

    out = []
    for ext in sorted(Figure().canvas.get_supported_filetypes()):
        if ext == "pgf" and shutil.which(str(matplotlib.rcParams.get("pgf.texsystem", "xelatex"))) is None:
            continue
        out.append("." + ext)
    return tuple(out)


class FolderLock:
    """An exclusive, non-blocking lock on a folder (``<folder>/.lock``, ``fcntl.flock``).

    The lock is held by an open file descriptor, so it is released when the process ends,
    however it ends (no stale lock after a crash or ``kill -9``).  A second holder gets
    `FolderLockedError` at once.
    """

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        self._fh = None

    def __enter__(self) -> "FolderLock":
        import fcntl

        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            fh = open(self.folder / ".lock", "a+")
        except OSError as exc:
            raise InvalidParameterError(
                f"cannot lock {str(self.folder)!r}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            fh.close()
            raise FolderLockedError(
                f"{str(self.folder)!r} is in use by {holder}; wait for that run to finish or "
                f"choose another --out") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}\n")
        fh.flush()
        self._fh = fh
        return self

    def __exit__(self, *exc) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


class FolderLockedError(InvalidParameterError):
    """An output folder is locked by another running process."""
