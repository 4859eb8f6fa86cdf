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
import glob as globlib
import logging
import os
import re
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
    """An flock on DATA/predictions/.staging~/lock: swaps hold it exclusively, readers that miss a set share it."""
    staging = root / STAGING
    try:
        staging.mkdir(parents=True, exist_ok=True)
        fd = os.open(staging / "lock", os.O_RDWR | os.O_CREAT, 0o666)
    except OSError:
        if exclusive:
            raise
        yield  # a read-only dataset: nobody can be swapping sets in it
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        yield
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
        if len(parts) >= 5 and parts[0] == name and parts[1] == tag and parts[3].isdigit():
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
        self._cleanup = weakref.finalize(self, shutil.rmtree, str(self.tmp), True)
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


def _npy_header(path: Path):
    """Shape and dtype of a .npy file from its header alone, refusing what is not a real-valued map before
    anything the size of the data is allocated."""
    from numpy.lib import format as npformat

    try:
        with open(path, "rb") as fh:
            version = npformat.read_magic(fh)
            if version == (1, 0):
                shape, _, dtype = npformat.read_array_header_1_0(fh, max_header_size=10000)
            elif version in ((2, 0), (3, 0)):
                shape, _, dtype = npformat.read_array_header_2_0(fh, max_header_size=10000)
            else:
                raise ValueError(f"unsupported format version {version}")
            offset = fh.tell()
    except (ValueError, SyntaxError, EOFError) as exc:
        raise InputError(f"{path}: not a numpy array file: {' '.join(str(exc).split())[:200]}") from None
    if dtype.fields is not None or dtype.subdtype is not None or dtype.kind not in "fiu":
        raise InputError(f"{path}: dtype: must be a real number type (float or integer), got {dtype.str}"
                         f"{' (structured)' if dtype.fields is not None else ''}")
    n = int(np.prod(shape, dtype=np.float64))
    if n > MAX_PIXELS:
        raise InputError(f"{path}: shape {shape}: more than {MAX_PIXELS} values")
    if path.stat().st_size < offset + n * dtype.itemsize:
        raise InputError(f"{path}: truncated: shape {shape} of {dtype.str} needs {n * dtype.itemsize} bytes of data")
    return shape, dtype


def read_prediction_file(path: Path, scale: float | None) -> np.ndarray:
    suffix = path.suffix.lower()
    if suffix == ".npy":
        _npy_header(path)
        try:
            a = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise InputError(f"{path}: not a numpy array file: {exc}") from None
    elif suffix == ".exr":
        import OpenEXR

        try:
            with OpenEXR.File(str(path), header_only=True) as f:
                lo, hi = (np.asarray(v, dtype=np.int64) for v in f.header()["dataWindow"])
            if np.prod(hi - lo + 1, dtype=np.float64) > MAX_PIXELS:
                raise InputError(f"{path}: dataWindow {lo.tolist()}..{hi.tolist()}: more than {MAX_PIXELS} pixels")
            with OpenEXR.File(str(path), separate_channels=True) as f:
                ch = f.channels()
                if not ch:
                    raise InputError(f"{path}: no channels")
                key = next((k for k in ("Z", "Y", "R", "V", "depth") if k in ch), next(iter(ch)))
                a = np.array(ch[key].pixels)
        except RuntimeError as exc:
            raise InputError(f"{path}: not a readable EXR file ({' '.join(str(exc).split())[:200]})") from None
        if a.dtype.kind not in "fiu":
            raise InputError(f"{path}: channel {key}: must hold numbers, got {a.dtype}")
    elif suffix == ".png":
        if scale is None:
            raise InputError(f"--scale: required for PNG predictions ({path}): units per stored integer, e.g. 0.001")
        a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if a is None:
            raise InputError(f"{path}: not a readable PNG")
        if a.ndim != 2 or a.dtype not in (np.uint16, np.uint8):
            raise InputError(f"{path}: expected a single-channel 16-bit (or 8-bit) PNG, got {a.dtype} {a.shape}")
        a = a.astype(np.float64)
    else:
        raise InputError(f"{path}: unsupported prediction file type {suffix!r} (use .npy, .exr or .png)")
    a = np.squeeze(np.asarray(a, dtype=np.float64))
    if a.ndim != 2:
        raise InputError(f"{path}: expected a 2-D depth map, got shape {a.shape}")
    if scale is not None:
        a = a * scale
    return a.astype(np.float32)


_FIELDS = ("frame_id", "tree_id", "split", "material", "camera_set", "shot", "view")


def import_dir(data_dir, name: str, from_dir, pattern: str, kind: str = "metric", scale: float | None = None) -> dict:
    """Import one prediction file per dataset frame (``pattern`` may use {frame_id}, {tree_id}, {split},
    {material}, {camera_set}, {shot}, {view})."""
    from orchardgen import dataset

    src = Path(from_dir)
    if not src.is_dir():
        raise InputError(f"--from: {from_dir}: no such directory")
    try:
        pattern.format(**{k: "x" for k in _FIELDS})
    except (KeyError, IndexError, ValueError) as exc:
        raise InputError(f"--pattern: {pattern!r}: unknown field {exc} (use {', '.join('{' + f + '}' for f in _FIELDS)})") from None
    if scale is not None and not (np.isfinite(scale) and scale != 0):
        raise InputError(f"--scale: must be a finite non-zero number, got {scale}")
    ds = dataset.open(data_dir)
    with Writer(data_dir, name, kind, {"import": str(src.resolve()), "pattern": pattern, "scale": scale}) as writer:
        return _import_into(writer, ds, src, from_dir, pattern, scale)


def _import_into(writer: Writer, ds, src: Path, from_dir, pattern: str, scale) -> dict:
    used, missing = set(), []
    for entry in ds.shards:
        def rows(entry=entry):  # one frame in memory at a time
            for row in ds.rows(entry, columns=list(_FIELDS) + ["width", "height"], decode=False):
                p = src / pattern.format(**{k: row[k] for k in _FIELDS})
                if not p.is_file():
                    missing.append(row["frame_id"])
                    continue
                used.add(p.resolve())
                yield row["frame_id"], resize_to(read_prediction_file(p, scale), row["width"], row["height"])

        writer.write_task(entry["task_id"], rows())
    glob_pattern = re.sub(r"\{[^}]*\}", "*", pattern)
    extra = sorted(str(Path(p).relative_to(src)) for p in globlib.glob(str(src / glob_pattern))
                   if Path(p).resolve() not in used)
    if missing:
        log.warning(f"{len(missing)} dataset frames have no prediction file in {src} (first: {missing[0]})")
    if extra:
        log.warning(f"{len(extra)} files in {src} match the pattern but no dataset frame (first: {extra[0]})")
    if not used:
        raise InputError(f"--from: no file in {from_dir} matches {pattern!r} for any dataset frame")
    return writer.finish(missing, extra)
