"""A map-style ``torch.utils.data.Dataset`` over a dataset's frames, for users' own PyTorch code.

    from torch.utils.data import DataLoader
    from orchardgen.train.torch_data import FrameDataset

    ds = FrameDataset("data/default", split="train", camera_set="box_stereo")
    for batch in DataLoader(ds, batch_size=4, shuffle=True, num_workers=2):
        batch["image"], batch["depth"], batch["K"], batch["cam2world"]

Each sample is a dict of tensors at the frame's full resolution:

* ``image``  (3, H, W) float32 sRGB in [0, 1]
* ``depth``  (H, W) float32 metres (planar z for pinhole frames; 0 = no surface)
* ``labels`` (H, W) int64 class ids (:data:`orchardgen.vocab.LABELS`)
* ``K`` (3, 3) and ``cam2world`` (4, 4) float64 (OpenCV pixel-centre convention and camera frame)
* ``part_ids`` (int64) and ``radius`` (float32) (H, W), where the dataset has the pruning ground truth
* ``frame_id``, ``tree_id``, ``camera_set``, ``view`` (strings), ``shot`` (int)

``transform(sample) -> sample`` (optional) runs on each sample in the worker, before batching: crops, flips,
normalisation. Frames of different sizes need a transform that makes them one size before the default collate.
The dataset is picklable (each DataLoader worker opens the shards itself). This is not the training loader
(:mod:`orchardgen.train.data`, an IterableDataset of normalised crops); it is the plain view of the data.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from orchardgen.dataset import open as open_dataset


class FrameDataset(torch.utils.data.Dataset):
    """The frames :meth:`orchardgen.dataset.reader.Dataset.where` selects (same keywords), as tensors."""

    def __init__(self, data_dir, split=None, tree=None, camera_set=None, material=None, view=None,
                 transform: Callable[[dict], dict] | None = None, parts: bool = True):
        self.data_dir = str(data_dir)
        self.where = dict(split=split, tree=tree, camera_set=camera_set, material=material, view=view)
        self.transform, self.parts = transform, parts
        self._frames = None
        self._len = len(self.frames())

    def frames(self):
        """The reader's :class:`orchardgen.dataset.reader.Frames` (opened in the process that uses it)."""
        if self._frames is None:
            self._frames = open_dataset(self.data_dir).where(**self.where)
        return self._frames

    def __getstate__(self):
        return {**self.__dict__, "_frames": None}

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, i: int) -> dict:
        f = self.frames()[i]
        sample = {
            "image": torch.from_numpy(np.ascontiguousarray(f["rgb"].transpose(2, 0, 1))).float().div_(255.0),
            "depth": torch.from_numpy(f["depth"]),
            "labels": torch.from_numpy(f["labels"].astype(np.int64)),
            "K": torch.from_numpy(np.asarray(f["K"], dtype=np.float64)),
            "cam2world": torch.from_numpy(np.asarray(f["cam2world"], dtype=np.float64)),
            "frame_id": f["frame_id"], "tree_id": f["tree_id"], "camera_set": f["camera_set"], "view": f["view"],
            "shot": int(f["shot"]),
        }
        if self.parts and f.get("part_ids") is not None:
            sample["part_ids"] = torch.from_numpy(f["part_ids"].astype(np.int64))
            sample["radius"] = torch.from_numpy(np.ascontiguousarray(f["radius"], dtype=np.float32))
        return self.transform(sample) if self.transform is not None else sample
