"""Sequences and training samples for self-supervised depth, from the shards (numpy only).

**Sequences.** A shard is one tree × material × camera set. Within it, the frames of one view (``c``, ``l``,
``r``, …) ordered by shot form a sequence: an ``arc`` or ``levels`` set gives one camera stepping through
its poses. Where a group id is shared by frames of several shots (a camera set whose groups *are*
sequences), each group is a sequence of its own. A sequence never crosses shards, so never mixes trees,
splits, materials or camera sets.

**Samples.** Each frame of a sequence is a target; its sources are the frames at ``offsets`` (default −1, +1)
within the sequence. At the ends, the missing sources are replaced by the ones that exist (a duplicated
source changes nothing under the per-pixel minimum); a sequence of one frame gives no sample.

Each frame is prepared at the working size: RGB by area averaging in [0, 1], GT depth and labels by nearest
neighbour (for scoring only, never for training), K scaled about pixel centres, cam2world as stored. A
sample also carries the ground-truth relative poses ``T_gt`` (target camera → source camera:
``inv(cam2world_s) · cam2world_t``) for the ground-truth-pose variant and for pose scoring.

**Augmentation** (training, each with probability 0.5, the same for every frame of a sample): a horizontal
flip of the whole sample (K's cx → W − 1 − cx, poses mirrored ``F·T·F`` with F = diag(−1, 1, 1, 1)); colour
jitter (brightness, contrast, saturation, hue) of the network inputs only: the photometric loss compares the
un-jittered images.
"""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np

from orchardgen.errors import InputError
from orchardgen.vocab import MASKS

#: What a frame of a sequence needs (stored or decoded names).
FRAME_COLUMNS = ("frame_id", "view", "shot", "group_id", "rgb", "depth", "labels", "K", "cam2world", "camera_model")
INDEX_COLUMNS = ("frame_id", "view", "shot", "group_id")
FLIP = np.diag([-1.0, 1.0, 1.0, 1.0])


def scaled_K(K: np.ndarray, src_size: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """K of an image resized from ``src_size`` (w, h) to ``size`` (W, H), OpenCV pixel-centre convention."""
    (w, h), (W, H) = src_size, size
    K = np.array(K, dtype=np.float64)
    out = K.copy()
    out[0] *= W / w
    out[1] *= H / h
    out[0, 2] = (K[0, 2] + 0.5) * W / w - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * H / h - 0.5
    return out


def prepare(f: dict, size: tuple[int, int]) -> dict:
    """One decoded frame at the working size ``size`` (W, H)."""
    W, H = size
    h, w = f["rgb"].shape[:2]
    rgb = cv2.resize(f["rgb"], (W, H), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    out = {"rgb": np.ascontiguousarray(rgb.transpose(2, 0, 1)), "K": scaled_K(f["K"], (w, h), size),
           "cam2world": np.asarray(f["cam2world"], dtype=np.float64), "frame_id": f["frame_id"]}
    if "depth" in f:
        out["gt"] = cv2.resize(f["depth"], (W, H), interpolation=cv2.INTER_NEAREST)
    if "labels" in f:
        out["labels"] = cv2.resize(f["labels"], (W, H), interpolation=cv2.INTER_NEAREST)
    return out


def sequences(index: list[dict]) -> list[list[int]]:
    """The sequences of one shard: lists of row numbers, each in shot order. ``index``: per row, its
    ``view``, ``shot`` and ``group_id`` (see the module docstring)."""
    shots_of: dict[str, set] = {}
    for r in index:
        shots_of.setdefault(r["group_id"], set()).add(r["shot"])
    seqs: dict[tuple, list[int]] = {}
    for i, r in enumerate(index):
        group = r["group_id"] if len(shots_of[r["group_id"]]) > 1 else None
        seqs.setdefault((group, r["view"]), []).append(i)
    out = [sorted(m, key=lambda i: (index[i]["shot"], index[i]["frame_id"])) for m in seqs.values()]
    return sorted(out, key=lambda m: m[0])


def sample_pairs(seq: list[int], offsets) -> list[tuple[int, tuple[int, ...]]]:
    """(target, sources) row numbers of every frame of a sequence (see the module docstring)."""
    out = []
    n = len(seq)
    for k in range(n):
        have = [seq[k + o] for o in offsets if 0 <= k + o < n]
        if not have:
            continue
        sources = tuple(have[j % len(have)] for j in range(len(offsets)))
        out.append((seq[k], sources))
    return out


def entries(ds, split, camera_sets=()) -> list[dict]:
    return ds.select(split=split, camera_set=list(camera_sets) if camera_sets else None)


def count_samples(ds, shard_entries, offsets) -> int:
    """Samples in these shards (reads only the index columns)."""
    return sum(len(shard_pairs(ds, e, offsets)) for e in shard_entries)


def shard_frames(ds, entry, size) -> list[dict]:
    """The prepared frames of one shard, in file order."""
    out = []
    for f in ds.rows(entry, columns=FRAME_COLUMNS):
        if f.get("camera_model", "pinhole") != "pinhole":
            raise InputError(f"{entry['path']}: {f['frame_id']}: a {f['camera_model']} frame; self-supervised"
                             " training warps pinhole frames only (rectify fisheye sets first: dataset rectify)")
        p = prepare(f, size)
        p.update(view=f["view"], shot=f["shot"], group_id=f["group_id"])
        out.append(p)
    return out


def make_sample(frames: list[dict], target: int, sources: tuple[int, ...]) -> dict:
    t = frames[target]
    T = np.stack([np.linalg.inv(frames[s]["cam2world"]) @ t["cam2world"] for s in sources])
    return {"target": t["rgb"], "sources": np.stack([frames[s]["rgb"] for s in sources]), "K": t["K"],
            "T_gt": T, "gt": t["gt"], "labels": t["labels"], "frame_id": t["frame_id"],
            "source_ids": [frames[s]["frame_id"] for s in sources]}


# ------------------------------------------------------------------ augmentation


def _grey(img: np.ndarray) -> np.ndarray:
    return 0.299 * img[..., 0, :, :] + 0.587 * img[..., 1, :, :] + 0.114 * img[..., 2, :, :]


_YIQ = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_RGB = np.linalg.inv(_YIQ)


def jitter(imgs: np.ndarray, draws: np.ndarray, factors: np.ndarray, brightness: float, contrast: float,
           saturation: float, hue: float) -> np.ndarray:
    """Colour jitter of (..., 3, H, W) images in [0, 1], the same draw for all of them; each of brightness,
    contrast, saturation and hue with probability 0.5 (``draws`` < 0.5; factors uniform in [1 − x, 1 + x] from
    ``factors`` in [-1, 1], hue a rotation of the chroma by up to ``hue`` of a turn)."""
    out = imgs.astype(np.float32, copy=True)
    if brightness and draws[0] < 0.5:
        out *= 1.0 + brightness * factors[0]
    if contrast and draws[1] < 0.5:
        mean = _grey(out).mean(axis=(-1, -2), keepdims=True)[..., None, :, :]
        out = (out - mean) * (1.0 + contrast * factors[1]) + mean
    if saturation and draws[2] < 0.5:
        g = _grey(out)[..., None, :, :]
        out = (out - g) * (1.0 + saturation * factors[2]) + g
    if hue and draws[3] < 0.5:
        a = 2 * np.pi * hue * factors[3]
        rot = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
        M = (_RGB @ rot @ _YIQ).astype(np.float32)
        out = np.einsum("ij,...jhw->...ihw", M, out)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def flipped(s: dict) -> dict:
    """The sample mirrored left to right (images, labels, GT, K, poses)."""
    W = s["target"].shape[-1]
    K = s["K"].copy()
    K[0, 2] = W - 1 - K[0, 2]
    return {**s, "target": s["target"][..., ::-1].copy(), "sources": s["sources"][..., ::-1].copy(), "K": K,
            "T_gt": FLIP @ s["T_gt"] @ FLIP, "gt": s["gt"][:, ::-1].copy(), "labels": s["labels"][:, ::-1].copy()}


def augment_draws(rng: np.random.Generator, cfg) -> tuple:
    """A sample's augmentation, drawn before its pixels are read: (flip, jitter draws, jitter factors)."""
    flip = bool(cfg.flip and rng.random() < 0.5)
    return flip, rng.random(4), rng.uniform(-1.0, 1.0, 4)


def augment(s: dict, draws: tuple, cfg) -> dict:
    flip, chance, factors = draws
    if flip:
        s = flipped(s)
    both = np.concatenate([s["target"][None], s["sources"]])
    aug = jitter(both, chance, factors, cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue)
    return {**s, "target_in": aug[0], "sources_in": aug[1:]}


# ------------------------------------------------------------------ samples and batches


def shard_pairs(ds, entry, offsets) -> list[tuple[int, tuple[int, ...]]]:
    """(target, sources) row numbers of one shard's samples, in :func:`shard_samples` order (index columns only)."""
    index = list(ds.rows(entry, columns=INDEX_COLUMNS))
    return [p for seq in sequences(index) for p in sample_pairs(seq, offsets)]


def samples(ds, shard_entries, cfg, rng: np.random.Generator | None = None, buffer: int = 64,
            skip: int = 0) -> Iterator[dict]:
    """The samples of these shards after the first ``skip``. With ``rng``: shards in a random order, samples
    drawn from a shuffle buffer and augmented; without: in order, not augmented (``target_in`` = ``target``).
    The order and every augmentation are drawn first, on the shards' index columns alone, so the skipped
    samples are never decoded and a shard is decoded only when one of its samples is left (a resumed epoch
    continues with exactly the samples an uninterrupted one would have given)."""
    size = (cfg.width, cfg.height)
    order = list(range(len(shard_entries)))
    if rng is not None:
        rng.shuffle(order)
    pairs = {i: shard_pairs(ds, shard_entries[i], cfg.offsets) for i in order}
    plan: list[tuple[tuple[int, int], tuple | None]] = []
    buf: list[tuple[int, int]] = []

    def pop():
        key = buf.pop(int(rng.integers(len(buf))) if rng is not None else 0)
        plan.append((key, augment_draws(rng, cfg) if rng is not None else None))

    for i in order:
        for k in range(len(pairs[i])):
            buf.append((i, k))
            if rng is None or len(buf) >= buffer:
                pop()
    while buf:
        pop()
    rest = plan[skip:]
    left: dict[int, int] = {}
    for (i, _), _ in rest:
        left[i] = left.get(i, 0) + 1
    frames: dict[int, list[dict]] = {}
    for (i, k), draws in rest:
        if i not in frames:
            frames[i] = shard_frames(ds, shard_entries[i], size)
        t, src = pairs[i][k]
        s = make_sample(frames[i], t, src)
        left[i] -= 1
        if not left[i]:
            del frames[i]  # its last sample: the shard's frames go
        yield augment(s, draws, cfg) if draws is not None else {**s, "target_in": s["target"],
                                                                 "sources_in": s["sources"]}


def frame_sequences(frames: list[dict]) -> list[list[int]]:
    """:func:`sequences` of prepared frames (:func:`shard_frames`)."""
    return sequences([{k: f[k] for k in INDEX_COLUMNS} for f in frames])


def shard_samples(frames: list[dict], offsets) -> Iterator[dict]:
    """The samples of one shard's prepared frames, sequence by sequence, in order."""
    for seq in frame_sequences(frames):
        for t, src in sample_pairs(seq, offsets):
            yield make_sample(frames, t, src)


ARRAYS = ("target", "sources", "target_in", "sources_in", "K", "T_gt", "gt", "labels")


def batches(stream, batch: int) -> Iterator[dict]:
    """Stacked samples, ``batch`` at a time (the last batch may be smaller)."""
    chunk: list[dict] = []

    def stack():
        out = {k: np.stack([c[k] for c in chunk]) for k in ARRAYS}
        out["frame_ids"] = [c["frame_id"] for c in chunk]
        out["source_ids"] = [c["source_ids"] for c in chunk]
        return out

    for s in stream:
        chunk.append(s)
        if len(chunk) == batch:
            yield stack()
            chunk = []
    if chunk:
        yield stack()


def score_mask(labels: np.ndarray, gt: np.ndarray, name: str, depth_range) -> np.ndarray:
    """Scored pixels: the named mask (``all``: every pixel) with GT > 0 within the depth range."""
    m = (gt > 0) & (gt >= depth_range[0]) & (gt <= depth_range[1])
    if name != "all":
        m &= np.isin(labels, MASKS[name])
    return m
