"""Training data: a torch IterableDataset streaming frames from the shards.

* Shards are visited in an order shuffled by (seed, epoch); the frames they hold are numbered as they
  stream, frame k going to rank ``k mod world`` and, within a rank, to DataLoader worker
  ``(k div world) mod workers``. Every rank gets the same number of frames (the remainder is dropped), so
  DDP ranks take the same number of steps.
* A shuffle buffer (seeded by seed, epoch, rank and worker) mixes frames across shards.
* DA2 transforms: lower-bound resize (shorter side at least ``size``, each side a multiple of 14;
  bicubic for RGB, **nearest neighbour for depth and labels**, never interpolated), a random ``size``²
  crop and a horizontal flip applied jointly (training), ImageNet normalisation.
* Targets: masks from the labels (trunk, tree = trunk ∪ branch ∪ spur, spur, box) and a depth range.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from orchardgen.frames import MASKS
from orchardgen.train.da2 import IMAGENET_MEAN, IMAGENET_STD, lower_bound_size

MASK_NAMES = ("trunk", "tree", "spur", "box")


def resize_lower_bound(rgb, depth, labels, size: int):
    h, w = depth.shape
    nh, nw = lower_bound_size(h, w, size)
    if (nh, nw) == (h, w):
        return rgb, depth, labels
    rgb = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_CUBIC)
    depth = cv2.resize(depth, (nw, nh), interpolation=cv2.INTER_NEAREST)
    labels = cv2.resize(labels, (nw, nh), interpolation=cv2.INTER_NEAREST)
    return rgb, depth, labels


def to_sample(frame: dict, size: int, rng: np.random.Generator | None, depth_range=(0.05, 20.0)) -> dict:
    """One training (rng given: random crop and flip) or evaluation sample as tensors."""
    rgb, depth, labels = resize_lower_bound(frame["rgb"], np.asarray(frame["depth"], np.float32),
                                            frame["labels"], size)
    if rng is not None:
        h, w = depth.shape
        y = int(rng.integers(0, h - size + 1))
        x = int(rng.integers(0, w - size + 1))
        rgb, depth, labels = rgb[y:y + size, x:x + size], depth[y:y + size, x:x + size], labels[y:y + size, x:x + size]
        if rng.random() < 0.5:
            rgb, depth, labels = rgb[:, ::-1], depth[:, ::-1], labels[:, ::-1]
    img = (np.ascontiguousarray(rgb, dtype=np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    in_range = (depth >= depth_range[0]) & (depth <= depth_range[1])
    masks = np.stack([np.isin(labels, MASKS[m]) & in_range for m in MASK_NAMES])
    return {
        "image": torch.from_numpy(img.transpose(2, 0, 1).astype(np.float32)),
        "depth": torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32)),
        "masks": torch.from_numpy(np.ascontiguousarray(masks)),
        "box_present": torch.tensor(bool(frame.get("box_present", False))),
        "frame_id": frame["frame_id"],
    }


class ShardFrames(torch.utils.data.IterableDataset):
    def __init__(self, data_dir, split: str, size: int = 518, seed: int = 0, train: bool = True,
                 camera_sets=None, shuffle_buffer: int = 32, depth_range=(0.05, 20.0), rank: int = 0, world: int = 1):
        from orchardgen import dataset

        self.data_dir = str(data_dir)
        self.split, self.size, self.seed, self.train = split, size, seed, train
        self.camera_sets = list(camera_sets) if camera_sets else None
        self.shuffle_buffer, self.depth_range = shuffle_buffer, tuple(depth_range)
        self.rank, self.world = rank, world
        self.epoch = 0
        self._entries = dataset.open(data_dir).select(split=split, camera_set=self.camera_sets)
        if not self._entries:
            raise ValueError(f"no shards in split {split!r}" + (f" for camera sets {self.camera_sets}"
                                                                 if self.camera_sets else ""))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        """Frames this rank sees per epoch."""
        return sum(e["rows"] for e in self._entries) // self.world

    def _ordered_entries(self):
        if not self.train:
            return list(self._entries)
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(1, self.epoch)))
        return [self._entries[i] for i in rng.permutation(len(self._entries))]

    def __iter__(self):
        from orchardgen import dataset

        info = torch.utils.data.get_worker_info()
        wid, nw = (info.id, info.num_workers) if info else (0, 1)
        ds = dataset.open(self.data_dir)
        per_rank = len(self)
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(2, self.epoch, self.rank, wid)))
        aug = rng if self.train else None
        buffer: list[dict] = []
        k = 0
        cols = ["frame_id", "width", "height", "rgb_png", "depth", "labels_png", "box_present"]
        for e in self._ordered_entries():
            for row in ds.frames(split=e["split"], tree=e["tree_id"], camera_set=e["camera_set"],
                                 material=e["material"], columns=cols, decode=False):
                mine = k % self.world == self.rank and (k // self.world) % nw == wid and k // self.world < per_rank
                k += 1
                if not mine:
                    continue
                from orchardgen.dataset.shard import decode_row

                sample = to_sample(decode_row(row), self.size, aug, self.depth_range)
                if not self.train or self.shuffle_buffer <= 1:
                    yield sample
                    continue
                buffer.append(sample)
                if len(buffer) >= self.shuffle_buffer:
                    yield buffer.pop(int(rng.integers(len(buffer))))
        while buffer:
            yield buffer.pop(int(rng.integers(len(buffer))) if self.train else 0)


def steps_per_epoch(ds: ShardFrames, batch_size: int) -> int:
    return max(1, math.floor(len(ds) / batch_size))
