"""Atomic file writes: write a temp file beside the target, fsync it, rename over the target.

A reader (or a rerun after a killed job) sees either the old file or the complete new one, never a
half-written file. An :class:`OSError` without a file name (a full disk, a quota, an I/O error while the
temp file is written or synced) is raised again naming the target file, so its message says where.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from pathlib import Path
from typing import Iterator


def _default_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


_MODE = _default_mode()


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


#: Errors of writing data (not of the caller's own reads): a body's OSError of this kind names the target.
_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO, errno.EROFS}


def _named(exc: OSError, target: Path) -> OSError:
    """``exc`` again, naming ``target`` (same errno, so the same OSError subclass), cause kept."""
    new = OSError(exc.errno, exc.strerror or str(exc) or type(exc).__name__, str(target))
    new.__cause__ = exc
    return new


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path in the target's directory; on success it is renamed to ``path``.

    For writers that want a file name (pyarrow, OpenCV, trimesh). The caller writes the file; we fsync
    and rename. On any exception the temporary file is removed and the target is left untouched.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:
        if exc.filename is None:
            raise _named(exc, target) from exc
        raise
    os.close(fd)
    tmp = Path(tmp_name)
    os.chmod(tmp, _MODE)  # mkstemp makes 0600; give the file the permissions open() would
    try:
        try:
            yield tmp
        except OSError as exc:  # the caller's writer ran out of space (pyarrow, OpenCV, ... name no file)
            if exc.filename is None and exc.errno in _WRITE_ERRNOS:
                raise _named(exc, target) from exc
            raise
        try:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        except OSError as exc:
            if exc.filename is None:
                raise _named(exc, target) from exc
            raise
        os.replace(tmp, target)
        _fsync_dir(target.parent)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Atomically write ``data`` to ``path``."""
    with atomic_path(path) as tmp:
        try:
            with open(tmp, "wb") as fh:
                fh.write(data)
        except OSError as exc:
            if exc.filename is None or exc.filename == str(tmp):
                raise _named(exc, Path(path)) from exc
            raise


def write_text(path: str | os.PathLike, text: str) -> None:
    """Atomically write UTF-8 ``text`` to ``path``."""
    write_bytes(path, text.encode("utf-8"))


# ------------------------------------------------------------------------------------------- JSON

def non_finite(obj, where: str = "") -> tuple[str, float] | None:
    """The first non-finite number in ``obj`` (its dotted field and value), or None."""
    import math

    if isinstance(obj, float) or (hasattr(obj, "dtype") and getattr(obj, "shape", None) == ()):
        try:
            v = float(obj)
        except (TypeError, ValueError):
            return None
        return None if math.isfinite(v) else (where or "(the document)", v)
    if isinstance(obj, dict):
        for k, v in obj.items():
            hit = non_finite(v, f"{where}.{k}" if where else str(k))
            if hit:
                return hit
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            hit = non_finite(v, f"{where}[{i}]")
            if hit:
                return hit
    return None


def dumps(obj, where, **kw) -> str:
    """``json.dumps(obj, **kw)`` refusing NaN and infinities (JSON has neither: Python writes ``NaN``, which
    other readers refuse): an :class:`~orchardgen.errors.InputError` ``<where>: <field>: must be a finite
    number, got nan`` instead. numpy scalars are written as the Python numbers they hold."""
    import json

    from orchardgen.errors import InputError

    def default(o):
        if hasattr(o, "item") and getattr(o, "shape", None) == ():
            return o.item()
        if hasattr(o, "tolist"):
            return o.tolist()
        raise TypeError(f"Object of type {type(o).__name__} is not JSON serializable")

    try:
        return json.dumps(obj, allow_nan=False, default=kw.pop("default", default), **kw)
    except ValueError:
        hit = non_finite(obj)
        field, value = hit if hit else ("(the document)", float("nan"))
        raise InputError(f"{where}: {field}: must be a finite number, got {value}") from None


def write_json(path: str | os.PathLike, obj, indent: int | None = 1, sort_keys: bool = False) -> None:
    """Atomically write ``obj`` as JSON (and a newline) to ``path``; non-finite numbers are refused naming the
    file and the field (:func:`dumps`), before anything is written."""
    write_text(path, dumps(obj, path, indent=indent, sort_keys=sort_keys) + "\n")


# ----------------------------------------------------------------------------- what killed writes leave

def temp_target(p: str | os.PathLike) -> str | None:
    """The file name a temp file of :func:`atomic_path` was made for (``.<name>.<random>.tmp`` → ``<name>``),
    or None for any other file."""
    name = Path(p).name
    if not (name.startswith(".") and name.endswith(".tmp")):
        return None
    parts = name[1:-len(".tmp")].rsplit(".", 1)
    return parts[0] or None if len(parts) == 2 and parts[1] else None


@contextlib.contextmanager
def dir_lock(path: str | os.PathLike, wait: bool = True) -> Iterator[bool]:
    """An exclusive flock on the file ``path`` (made if missing; released by the OS if the process dies).
    Yields True when held; with ``wait=False`` yields False at once when another process holds it."""
    import fcntl

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(p, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        yield True
    finally:
        os.close(fd)


def lock_busy(path: str | os.PathLike) -> bool:
    """Whether another process holds the :func:`dir_lock` at ``path`` now (a missing lock file: nobody; a
    read-only folder, where nobody writes: no)."""
    if not Path(path).exists():
        return False
    try:
        with dir_lock(path, wait=False) as held:
            return not held
    except OSError:
        return False


def stray_temps(root: str | os.PathLike) -> list[Path]:
    """Every temp file of an atomic write under ``root`` (what killed writers leave), sorted."""
    root = Path(root)
    return sorted(p for p in root.rglob(".*.tmp") if temp_target(p) is not None and p.is_file()) if root.is_dir() else []
