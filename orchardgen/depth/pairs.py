"""Ground truth ⋈ predictions, frame by frame: :func:`iter_pairs` (through :mod:`orchardgen.depth.join`) gives
each frame's GT depth, labels and prediction (:class:`FramePair`), what calibration, ``predictions eval`` and a sensor's
scoring read.

**Pixels.** A frame's *scored* pixels are the mask's pixels with GT depth > 0 (:func:`scored_pixels`):
every one of them is scored, a depth that is ≤ 0 or non-finite at the floor
(:func:`orchardgen.depth.metrics.clamp_scored`), counted as invalid.

**Depth kinds.** The study compares planar depth of pinhole frames. Frames whose depth is a range (fisheye
cameras) or whose camera is not a pinhole are refused with a one-line error (:func:`check_depth_kinds`)
unless a ``depth_kind`` is given: ``planar`` converts range to planar z through the reader, ``range``
converts planar z to range; either way every frame of a fit or a metric then holds the same kind.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from orchardgen import frames
from orchardgen.depth import join
from orchardgen.errors import InputError
from orchardgen.vocab import MASKS

DEPTH_KINDS = ("planar", "range")


@dataclass
class FramePair:
    frame_id: str
    tree_id: str
    split: str
    camera_set: str
    shot: int
    gt: np.ndarray  # (H, W) float32 depth of ``depth_kind``, 0 = none
    labels: np.ndarray  # (H, W) uint8
    pred: np.ndarray  # (H, W) float32, non-finite = none
    K: np.ndarray | None = None
    cam2world: np.ndarray | None = None
    box_to_world: np.ndarray | None = None
    box_size: tuple | None = None
    depth_kind: str = "planar"
    camera_model: str = "pinhole"
    camera_params: dict | None = None
    parts: list | None = None  # the pruning ground truth's parts table (``with_parts``; None: not read or none)

    @property
    def shot_key(self) -> str:
        return f"{self.camera_set}/{self.shot}"

    @property
    def lens(self):
        """The frame's own lens (:func:`orchardgen.camera.lens_from`), or None for a pinhole frame without
        camera parameters (its K is the lens)."""
        from orchardgen import camera

        if self.camera_params is None:
            if self.camera_model != "pinhole":
                raise InputError(f"frame {self.frame_id}: a {self.camera_model} camera without camera_params")
            return None
        return camera.lens_from(self.camera_model, self.camera_params)


def label_mask(labels: np.ndarray, mask_name: str) -> np.ndarray:
    """:func:`orchardgen.frames.mask` (the same pixels), fast for uint8 labels: every named mask is a
    contiguous run of ids ``lo..hi``, so one wrapping uint8 comparison ``labels - lo <= hi - lo`` replaces
    ``np.isin`` (about 50x faster at 1080p)."""
    if mask_name not in MASKS:
        return frames.mask(labels, mask_name)  # its one-line error
    ids = sorted(MASKS[mask_name])
    lo, hi = ids[0], ids[-1]
    if labels.dtype != np.uint8 or ids != list(range(lo, hi + 1)):
        return frames.mask(labels, mask_name)
    return np.less_equal(labels - np.uint8(lo), np.uint8(hi - lo))


_scratch: dict = {}


def _label_mask_scratch(labels: np.ndarray, mask_name: str) -> np.ndarray:
    """:func:`label_mask` into a buffer of this module, reused from frame to frame (valid until the next
    call; fresh frame-sized arrays cost page faults every frame): one pass for a single id, two for a run."""
    ids = sorted(MASKS.get(mask_name, ()))
    if labels.dtype != np.uint8 or not ids or ids != list(range(ids[0], ids[-1] + 1)):
        return label_mask(labels, mask_name)
    key = labels.shape
    if _scratch.get("shape") != key:
        _scratch.clear()
        _scratch.update(shape=key, u8=np.empty(key, np.uint8), mask=np.empty(key, bool))
    out = _scratch["mask"]
    if ids[0] == ids[-1]:
        return np.equal(labels, np.uint8(ids[0]), out=out)
    tmp = _scratch["u8"]
    np.subtract(labels, np.uint8(ids[0]), out=tmp)
    return np.less_equal(tmp, np.uint8(ids[-1] - ids[0]), out=out)


def scored_pixels(f: FramePair, mask_name: str) -> np.ndarray:
    """The pixels a frame is scored on: the mask with GT > 0, whatever the prediction there."""
    return label_mask(f.labels, mask_name) & (f.gt > 0)


def scored_index(f: FramePair, mask_name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(flat indices, GT there)`` of :func:`scored_pixels`, row-major (the pixels and order boolean indexing
    gives: ``f.gt[m]`` is the GT returned, ``f.pred.reshape(-1)[idx]`` is ``f.pred[m]``), without a frame-sized
    GT comparison or boolean gather: the mask's pixels are listed once and their GT checked there."""
    idx = np.flatnonzero(_label_mask_scratch(f.labels, mask_name))
    g = f.gt.reshape(-1)[idx]
    pos = g > 0
    if not pos.all():
        idx, g = idx[pos], g[pos]
    return idx, g


PAIR_COLUMNS = ("tree_id", "split", "camera_set", "shot", "depth", "labels", "depth_kind", "camera_model")
#: What the reader's depth conversion needs (planar → range: K; range → planar: the lens).
CONVERT_COLUMNS = ("K", "camera_params")
GEOMETRY_COLUMNS = ("K", "cam2world", "box_to_world", "box_present", "meta", "camera_params")
#: What the cut-point error needs (:func:`orchardgen.depth.by_part.cut_samples`): the parts table and the pose.
PARTS_COLUMNS = ("parts", "cam2world")


def _not_planar(stage: str, fid: str, kind: str, model: str, mixed: bool = False) -> InputError:
    return InputError(
        f"{stage}: frame {fid} holds {kind} depth from a {model} camera, and {stage} compares planar pinhole"
        f" depth{' (this data mixes planar and range depth)' if mixed else ''}: pass --depth-kind planar"
        " (range converted to planar z) or --depth-kind range (planar z converted to range)")


def check_depth_kinds(data_dir, pred_set, entries, depth_kind: str | None, stage: str) -> dict:
    """Refuse range or non-pinhole frames (those with a prediction in ``pred_set``) unless ``depth_kind``
    says how to treat them; returns what was found: ``{"depth_kind", "camera_models", "frames_converted"}``.
    Reads two string columns of each shard, nothing else."""
    from orchardgen import dataset

    if depth_kind not in (None, *DEPTH_KINDS):
        raise InputError(f"--depth-kind: must be planar or range, got {depth_kind!r}")
    ds = dataset.open(data_dir)
    models, kinds, first_other, converted = set(), set(), None, 0
    for e in entries:
        have = set(pred_set.frame_ids(e["task_id"]))
        if not have:
            continue
        for row in ds.rows(e, columns=["frame_id", "depth_kind", "camera_model"], decode=False):
            if row["frame_id"] not in have:
                continue
            kind, model = row.get("depth_kind") or "planar", row.get("camera_model") or "pinhole"
            models.add(model)
            kinds.add(kind)
            if (kind, model) != ("planar", "pinhole") and first_other is None:
                first_other = (row["frame_id"], kind, model)
            if depth_kind is not None and kind != depth_kind:
                converted += 1
    if depth_kind is None and first_other is not None:
        raise _not_planar(stage, *first_other, mixed=len(kinds) > 1)
    source = (getattr(pred_set, "manifest", None) or {}).get("source")
    model_info = source.get("model") if isinstance(source, dict) else None  # a refiner's source names its run
    if isinstance(model_info, dict) and model_info.get("depth_kind") == "frame" and depth_kind is not None \
            and converted:
        # The maps are in each frame's own depth kind (a camera-aware model): converting only the ground
        # truth would score range predictions against planar z.
        raise InputError(f"{stage}: --pred {pred_set.name} holds each frame's own depth kind"
                         f" ({', '.join(sorted(kinds))}), so --depth-kind {depth_kind} would compare it with converted"
                         " ground truth: pass the frames' own kind (--depth-kind range for fisheye frames) and select"
                         " camera sets of one kind")
    return {"depth_kind": depth_kind or "planar", "camera_models": sorted(models), "frames_converted": converted}


def iter_pairs(data_dir, pred_set, entries, with_geometry: bool = False, depth_kind: str | None = None,
               stage: str = "calibrate", with_parts: bool = False) -> Iterator[FramePair]:
    """Frames of the given shard entries that have a prediction, in shard order (the one GT ⋈ prediction
    join, :func:`orchardgen.depth.join.pairs`). Frames without one are counted by
    :func:`orchardgen.depth.join.coverage` and reported, never silently dropped. ``depth_kind``: convert
    every frame's depth to it (None: every frame must hold planar pinhole depth, else a one-line error).
    ``with_parts``: also the parts table and pose (``parts``, ``cam2world``: the cut-point error; ``parts``
    stays None in shards without pruning ground truth)."""
    cols = PAIR_COLUMNS + (GEOMETRY_COLUMNS if with_geometry else ()) + (CONVERT_COLUMNS if depth_kind else ()) \
        + (PARTS_COLUMNS if with_parts else ())
    for row, p in join.pairs(data_dir, pred_set, entries, tuple(dict.fromkeys(cols)), depth_kind=depth_kind):
        kind, model = row.get("depth_kind", "planar"), row.get("camera_model", "pinhole")
        if depth_kind is None and (kind, model) != ("planar", "pinhole"):
            raise _not_planar(stage, row["frame_id"], kind, model)
        fp = FramePair(frame_id=row["frame_id"], tree_id=row["tree_id"], split=row["split"],
                       camera_set=row["camera_set"], shot=int(row["shot"]), gt=row["depth"],
                       labels=row["labels"], pred=p, depth_kind=kind, camera_model=model,
                       camera_params=row.get("camera_params"))
        if with_geometry:
            fp.K, fp.cam2world, fp.box_to_world = row["K"], row["cam2world"], row["box_to_world"]
            fp.box_size = tuple(row["meta"].get("box_size") or ()) or None
        if with_parts:
            fp.parts, fp.cam2world = row.get("parts"), row.get("cam2world")
        yield fp


def pairs_of(data_dir, ps, entry: dict, **kw):
    """:func:`iter_pairs` of one entry, each frame's ``split`` the one the entry was
    selected for (``selected_as``: a re-drawn split) or, without it, the shard's."""
    label = entry.get("selected_as")
    for f in iter_pairs(data_dir, ps, [entry], **kw):
        if label is not None:
            f.split = label
        yield f
