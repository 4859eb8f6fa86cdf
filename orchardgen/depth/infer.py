"""Whole-frame inference of a depth model into a prediction set: the library side of ``orchardgen predictions infer``
(and ``tile``'s loading and frame loop), called by the CLI and the study alike. Models come from the
predictor registry (:mod:`orchardgen.depth.predictor`): the caller registers the torch families first
(``orchardgen.train.predictors.register()``, as the command layer and the study do)."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

from orchardgen.splits import SplitDraw
from orchardgen.errors import InputError

log = logging.getLogger("orchardgen.infer")


def load(predictor, weights, run, device, input_size, checkpoint_kind=None, max_depth=None):
    from orchardgen.depth import predictor as predictors

    given = [x for x in (predictor, weights, run) if x]
    if len(given) != 1:
        raise InputError("give exactly one of --predictor, --weights, --run")
    if checkpoint_kind not in (None, "auto") or max_depth is not None:
        from pathlib import Path

        src = Path(given[0])
        if not (src.is_file() and src.suffix.lower() in (".pth", ".pt")):
            opt = "--max-depth" if checkpoint_kind in (None, "auto") else "--checkpoint-kind"
            raise InputError(f"{opt}: only for an official Depth Anything V2 .pth checkpoint, not {given[0]}")
        p = predictors.load(str(src), device=device, checkpoint_kind=checkpoint_kind, max_depth=max_depth)
    else:
        p = predictors.load(given[0], device=device)
    if input_size is not None:
        if not hasattr(p, "input_size"):
            raise InputError(f"--input-size: predictor {given[0]!r} has no input size")
        p.input_size = input_size
    return p


def _source(p, extra: dict) -> dict:
    info = dict(getattr(p, "info", {}) or {})
    return {"predictor": p.name, "model": info, "pretrained": info.get("pretrained"), **extra}


def run_frames(data, name, p, split, per_frame, extra: dict, split_draw: dict | None = None) -> dict:
    from orchardgen import dataset
    from orchardgen.dataset.select import split_entries
    from orchardgen.depth.predictions import Writer

    ds = dataset.open(data)
    if any(v is not None for v in (split_draw or {}).values()):  # a re-drawn split or a frame selection
        from orchardgen.dataset.select import seeded

        every = ("train", "val") if seeded(split_draw) else tuple(ds.splits)
        by_split, draw = split_entries(data, (split,) if split else every, split_draw)
        entries, extra = [e for es in by_split.values() for e in es], {**extra, "split_draw": draw}
    else:
        entries = ds.select(split=split)
    if not entries:
        raise InputError(f"--split: no shards in split {split!r}")
    w = Writer(data, name, p.kind, _source(p, extra))
    t0 = time.perf_counter()
    n = 0
    total = sum(e["rows"] for e in entries)
    for e in entries:
        def rows(e=e):
            nonlocal n
            for f in ds.rows(e, columns=["frame_id", "rgb", *getattr(p, "frame_columns", ())]):
                if hasattr(p, "use_frame"):  # a camera-aware model reads the frame's lens
                    p.use_frame(f)
                yield f["frame_id"], per_frame(f["rgb"])
                n += 1
                if n % 10 == 0 or n == total:
                    log.info(f"{n}/{total} frames, {(time.perf_counter() - t0) / n:.2f} s per frame")
        w.write_task(e["task_id"], rows())
    return w.finish([], [], {"seconds_per_frame": (time.perf_counter() - t0) / max(n, 1), "predictor_calls": p.calls})


@dataclass(frozen=True)
class PredictJob:
    """``orchardgen predictions infer``: exactly one of ``predictor`` (a built-in name or a path), ``weights`` (a DA2
    directory or official .pth) and ``run_dir`` (a training run's best checkpoint)."""

    data: str
    name: str
    predictor: str | None = None
    weights: str | None = None
    run_dir: str | None = None
    input_size: int | None = None
    checkpoint_kind: str | None = None
    max_depth: float | None = None
    split: str | None = None  # only this split (default: every frame)
    device: str = "cpu"
    split_draw: SplitDraw = field(default_factory=SplitDraw)

    def run(self) -> dict:
        """The new set's manifest."""
        p = load(self.predictor, self.weights, self.run_dir, self.device, self.input_size, self.checkpoint_kind,
                 self.max_depth)
        return run_frames(self.data, self.name, p, self.split, lambda rgb: p.predict(rgb[None])[0], {},
                          self.split_draw.to_dict())
