"""``selfsup predict``: a run's depth for every frame of a split, as a prediction set that ``predictions eval`` scores.

Depth is predicted at the run's working size and resized to each frame's size (bilinear, pixel-centre
aligned). The set's kind is ``metric``: with ground-truth poses the network's depth is in metres; with
predicted poses it is known up to scale, and ``predictions eval``'s median-scaled block is the fair score (or
``--scale median`` writes each frame multiplied by median(GT)/median(pred) over its GT pixels, the usual
monocular protocol; a diagnostic that reads the ground truth). With predicted poses, the pose error (ATE/RPE)
of the split's sequences against the rendered poses is recorded in ``predictions.json`` (``pose_error``).
"""

from __future__ import annotations


import cv2
import numpy as np
import torch

from orchardgen import dataset
from orchardgen.errors import InputError
from orchardgen.selfsup import config as configs
from orchardgen.learn.predict import write_set
from orchardgen.selfsup import data, poses
from orchardgen.selfsup.train import STAGE, _sequence_steps, load_run, predict_depth

SCALES = ("none", "median")


def predict(run_dir, data_dir, name: str, split: str | None = None, scale: str = "none", device: str = "cpu",
            batch: int = 8) -> dict:
    if scale not in SCALES:
        raise InputError(f"--scale: must be one of {', '.join(SCALES)}, got {scale!r}")
    model, cfg = load_run(run_dir, device)
    dev = next(model.parameters()).device
    ds = dataset.open(data_dir)
    splits = [split] if split else sorted(ds.splits)
    shard_entries = [e for sp in splits for e in data.entries(ds, sp, cfg.camera_sets)]
    if not shard_entries:
        raise InputError(f"{data_dir}: no shards in split(s) {', '.join(splits)}"
                         + (f" of camera sets {', '.join(cfg.camera_sets)}" if cfg.camera_sets else ""))
    configs.check_dataset(cfg, ds, "selfsup predict", splits=splits)
    source = {"poses": cfg.poses, "scale": scale, "cmoga": cfg.cmoga, "depth_net": cfg.depth_net,
              "pose_net": cfg.pose_net, "working_size": [cfg.width, cfg.height]}
    per_seq = []
    size = (cfg.width, cfg.height)

    def tasks():
        with torch.no_grad():
            for e in shard_entries:
                frames = []
                for f in ds.rows(e, columns=data.FRAME_COLUMNS):
                    p = data.prepare(f, size)
                    p.update(view=f["view"], shot=f["shot"], group_id=f["group_id"], full_gt=f["depth"])
                    frames.append(p)
                rows = []
                for i in range(0, len(frames), batch):
                    chunk = frames[i:i + batch]
                    rgb = torch.from_numpy(np.stack([f["rgb"] for f in chunk])).to(dev)
                    for f, d in zip(chunk, predict_depth(model, rgb, cfg).cpu().numpy()):
                        h, wd = f["full_gt"].shape
                        out = cv2.resize(d, (wd, h), interpolation=cv2.INTER_LINEAR)
                        if scale == "median":
                            g = f["full_gt"] > 0
                            if g.any():
                                out = out * float(np.median(f["full_gt"][g]) / np.median(out[g]))
                        rows.append((f["frame_id"], out.astype(np.float32)))
                yield e["task_id"], rows
                if cfg.poses == "predicted":
                    for seq in data.frame_sequences(frames):
                        if len(seq) > 1:
                            per_seq.append(poses.sequence_errors(*_sequence_steps(model, frames, seq, dev)))

    return write_set(run_dir, STAGE, data_dir, name, source, tasks(),
                     lambda: {"pose_error": poses.summary(per_seq)} if per_seq else {})
