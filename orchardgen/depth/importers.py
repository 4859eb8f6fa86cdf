"""``predictions import``: one depth map per frame from the files other depth models write.

=============  ===============================================================================================
suffix         read as
=============  ===============================================================================================
``.npy``       the array (any real dtype; header checked before the data is read)
``.npz``       the array under ``--key`` (default: the only array, or ``depth``): Depth Pro's and DA3's exports
``.tif/.tiff`` a single-channel float or integer TIFF (tifffile), first page
``.png``       a single-channel 16-bit (or 8-bit) PNG; ``--scale`` (metres per unit, e.g. 0.001) is required
``.exr``       the channel ``--key``, else ``Z``, ``Y``, ``R``, ``V``, ``depth``, else the first
=============  ===============================================================================================

Every value is multiplied by ``--scale`` where given. ``--focal-divisor D`` multiplies each map by
``fx / D``, ``fx`` the frame's focal length in pixels at the map's own width (DA3 Metric's output is
``metric depth · 300 / fx``: import it with ``--focal-divisor 300``). A map of another size is resized to the
frame's (:func:`orchardgen.depth.predictions.resize_to`); the set is written by
:class:`orchardgen.depth.predictions.Writer` (staged, swapped in whole).
"""

from __future__ import annotations

import glob as globlib
import logging
import re
import zipfile
from pathlib import Path

import numpy as np

from orchardgen.errors import InputError

log = logging.getLogger("orchardgen.predictions")

SUFFIXES = (".npy", ".npz", ".tif", ".tiff", ".png", ".exr")
EXR_CHANNELS = ("Z", "Y", "R", "V", "depth")
NPZ_DEFAULT_KEY = "depth"
#: Fields a file name pattern may use.
FIELDS = ("frame_id", "tree_id", "split", "material", "camera_set", "shot", "view")


def _max_pixels() -> int:
    from orchardgen.depth.predictions import MAX_PIXELS

    return MAX_PIXELS


def _npy_header(fh, where: str):
    """(shape, dtype) of the .npy stream ``fh`` from its header alone; refuses what is not a real-valued map of a
    sane size before anything of that size is allocated."""
    from numpy.lib import format as npformat

    try:
        version = npformat.read_magic(fh)
        if version == (1, 0):
            shape, _, dtype = npformat.read_array_header_1_0(fh, max_header_size=10000)
        elif version in ((2, 0), (3, 0)):
            shape, _, dtype = npformat.read_array_header_2_0(fh, max_header_size=10000)
        else:
            raise ValueError(f"unsupported format version {version}")
    except (ValueError, SyntaxError, EOFError) as exc:
        raise InputError(f"{where}: not a numpy array: {' '.join(str(exc).split())[:200]}") from None
    if dtype.fields is not None or dtype.subdtype is not None or dtype.kind not in "fiu":
        raise InputError(f"{where}: dtype: must be a real number type (float or integer), got {dtype.str}")
    if int(np.prod(shape, dtype=np.float64)) > _max_pixels():
        raise InputError(f"{where}: shape {shape}: more than {_max_pixels()} values")
    return shape, dtype


def _npy(path: Path) -> np.ndarray:
    with open(path, "rb") as fh:
        shape, dtype = _npy_header(fh, str(path))
        offset = fh.tell()
    if path.stat().st_size < offset + int(np.prod(shape)) * dtype.itemsize:
        raise InputError(f"{path}: truncated: shape {shape} of {dtype.str} needs more data")
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise InputError(f"{path}: not a numpy array file: {exc}") from None


def _npz(path: Path, key: str | None) -> np.ndarray:
    try:
        with zipfile.ZipFile(path) as z:
            names = [n[:-4] for n in z.namelist() if n.endswith(".npy")]
            if key is None:
                key = names[0] if len(names) == 1 else NPZ_DEFAULT_KEY
            if key not in names:
                raise InputError(f"{path}: --key: no array {key!r} (it holds {', '.join(names) or 'none'})")
            with z.open(f"{key}.npy") as fh:
                _npy_header(fh, f"{path}[{key}]")
        with np.load(path, allow_pickle=False) as npz:
            return npz[key]
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{path}: not a readable .npz file ({' '.join(str(exc).split())[:200]})") from None


def _tiff(path: Path) -> np.ndarray:
    import tifffile

    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            if int(np.prod(page.shape, dtype=np.float64)) > _max_pixels():
                raise InputError(f"{path}: shape {page.shape}: more than {_max_pixels()} values")
            a = page.asarray()
    except (tifffile.TiffFileError, ValueError, OSError, IndexError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{path}: not a readable TIFF ({' '.join(str(exc).split())[:200]})") from None
    if a.dtype.kind not in "fiu":
        raise InputError(f"{path}: must hold real numbers, got {a.dtype}")
    return a


def _png(path: Path, scale: float | None) -> np.ndarray:
    import cv2

    if scale is None:
        raise InputError(f"--scale: required for PNG predictions ({path}): metres per stored integer, e.g. 0.001")
    a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if a is None:
        raise InputError(f"{path}: not a readable PNG")
    if a.ndim != 2 or a.dtype not in (np.uint16, np.uint8):
        raise InputError(f"{path}: expected a single-channel 16-bit (or 8-bit) PNG, got {a.dtype} {a.shape}")
    return a


def _exr(path: Path, key: str | None) -> np.ndarray:
    import OpenEXR

    try:
        with OpenEXR.File(str(path), header_only=True) as f:
            lo, hi = (np.asarray(v, dtype=np.int64) for v in f.header()["dataWindow"])
        if np.prod(hi - lo + 1, dtype=np.float64) > _max_pixels():
            raise InputError(f"{path}: dataWindow {lo.tolist()}..{hi.tolist()}: more than {_max_pixels()} pixels")
        with OpenEXR.File(str(path), separate_channels=True) as f:
            ch = f.channels()
            if not ch:
                raise InputError(f"{path}: no channels")
            if key is not None and key not in ch:
                raise InputError(f"{path}: --key: no channel {key!r} (it has {', '.join(ch)})")
            name = key or next((k for k in EXR_CHANNELS if k in ch), next(iter(ch)))
            a = np.array(ch[name].pixels)
    except RuntimeError as exc:
        raise InputError(f"{path}: not a readable EXR file ({' '.join(str(exc).split())[:200]})") from None
    if a.dtype.kind not in "fiu":
        raise InputError(f"{path}: channel {name}: must hold numbers, got {a.dtype}")
    return a


def read_map(path, scale: float | None = None, key: str | None = None) -> np.ndarray:
    """One depth-like map (H, W) float32 from a file of any :data:`SUFFIXES`, times ``scale``."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        a = _npy(path)
    elif suffix == ".npz":
        a = _npz(path, key)
    elif suffix in (".tif", ".tiff"):
        a = _tiff(path)
    elif suffix == ".png":
        a = _png(path, scale)
    elif suffix == ".exr":
        a = _exr(path, key)
    else:
        raise InputError(f"{path}: unsupported prediction file type {suffix!r} (use {', '.join(SUFFIXES)})")
    a = np.squeeze(np.asarray(a, dtype=np.float64))
    if a.ndim != 2:
        raise InputError(f"{path}: expected a 2-D depth map, got shape {a.shape}")
    if scale is not None:
        a = a * scale
    return a.astype(np.float32)


def check_options(pattern: str, scale, key, focal_divisor) -> None:
    """The import's options, refused before anything is read or written."""
    try:
        pattern.format(**{k: "x" for k in FIELDS})
    except (KeyError, IndexError, ValueError) as exc:
        raise InputError(f"--pattern: {pattern!r}: unknown field {exc}"
                         f" (use {', '.join('{' + f + '}' for f in FIELDS)})") from None
    suffix = Path(pattern).suffix.lower()
    if suffix not in SUFFIXES:
        raise InputError(f"--pattern: {pattern!r}: unsupported file type {suffix or '(none)'!r}"
                         f" (use {', '.join(SUFFIXES)})")
    if key is not None and suffix not in (".npz", ".exr"):
        raise InputError(f"--key: only for .npz arrays and EXR channels, not {suffix} files")
    for name, v in (("--scale", scale), ("--focal-divisor", focal_divisor)):
        if v is not None and not (np.isfinite(v) and v != 0):
            raise InputError(f"{name}: must be a finite non-zero number, got {v}")


def import_dir(data_dir, name: str, from_dir, pattern: str, kind: str = "metric", scale: float | None = None,
               key: str | None = None, focal_divisor: float | None = None):
    """Import one prediction file per dataset frame (``pattern`` may use the :data:`FIELDS`); returns the set's
    manifest (:meth:`orchardgen.depth.predictions.Writer.finish`)."""
    from orchardgen import dataset
    from orchardgen.depth.predictions import Writer

    src = Path(from_dir)
    if not src.is_dir():
        raise InputError(f"--from: {from_dir}: no such directory")
    check_options(pattern, scale, key, focal_divisor)
    ds = dataset.open(data_dir)
    source = {"import": str(src.resolve()), "pattern": pattern, "scale": scale, "key": key,
              "focal_divisor": focal_divisor}
    with Writer(data_dir, name, kind, source) as writer:
        return _import_into(writer, ds, src, pattern, scale, key, focal_divisor)


def _import_into(writer, ds, src: Path, pattern: str, scale, key, focal_divisor):
    from orchardgen.depth.predictions import resize_to

    used, missing = set(), []
    for entry in ds.shards:
        def rows(entry=entry):  # one frame in memory at a time
            cols = list(FIELDS) + ["width", "height"] + (["K"] if focal_divisor else [])
            for row in ds.rows(entry, columns=cols, decode=False):
                p = src / pattern.format(**{k: row[k] for k in FIELDS})
                if not p.is_file():
                    missing.append(row["frame_id"])
                    continue
                used.add(p.resolve())
                a = read_map(p, scale, key)
                if focal_divisor:  # the focal length in pixels of the map's own width
                    a = a * np.float32(float(row["K"][0]) * a.shape[1] / int(row["width"]) / focal_divisor)
                yield row["frame_id"], resize_to(a, row["width"], row["height"])

        writer.write_task(entry["task_id"], rows())
    glob_pattern = re.sub(r"\{[^}]*\}", "*", pattern)
    extra = sorted(str(Path(p).relative_to(src)) for p in globlib.glob(str(src / glob_pattern))
                   if Path(p).resolve() not in used)
    if missing:
        log.warning(f"{len(missing)} dataset frames have no prediction file in {src} (first: {missing[0]})")
    if extra:
        log.warning(f"{len(extra)} files in {src} match the pattern but no dataset frame (first: {extra[0]})")
    if not used:
        raise InputError(f"--from: no file in {src} matches {pattern!r} for any dataset frame")
    return writer.finish(missing, extra)
