"""Ground truth ⋈ predictions: the one join of dataset frames with a prediction set.

A prediction set holds one file per dataset shard (task) whose rows are a subsequence of the shard's rows,
in the shard's order (:class:`orchardgen.depth.predictions.Writer`). :func:`pairs` walks both in step, so
only a row group of each is in memory, and yields ``(frame, prediction)`` for the frames of the given shard
entries that have a prediction, in shard order. Everything that scores or trains on predictions (calibrate
fit/sweep/apply, anchor, eval, refine) goes through it, so the rules are the same everywhere:

* **missing** frames (no prediction) are skipped, never silently: :func:`coverage` counts them beforehand
  from the two manifests, :meth:`Coverage.warn` logs one line, and result documents carry
  :meth:`Coverage.to_dict` (``frames_with_prediction``, ``frames_missing_prediction``);
* an **extra** prediction (its frame is not in the shard, or the set is not in the shard's row order) is a
  one-line :class:`InputError` naming the set, the frame and the task;
* a prediction whose **shape** differs from the ground truth's is a one-line :class:`InputError` naming the
  frame (sets are stored at the ground truth's size: the resolution rule of ``predictions``).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from orchardgen.errors import InputError

log = logging.getLogger("orchardgen.join")

#: What the join itself reads from every row (the shape check needs the size).
KEY_COLUMNS = ("frame_id", "width", "height")


@dataclass(frozen=True)
class Coverage:
    """How many frames of some shards have a prediction in a set."""

    pred: str
    frames: int
    with_prediction: int

    @property
    def missing(self) -> int:
        return self.frames - self.with_prediction

    def to_dict(self) -> dict:
        return {"frames_with_prediction": self.with_prediction, "frames_missing_prediction": self.missing}

    def warn(self) -> None:
        if self.missing:
            log.warning(f"{self.missing} frames have no prediction in {self.pred}")


def _kept(ds, entry: dict) -> set | None:
    """The frame ids an entry of ``Dataset.select`` keeps of its shard (camera positions, views); None: all."""
    from orchardgen.dataset.select import partial

    if not partial(entry):
        return None
    return {r["frame_id"] for r in ds.rows(entry, columns=["frame_id"], decode=False)}


def coverage(pred_set, entries: Iterable[dict], ds=None) -> Coverage:
    """Frames of the shard ``entries`` (manifest rows, or selected ones) with and without a prediction in
    ``pred_set`` (``ds``: the open dataset, for selected entries; default: the set's)."""
    total = have = 0
    for entry in entries:
        total += entry["rows"]
        ids = pred_set.frame_ids(entry["task_id"])
        from orchardgen.dataset.select import partial

        if partial(entry):
            from orchardgen import dataset

            ds = ds or dataset.open(pred_set.dir.parent.parent)
            keep = _kept(ds, entry)
            ids = [i for i in ids if i in keep]
        have += len(ids)
    return Coverage(pred_set.name, total, have)


def pairs(ds, pred_set, entries: Iterable[dict], columns=None,
          depth_kind: str | None = None) -> Iterator[tuple[dict, np.ndarray]]:
    """``(frame, prediction)`` of the frames of ``entries`` that have a prediction, in shard order.

    ``ds``: an open dataset (or its directory); ``columns``: what to decode of each frame (stored or decoded
    names, :func:`orchardgen.dataset.columns.columns_for`; None: everything); ``depth_kind``: the reader's
    depth conversion (:meth:`orchardgen.dataset.reader.Dataset.rows`; None: as stored); the prediction is
    the set's float32 (H, W) map, read-only."""
    from orchardgen import dataset

    if not hasattr(ds, "rows"):
        ds = dataset.open(ds)
    cols = None if columns is None else [*KEY_COLUMNS, *columns]
    for entry in entries:
        preds = pred_set.iter_task(entry["task_id"])
        keep = _kept(ds, entry)
        if keep is not None:  # a selection of the shard's rows: their predictions only
            preds = (x for x in preds if x[0] in keep)
        nxt = next(preds, None)
        if nxt is None:  # no prediction for this shard: nothing to read
            continue
        for f in ds.rows(entry, columns=cols, depth_kind=depth_kind):
            if nxt[0] != f["frame_id"]:
                continue
            fid, p = nxt
            shape = (int(f["height"]), int(f["width"]))
            if p.shape != shape:
                raise InputError(f"{pred_set.dir}: frame {fid}: prediction {p.shape} does not match the ground"
                                 f" truth {shape}")
            yield f, p
            nxt = next(preds, None)
            if nxt is None:  # the rest of the shard has no prediction
                break
        if nxt is not None:
            raise InputError(f"{pred_set.dir}: frame {nxt[0]} of {entry['task_id']} is not in the shard, or the"
                             " predictions are not in the shard's row order")
