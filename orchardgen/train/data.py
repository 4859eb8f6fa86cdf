"""Training data: a torch IterableDataset streaming frames from the shards.

* Shards are visited in an order shuffled by (seed, epoch); the frames they hold are numbered as they
  stream, frame k going to rank ``k mod world`` and, within a rank, to DataLoader worker
  ``(k div world) mod workers``. Every rank gets the same number of frames (the remainder is dropped), so
  DDP ranks take the same number of steps.
* A shuffle buffer (seeded by seed, epoch, rank and worker) mixes frames across shards. Each frame's crop
  and flip are drawn from its stored size as its row is read, before decoding.
* Resume (:meth:`ShardFrames.skip_batches`): the batches a run already consumed in this epoch are skipped
  without decoding a PNG. Each worker replays its rows, random draws and buffer exactly as before, keeping
  rows encoded until the skipped part is past, so the stream continues where it stopped, sample for sample.
* DA2 transforms: lower-bound resize (shorter side at least ``size``, each side a multiple of 14;
  bicubic for RGB, **nearest neighbour for depth and labels**, never interpolated), a random ``size``²
  crop and a horizontal flip applied jointly (training), ImageNet normalisation.
* Targets: masks from the labels (trunk, tree = trunk ∪ branch ∪ spur, spur, box; ``all``: every pixel
  with a surface, Table 5's "no mask") and a depth range, on the frame's own depth kind (planar for pinhole
  frames, range for fisheye frames).
* Which frames (:mod:`orchardgen.dataset.select`): bark materials, camera sets with position ranges
  (``cam[0:4]``), the trees of a split re-drawn by ``split_seed`` (``split_trees``, ``val_fraction``: one
  render serves the paper's seeds), ``views = "one-per-rig"`` (one view of each stereo rig, seeded per tree,
  set and shot); :func:`frame_options` gives them from a :class:`~orchardgen.train.config.TrainConfig`.
* ``camera_order`` (DepthFisheye adapters): each sample also carries ``camera``, the embedding of its input
  pixels' rays through the frame's own lens, resized, cropped and flipped with the image.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from orchardgen.vocab import IMAGENET_MEAN, IMAGENET_STD, MASKS, SAMPLE_MASKS
from orchardgen.train.da2 import lower_bound_size

MASK_NAMES = SAMPLE_MASKS
#: With target "all" (ShardFrames(all_mask=True)) samples carry a fifth mask, MASK_NAMES + ALL_MASK: every
#: pixel with a surface in the depth range.
ALL_MASK = ("all",)
#: What a sample needs of its frame (decoded names; the shard columns come from the column table).
SAMPLE_COLUMNS = ("frame_id", "rgb", "depth", "labels", "box_present")


def resize_lower_bound(rgb, depth, labels, size: int):
    h, w = depth.shape
    nh, nw = lower_bound_size(h, w, size)
    if (nh, nw) == (h, w):
        return rgb, depth, labels
    rgb = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_CUBIC)
    depth = cv2.resize(depth, (nw, nh), interpolation=cv2.INTER_NEAREST)
    labels = cv2.resize(labels, (nw, nh), interpolation=cv2.INTER_NEAREST)
    return rgb, depth, labels


def draw_crop(height: int, width: int, size: int, rng: np.random.Generator) -> tuple[int, int, bool]:
    """The random crop (top, left) and flip of a training frame of that stored size, drawn before decoding."""
    h, w = lower_bound_size(height, width, size)
    y = int(rng.integers(0, h - size + 1))
    x = int(rng.integers(0, w - size + 1))
    return y, x, bool(rng.random() < 0.5)


def _tensor(a: np.ndarray, dtype=None) -> torch.Tensor:
    """A tensor of its own memory where ``a`` is read-only (a frame's depth is a view of the shard's buffer,
    and a frame that needs no resize or crop would otherwise reach torch as that view), else without a copy."""
    a = np.ascontiguousarray(a, dtype=dtype)
    return torch.from_numpy(a if a.flags.writeable else a.copy())


def to_sample(frame: dict, size: int, rng: np.random.Generator | None, depth_range=(0.05, 20.0),
              crop: tuple[int, int, bool] | None = None, camera_order: int | None = None,
              mask_names=MASK_NAMES) -> dict:
    """One training (``crop`` from :func:`draw_crop`, or an rng to draw it: random crop and flip) or
    evaluation sample as tensors. ``camera_order``: also the frame's camera embedding (``camera``, real
    spherical harmonics of the input pixels' rays up to that order; :mod:`orchardgen.train.fisheye_embed`)."""
    rgb, depth, labels = resize_lower_bound(frame["rgb"], np.asarray(frame["depth"], np.float32),
                                            frame["labels"], size)
    if crop is None and rng is not None:
        crop = draw_crop(*frame["depth"].shape[:2], size, rng)
    if crop is not None:
        y, x, flip = crop
        rgb, depth, labels = rgb[y:y + size, x:x + size], depth[y:y + size, x:x + size], labels[y:y + size, x:x + size]
        if flip:
            rgb, depth, labels = rgb[:, ::-1], depth[:, ::-1], labels[:, ::-1]
    img = (np.ascontiguousarray(rgb, dtype=np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    in_range = (depth >= depth_range[0]) & (depth <= depth_range[1])
    masks = np.stack([(depth > 0 if m == "all" else np.isin(labels, MASKS[m])) & in_range for m in mask_names])
    extra = {} if camera_order is None else {"camera": _camera(frame, size, crop, camera_order)}
    return {
        "image": torch.from_numpy(img.transpose(2, 0, 1).astype(np.float32)),
        "depth": _tensor(depth, np.float32),
        "masks": _tensor(masks),
        "box_present": torch.tensor(bool(frame.get("box_present", False))),
        "frame_id": frame["frame_id"],
        **extra,
    }


def _camera(frame: dict, size: int, crop, order: int):
    from orchardgen.train import fisheye_embed

    h, w = frame["depth"].shape[:2]
    resized = lower_bound_size(h, w, size)
    window = None if crop is None else (crop[0], crop[1], size, size)
    emb = fisheye_embed.camera_embedding(fisheye_embed.frame_lens(frame), h, w, resized, window,
                                         bool(crop is not None and crop[2]), order)
    return torch.from_numpy(emb)


def model_inputs(batch: dict, device) -> dict:
    """The model's keyword arguments for a batch: ``pixel_values``, and ``camera`` where the batch has it."""
    out = {"pixel_values": batch["image"].to(device)}
    if "camera" in batch:
        out["camera"] = batch["camera"].to(device)
    return out


class ShardFrames(torch.utils.data.IterableDataset):
    def __init__(self, data_dir, split: str, size: int = 518, seed: int = 0, train: bool = True,
                 camera_sets=None, shuffle_buffer: int = 32, depth_range=(0.05, 20.0), rank: int = 0, world: int = 1,
                 camera_order: int | None = None, split_seed: int | None = None, split_trees: int | None = None,
                 val_fraction: float | None = None, views: str = "all", view_seed: int = 0, materials=None,
                 all_mask: bool = False, rig_views=None):
        from orchardgen import dataset
        from orchardgen.dataset.select import resolve_splits

        self.data_dir = str(data_dir)
        self.split, self.size, self.seed, self.train = split, size, seed, train
        self.camera_sets = list(camera_sets) if camera_sets else None
        self.shuffle_buffer, self.depth_range = shuffle_buffer, tuple(depth_range)
        self.rank, self.world = rank, world
        self.camera_order = camera_order  # not None: samples carry the camera embedding (DepthFisheye)
        self.all_mask = all_mask  # samples carry the fifth mask "all" (target = "all")
        self.epoch = 0
        self._skip = (0, 1)
        # The split's trees (the manifest's, or re-drawn with split_seed) and its shards, camera positions
        # and views; split_record says which trees (written into the run's outputs).
        res = resolve_splits(dataset.open(data_dir), split_seed=split_seed, split_trees=split_trees,
                             val_fraction=val_fraction, splits=(split,), camera_set=self.camera_sets, views=views,
                             view_seed=view_seed, material=list(materials) if materials else None,
                             view=list(rig_views) if rig_views else None)
        self._entries = [e for e in res.entries[split] if e["rows"] > 0]
        self.split_record = res.record
        if not self._entries:
            raise ValueError(f"no shards in split {split!r}" + (f" for camera sets {self.camera_sets}"
                                                                 if self.camera_sets else ""))
        if camera_order is None:  # a camera-blind model learns one kind of depth: never planar and range mixed
            ds = dataset.open(data_dir)
            kinds = {}
            for e in self._entries:  # a shard is one camera set: its first row tells its kind
                row = next(iter(ds.rows(e, columns=["frame_id", "depth_kind"], decode=False)), None)
                if row is not None:
                    kinds.setdefault(row.get("depth_kind") or "planar", row["frame_id"])
            if len(kinds) > 1:
                from orchardgen.errors import InputError

                raise InputError(f"train: split {split!r} mixes planar and range depth (e.g. frames "
                                 f"{', '.join(sorted(kinds.values()))}): select camera sets of one depth kind"
                                 " ([data] camera_sets), or use the camera-aware adapter ([model] adapter = \"daa\")")

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def skip_batches(self, batches: int, batch_size: int) -> None:
        """Resume: leave out the first ``batches`` batches a DataLoader (``drop_last=True``) over this
        dataset would give, without decoding their rows."""
        self._skip = (int(batches), int(batch_size))

    def _resume_plan(self, nw: int) -> tuple[int, list[int]]:
        """Where the skipped batches leave each of ``nw`` workers: (the worker that gives the next batch,
        samples each worker already gave). A DataLoader takes batches from its workers in turn (0, 1, …),
        leaving out a worker once it has no whole batch left; a resumed DataLoader starts again at its
        worker 0, so worker ``i`` of the resumed loader plays worker ``(i + next) mod nw``."""
        batches, bs = self._skip
        have = [len(range(w, len(self), nw)) // bs for w in range(nw)]
        taken = [0] * nw
        w = -1
        while batches > 0 and taken != have:
            w = (w + 1) % nw
            if taken[w] < have[w]:
                taken[w] += 1
                batches -= 1
        return (w + 1) % nw, [t * bs for t in taken]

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
        first, skipped = self._resume_plan(nw)
        wid = (wid + first) % nw
        skip = skipped[wid]
        ds = dataset.open(self.data_dir)
        per_rank = len(self)
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(2, self.epoch, self.rank, wid)))
        buffer: list = []  # decoded samples, or (row, crop) while skipping
        k = 0
        for e in self._ordered_entries():
            for row in ds.rows(e, columns=self._columns(), decode=False):
                mine = k % self.world == self.rank and (k // self.world) % nw == wid and k // self.world < per_rank
                k += 1
                if not mine:
                    continue
                crop = draw_crop(int(row["height"]), int(row["width"]), self.size, rng) if self.train else None
                # While skipping, rows wait encoded (one popped later may still be skipped); after, decoded.
                item = (row, crop) if skip > 0 else self._sample(row, crop)
                if not self.train or self.shuffle_buffer <= 1:
                    out = [item]
                else:
                    buffer.append(item)
                    out = [buffer.pop(int(rng.integers(len(buffer))))] if len(buffer) >= self.shuffle_buffer else []
                for it in out:
                    if skip > 0:
                        skip -= 1  # consumed before the resume: never decoded
                        continue
                    yield self._sample(*it) if isinstance(it, tuple) else it
        while buffer:
            it = buffer.pop(int(rng.integers(len(buffer))) if self.train else 0)
            if skip > 0:
                skip -= 1
                continue
            yield self._sample(*it) if isinstance(it, tuple) else it

    def _columns(self) -> tuple[str, ...]:
        from orchardgen.train.fisheye_embed import CAMERA_COLUMNS

        return SAMPLE_COLUMNS + (CAMERA_COLUMNS if self.camera_order is not None else ())

    def _sample(self, row: dict, crop) -> dict:
        from orchardgen.dataset.shard import decode_row

        return to_sample(decode_row(row), self.size, None, self.depth_range, crop, self.camera_order,
                         mask_names=MASK_NAMES + ALL_MASK if self.all_mask else MASK_NAMES)


def frame_options(cfg) -> dict:
    """The :class:`ShardFrames` keywords of a training configuration's frame selection: the seeded tree
    split (``split_seed``, ``split_trees``, ``val_fraction``), ``views`` (one view per rig seeded by the
    run's seed), the bark ``materials``, the ``rig_views`` and, for target ``all``, its mask."""
    out = {"views": cfg.views, "view_seed": cfg.seed, "materials": list(cfg.materials) or None,
           "all_mask": cfg.target == "all", "rig_views": list(cfg.rig_views) or None}
    if cfg.split_seed is not None:
        out.update(split_seed=cfg.split_seed, split_trees=cfg.split_trees, val_fraction=cfg.val_fraction)
    return out


def split_record(data_dir, cfg) -> dict:
    """How a run's trees were split (the seed's draw, or the manifest's split), for its outputs."""
    from orchardgen import dataset
    from orchardgen.dataset.select import resolve_splits

    o = frame_options(cfg)
    return resolve_splits(dataset.open(data_dir), split_seed=o.get("split_seed"), split_trees=o.get("split_trees"),
                          val_fraction=o.get("val_fraction"), splits=(cfg.train_split, cfg.val_split)).record


def steps_per_epoch(ds: ShardFrames, batch_size: int) -> int:
    return max(1, math.floor(len(ds) / batch_size))
