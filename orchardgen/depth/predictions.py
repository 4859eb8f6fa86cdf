"""Predictions of any depth model, stored beside a dataset: ``DATA/predictions/<name>/``.

* ``predictions.json``: schema ``orchardgen.predictions/2``, the ``kind`` (``metric`` depth in metres,
  ``relative`` depth, or ``disparity``), the ``source`` (model, command, import folder), the files, and
  the frames that were missing or extra when the set was made.
* ``<task_id>.parquet``, one per dataset shard: ``frame_id``, ``width``, ``height``, ``pred`` (raw
  little-endian float32, stored uncompressed: a model's float maps hardly compress — zstd saves ≈15 % of
  their bytes at 2.5× the read time — and every read of calibrate, anchor and eval decodes them; each page
  checked by its CRC), rows in the shard's order. Sets written with zstd (before) read the same.

**Complete or absent.** A set is built in ``DATA/predictions/.staging~/<name>~new~<host>~<pid>~…/`` (``~`` is
never in a set name) and, once its manifest is written, swapped in whole (Linux ``renameat2`` exchange, else
a rename dance under an flock on ``.staging~/lock``), the old set removed after. A failed or killed writer
leaves the old set as it was; of two overlapping writers the last to finish wins, whole. The manifest and
every file of a set carry one ``generation``: a reader holding an older manifest refuses files of a newer
set. A killed writer's staging folder is removed by the next writer of that name on the same host. Set names
and task ids are checked by :mod:`orchardgen.ids` before they become file names.

Any finite value is a valid prediction (relative and disparity maps, and affine-mapped ones, can be
negative or zero); non-finite values mark pixels without a prediction.

**Resolution rule.** A prediction whose size differs from the ground truth is resized to the ground
truth's size by bilinear interpolation with pixel-centre alignment (OpenCV ``INTER_LINEAR``); an output
pixel whose interpolation footprint touches a non-finite input pixel is non-finite.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import fcntl
import logging
import os
import shutil
import socket
import tempfile
import uuid
import weakref
from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from orchardgen import atomic, ids
from orchardgen.documents.predictions import KINDS, PredictionManifest
from orchardgen.errors import InputError

log = logging.getLogger("orchardgen.predictions")

SCHEMA = PredictionManifest.SCHEMA
ARROW_SCHEMA = pa.schema([("frame_id", pa.string()), ("width", pa.int32()), ("height", pa.int32()),
                          ("pred", pa.binary())])
#: Folder under DATA/predictions/ where sets are built before they are swapped in (``~`` is never in a name).
STAGING = ".staging~"
_GEN_KEY = b"orchardgen.predictions.generation"
#: Parquet compression of the maps (see the module docstring; a reader takes any).
PRED_COMPRESSION = "NONE"
#: Largest prediction map accepted from a file (pixels): 16k x 16k.
MAX_PIXELS = 1 << 28


def set_dir(data_dir, name: str, where: str = "--name") -> Path:
    return ids.join(Path(data_dir) / "predictions", "set", name, where=where)


def resize_to(pred: np.ndarray, width: int, height: int) -> np.ndarray:
    """The one resolution rule (see the module docstring)."""
    pred = np.asarray(pred, dtype=np.float32)
    if pred.shape == (height, width):
        return pred
    finite = np.isfinite(pred)
    v = cv2.resize(np.where(finite, pred, 0.0).astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)
    m = cv2.resize(finite.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)
    return np.where(m > 1.0 - 1e-6, v, np.nan).astype(np.float32)


# ------------------------------------------------------------------------ complete-or-absent swaps

_HOST = socket.gethostname().replace("~", "_") or "host"


@contextlib.contextmanager
def _locked(root: Path, exclusive: bool = True):
    """An flock on DATA/predictions/.staging~/lock: swaps hold it exclusively, readers that miss a set share it.
    An exclusive holder that leaves ``.staging~`` holding nothing but the lock removes both (no writer is then
    under way), so a finished or refused write leaves nothing behind; a process that locked a lock file so
    removed tries again on the new one."""
    staging = root / STAGING
    while True:
        try:
            if exclusive:
                staging.mkdir(parents=True, exist_ok=True)
            fd = os.open(staging / "lock", os.O_RDWR | (os.O_CREAT if exclusive else 0), 0o666)
        except OSError:
            if exclusive:
                raise
            yield  # no lock file (nobody is swapping), or a read-only dataset
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
            try:
                same = os.fstat(fd).st_ino == os.stat(staging / "lock").st_ino
            except FileNotFoundError:
                same = False
            if not same:
                continue  # locked a lock file its last holder removed
            yield
            if exclusive:
                with contextlib.suppress(OSError):
                    if {q.name for q in staging.iterdir()} == {"lock"}:
                        (staging / "lock").unlink()
                        staging.rmdir()
            return
        finally:
            os.close(fd)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def _staged(root: Path, name: str, tag: str):
    """Staging folders of ``name`` (``tag`` "new" or "old"): (path, host, pid), newest first."""
    out = []
    staging = root / STAGING
    for p in staging.glob(f"{name}~{tag}~*") if staging.is_dir() else []:
        parts = p.name.split("~")
        if len(parts) >= 5 and parts[0] == name and parts[1] == tag and ids.natural(parts[3]) is not None:
            out.append((p, parts[2], int(parts[3])))
    return sorted(out, key=lambda t: t[0].stat().st_mtime if t[0].exists() else 0, reverse=True)


def _recover(root: Path, name: str) -> None:
    """Under the lock: put back a set whose swap was cut between its two renames; drop dead writers' folders."""
    final = root / name
    olds = [p for p, _, _ in _staged(root, name, "old") if (p / "predictions.json").is_file()]
    if olds and not final.exists():
        os.rename(olds[0], final)
        log.warning(f"{final}: restored the previous prediction set (a rewrite was interrupted)")
        olds = olds[1:]
    for p in olds:
        shutil.rmtree(p, ignore_errors=True)
    for p, host, pid in _staged(root, name, "new"):
        if host == _HOST and pid != os.getpid() and not _pid_alive(pid):
            shutil.rmtree(p, ignore_errors=True)


_RENAME_EXCHANGE = 2


def _libc():
    try:
        lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = lib.renameat2
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    return fn


_renameat2 = _libc()


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two directories (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    if _renameat2 is None:
        return False
    AT_FDCWD = -100
    if _renameat2(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(a), None, str(b))


def _swap_in(new: Path, final: Path) -> None:
    """Replace ``final`` (a prediction set folder, or nothing) by the complete folder ``new``, whole."""
    root = final.parent
    with _locked(root):
        _recover(root, final.name)
        if not final.exists():
            os.rename(new, final)
        elif _exchange(new, final):
            shutil.rmtree(new, ignore_errors=True)  # now the old set
        else:  # the rename dance: old aside, new in (a reader in between waits on the lock), old removed
            old = Path(str(new).replace(f"{final.name}~new~", f"{final.name}~old~", 1))
            os.rename(final, old)
            os.rename(new, final)
            shutil.rmtree(old, ignore_errors=True)
        atomic._fsync_dir(root)


def _drop(tmp: Path) -> None:
    """Remove a writer's staging folder (and ``.staging~`` when nothing else is in it)."""
    shutil.rmtree(tmp, ignore_errors=True)
    with contextlib.suppress(OSError), _locked(tmp.parent.parent):
        pass


class Writer:
    """Write a prediction set task by task into a staging folder beside the old set; :meth:`finish` writes
    the manifest and swaps the whole folder in. A set is complete or absent: a failed or killed writer
    leaves the old set as it was, and of two overlapping writers the last to finish wins whole."""

    def __init__(self, data_dir, name: str, kind: str, source: dict, overwrite: bool = True):
        if kind not in KINDS:
            raise InputError(f"--kind: must be one of {', '.join(KINDS)}, got {kind!r}")
        self.dir = set_dir(data_dir, name)
        if self.dir.exists() or self.dir.is_symlink():
            if not self.dir.is_dir():
                raise InputError(f"--name: {self.dir} exists and is not a directory")
            if not (self.dir / "predictions.json").is_file() and any(self.dir.iterdir()):
                raise InputError(f"--name: {self.dir} exists and is not a prediction set (no predictions.json);"
                                 " remove it or choose another name")
            if (self.dir / "predictions.json").exists() and not overwrite:
                raise InputError(f"--name: {self.dir} exists")
        root = self.dir.parent
        with _locked(root):
            _recover(root, name)
            self.tmp = Path(tempfile.mkdtemp(prefix=f"{name}~new~{_HOST}~{os.getpid()}~", dir=root / STAGING))
        os.chmod(self.tmp, 0o777 & ~_umask())
        self._cleanup = weakref.finalize(self, _drop, self.tmp)
        self.name, self.kind, self.source = name, kind, source
        self.generation = uuid.uuid4().hex
        self.files: list[dict] = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.abort()

    def abort(self) -> None:
        """Drop the staging folder (the old set, if any, stays as it was). Safe after :meth:`finish`."""
        self._cleanup()

    def write_task(self, task_id: str, rows: Iterable[tuple[str, np.ndarray]]) -> int:
        out = ids.join(self.tmp, "task", task_id, ".parquet", where="task_id")
        if any(f["task_id"] == task_id for f in self.files):
            raise ValueError(f"task {task_id} written twice")
        n = 0
        schema = ARROW_SCHEMA.with_metadata({_GEN_KEY: self.generation.encode()})
        with atomic.atomic_path(out) as tmp:
            with pq.ParquetWriter(str(tmp), schema, compression=PRED_COMPRESSION, use_dictionary=False,
                                  write_statistics=False, write_page_checksum=True) as w:
                for fid, arr in rows:
                    ids.check("frame", fid, f"{task_id}: frame_id")
                    a = np.asarray(arr, dtype="<f4")
                    w.write_table(pa.Table.from_pylist([{"frame_id": fid, "width": a.shape[1], "height": a.shape[0],
                                                         "pred": a.tobytes()}], schema=schema))
                    n += 1
        if n == 0:  # no frame of this shard has a prediction: no file
            out.unlink()
            return 0
        self.files.append({"task_id": task_id, "path": out.name, "rows": n})
        return n

    def finish(self, missing: list[str], extra: list[str], extra_info: dict | None = None) -> dict:
        if not self._cleanup.alive:
            raise RuntimeError("prediction set writer already finished or aborted")
        man = PredictionManifest.of(
            {"name": self.name, "kind": self.kind, "source": self.source,
             "resize_rule": "bilinear, pixel-centre aligned (OpenCV INTER_LINEAR) to the ground-truth size;"
                            " non-finite where the footprint touches a non-finite input",
             "frames": sum(f["rows"] for f in self.files), "files": self.files,
             "missing": missing, "extra": extra, **(extra_info or {}), "generation": self.generation},
            f"prediction set {self.name}")
        man.write(self.tmp / "predictions.json")
        doc = man.to_json()
        _swap_in(self.tmp, self.dir)
        self._cleanup.detach()
        return doc


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _read_manifest(p: Path, name: str) -> PredictionManifest:
    return PredictionManifest.read(p)


class PredictionSet:
    def __init__(self, data_dir, name: str):
        self.dir = set_dir(data_dir, name, where="--pred")
        p = self.dir / "predictions.json"
        if not p.is_file():
            root = self.dir.parent
            with contextlib.suppress(OSError), _locked(root, exclusive=False):
                pass  # a swap in progress (the rename dance) ends before we look again
            if not p.is_file() and (root / STAGING).is_dir():
                with contextlib.suppress(OSError), _locked(root):
                    _recover(root, name)
        if not p.is_file():
            have = sorted(q.name for q in (Path(data_dir) / "predictions").glob("*") if (q / "predictions.json").is_file())
            raise InputError(f"--pred: no prediction set {name!r} in {data_dir}"
                             f" (have: {', '.join(have) or 'none'})") from None
        self.document = _read_manifest(p, name)
        self.manifest = self.document.to_json()  # the same, as plain JSON
        self.name = name
        self.kind = self.document.kind
        self.generation = self.document.generation
        self._files = {f.task_id: ids.join(self.dir, "task", f.task_id, ".parquet") for f in self.document.files}

    def _open(self, task_id: str):
        p = self._files.get(task_id)
        if p is None:
            return None
        try:
            pf = pq.ParquetFile(str(p), memory_map=True, page_checksum_verification=True)
        except FileNotFoundError:
            raise InputError(f"{p}: missing (named in {self.dir / 'predictions.json'}; was the set rewritten while"
                             " being read? rerun)") from None
        except (OSError, pa.ArrowException) as exc:  # truncated, no footer
            raise InputError(_damaged(p, exc)) from None
        if self.generation is not None:
            meta = pf.schema_arrow.metadata or {}
            if meta.get(_GEN_KEY, b"").decode(errors="replace") != self.generation:
                raise InputError(f"{p}: belongs to another version of prediction set {self.name!r} (it was rewritten"
                                 " while being read); rerun")
        return pf

    def frame_ids(self, task_id: str) -> list[str]:
        pf = self._open(task_id)
        if pf is None:
            return []
        try:
            return pf.read(columns=["frame_id"]).column("frame_id").to_pylist()
        except (OSError, pa.ArrowException) as exc:  # a page whose checksum fails
            raise InputError(_damaged(self._files[task_id], exc)) from None

    def iter_task(self, task_id: str) -> Iterator[tuple[str, np.ndarray]]:
        """(frame_id, prediction) of one task, one row group at a time."""
        pf = self._open(task_id)
        if pf is None:
            return
        for rg in range(pf.num_row_groups):
            try:  # every page checked against the CRC written with it
                t = pf.read_row_group(rg, use_threads=False)
            except (OSError, pa.ArrowException) as exc:
                raise InputError(_damaged(self._files[task_id], exc)) from None
            for fid, w, h, v in zip(t.column("frame_id").to_pylist(), t.column("width").to_pylist(),
                                    t.column("height").to_pylist(), _cells(t.column("pred"))):
                try:
                    a = np.frombuffer(v, dtype="<f4").reshape(h, w)
                except (ValueError, TypeError, AttributeError):  # a cell of the wrong size (or null)
                    raise InputError(f"{self._files[task_id]}: frame {fid!r}: pred is not {w}x{h} float32"
                                     " values") from None
                yield fid, a


def _cells(column: pa.ChunkedArray) -> Iterator[pa.Buffer | None]:
    """The cells of a binary column as zero-copy slices of its data buffers (None for a null)."""
    from orchardgen.dataset.columns import binary_cells

    for c in column.chunks:
        yield from binary_cells(c)


def _damaged(path, exc: BaseException) -> str:
    line = (str(exc).splitlines() or [type(exc).__name__])[0][:300]
    return f"{path}: damaged prediction file, not read: {line}"


def list_sets(data_dir) -> list[tuple[str, dict]]:
    """(name, manifest) of the complete prediction sets of a dataset, by name."""
    root = Path(data_dir) / "predictions"
    out = []
    for q in sorted(root.iterdir()) if root.is_dir() else []:
        if ids.valid("set", q.name) and (q / "predictions.json").is_file():
            out.append((q.name, _read_manifest(q / "predictions.json", q.name).to_json()))
    return out
