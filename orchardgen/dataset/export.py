"""``dataset export``: a dataset's frames in the formats other tools read.

* ``files`` (:mod:`orchardgen.dataset.export_files`): split folders of per-frame files (PNG RGB and labels, float32
  TIFF depth or 16-bit millimetre PNG or EXR, part maps, JSON) and an ``index.json`` with every frame's files, K
  and pose: OpenCV, PIL and imageio read every file with the right values.
* ``hf`` (:mod:`orchardgen.dataset.export_hf`): Parquet with Hugging Face features and a dataset card:
  ``datasets.load_dataset(OUT)`` gives ``train`` / ``validation`` / ``test`` with ``Image`` and ``Array2D`` columns.
* ``webdataset`` (:mod:`orchardgen.dataset.export_wds`): tar shards per split, written by ``webdataset``'s
  own ``ShardWriter``, for streaming (``webdataset.WebDataset(urls).decode("rgb8")``).
* ``coco`` (:mod:`orchardgen.dataset.export_coco`): COCO instance segmentation of the tree parts.

Every export is written into a staging folder beside ``OUT`` (``.OUT.partial~``) and renamed to ``OUT`` when it is
complete: ``OUT`` is complete or absent. An ``OUT`` that exists and is not empty is refused (one line, exit 2).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from orchardgen.errors import InputError


FORMATS = ("files", "hf", "webdataset", "coco")
#: Hugging Face's split names for orchardgen's (others are kept as they are).
HF_SPLITS = {"train": "train", "val": "validation", "validation": "validation", "test": "test"}


def staging_dir(out: Path) -> Path:
    return out.parent / f".{out.name}.partial~"


def export(data_dir, out, fmt: str, split=None, tree=None, camera_set=None, **options) -> dict:
    """Export the frames ``split``/``tree``/``camera_set`` select (as :meth:`Dataset.where`) as ``fmt`` into
    ``out``; returns the format's summary (``frames`` and what else it counts, ``path``)."""
    from orchardgen import dataset

    if fmt not in FORMATS:
        raise InputError(f"--format: must be one of {', '.join(FORMATS)}, got {fmt!r}")
    ds = dataset.open(data_dir)
    frames = ds.where(split=split, tree=tree, camera_set=camera_set)
    if len(frames) == 0:
        raise InputError(f"{data_dir}: no frames match the selection (split {split}, tree {tree},"
                         f" camera set {camera_set})")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"--out: {out}: exists and is not an empty folder")
    stage = staging_dir(out)
    try:
        if stage.exists():
            shutil.rmtree(stage)  # a killed export's leftovers
        stage.mkdir(parents=True)
    except OSError as exc:
        raise InputError(f"--out: {out}: cannot write there ({exc.strerror or exc})") from None
    try:
        summary = _writer(fmt)(ds, frames, stage, **options)
        sync_tree(stage)
        if out.exists():
            out.rmdir()
        os.rename(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return {**summary, "path": str(out)}


def _writer(fmt: str):
    if fmt == "files":
        from orchardgen.dataset.export_files import write_files as w
    elif fmt == "hf":
        from orchardgen.dataset.export_hf import write_hf as w
    elif fmt == "webdataset":
        from orchardgen.dataset.export_wds import write_webdataset as w
    else:
        from orchardgen.dataset.export_coco import write_coco as w
    return w


def hf_split(name: str) -> str:
    """The Hugging Face name of an orchardgen split (``val`` → ``validation``)."""
    return HF_SPLITS.get(name, name)


def put(path: Path, data: bytes) -> None:
    """Write one file of an export into its staging folder (synced with the whole folder by :func:`sync_tree`
    before the folder is renamed into place)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(data)


def sync_tree(root: Path) -> None:
    """Make every file under ``root`` durable: one ``syncfs`` of its file system (a file-by-file fsync costs
    ≈16 ms a file here, most of a small frame's export), else an fsync of each file and folder."""
    import ctypes
    import ctypes.util

    fd = os.open(root, os.O_RDONLY)
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if getattr(libc, "syncfs", None) is not None and libc.syncfs(fd) == 0:
            return
    except OSError:
        pass
    finally:
        os.close(fd)
    for folder, _, files in os.walk(root):
        for name in files + ["."]:
            f = os.open(os.path.join(folder, name), os.O_RDONLY)
            try:
                os.fsync(f)
            finally:
                os.close(f)
