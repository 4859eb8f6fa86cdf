"""``dataset export --format webdataset``: tar shards per split for streaming, written by ``webdataset.ShardWriter``.

    OUT/shards.json                         every split's shard files, brace pattern and frame count
    OUT/<split>/<split>-000000.tar, ...     splits named as Hugging Face names them (train, validation, test)

One sample per frame; its key is the frame id with ``.`` written as ``-`` (WebDataset splits a member's name into
key and extension at the first dot), the exact id in ``json``. Members:

* ``rgb.png`` 8-bit sRGB
* ``depth.npy`` (H, W) float32 metres, 0 = no surface; ``labels.npy`` (H, W) uint8 class ids
* ``part_ids.npy``, ``cylinder_ids.npy`` (int32) and ``radius.npy`` (float32), where the frame has them
* ``json``: frame_id, tree_id, split, material, camera_set, shot, view, group_id, K (3×3), cam2world (4×4),
  tree_to_world, box_to_world, depth_kind, camera_model, the parts table and the full metadata (``meta``)

Read::

    import webdataset as wds
    for s in wds.WebDataset("OUT/validation/validation-{000000..000000}.tar", shardshuffle=False).decode("rgb8"):
        s["rgb.png"], s["depth.npy"], s["labels.npy"], s["json"]["K"]

(``decode("rgb8")`` gives the PNG as an (H, W, 3) uint8 array; the ``.npy`` members decode to their arrays with any
decoder.)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from orchardgen import atomic
from orchardgen import frames as frames_mod
from orchardgen.dataset.export import hf_split, put
from orchardgen.errors import InputError

#: Frames per tar shard (at most; also at most :data:`SHARD_BYTES`).
SHARD_FRAMES = 1000
SHARD_BYTES = 1_000_000_000


def sample_key(frame_id: str) -> str:
    return frame_id.replace(".", "-")


def _matrix(m):
    return None if m is None else np.asarray(m, dtype=np.float64).tolist()


def write_webdataset(ds, frames, out: Path, shard_frames: int = SHARD_FRAMES) -> dict:
    import webdataset as wds

    writers, counts, keys = {}, {}, set()
    try:
        for f in frames:
            split = hf_split(f["split"])
            if split not in writers:
                (out / split).mkdir(parents=True, exist_ok=True)
                writers[split] = wds.ShardWriter(str(out / split / f"{split}-%06d.tar"), maxcount=shard_frames,
                                                 maxsize=SHARD_BYTES, verbose=0)
                counts[split] = 0
            key = sample_key(f["frame_id"])
            if key in keys:
                raise InputError(f"frame {f['frame_id']}: its sample key {key!r} is another frame's too")
            keys.add(key)
            doc = {k: f.get(k) for k in ("frame_id", "tree_id", "split", "material", "camera_set", "view",
                                         "group_id", "camera_model", "depth_kind")}
            doc.update(shot=int(f["shot"]), width=int(f["width"]), height=int(f["height"]),
                       box_present=bool(f["box_present"]), K=_matrix(f["K"]), cam2world=_matrix(f["cam2world"]),
                       tree_to_world=_matrix(f["tree_to_world"]), box_to_world=_matrix(f.get("box_to_world")),
                       parts=f.get("parts"), meta=f["meta"])
            sample = {"__key__": key, "rgb.png": frames_mod.encode_png(f["rgb"]),
                      "depth.npy": np.ascontiguousarray(f["depth"], dtype=np.float32),
                      "labels.npy": np.ascontiguousarray(f["labels"], dtype=np.uint8), "json": doc}
            if f.get("part_ids") is not None:
                sample["part_ids.npy"] = np.asarray(f["part_ids"], dtype=np.int32)
                sample["cylinder_ids.npy"] = np.asarray(f["cylinder_ids"], dtype=np.int32)
                sample["radius.npy"] = np.asarray(f["radius"], dtype=np.float32)
            writers[split].write(sample)
            counts[split] += 1
    finally:
        for w in writers.values():
            w.close()
    index = {}
    for split in writers:
        tars = sorted(p.name for p in (out / split).glob(f"{split}-*.tar"))  # synced with the whole export
        index[split] = {"frames": counts[split], "shards": [f"{split}/{t}" for t in tars],
                        "pattern": f"{split}/{split}-{{000000..{len(tars) - 1:06d}}}.tar"}
    put(out / "shards.json", (atomic.dumps({"schema": "orchardgen.export.webdataset/1",
                                          "dataset": ds.manifest.get("name"), "splits": index,
                                          "conventions": frames_mod.CONVENTIONS}, out / "shards.json", indent=1) + "\n").encode())
    return {"frames": sum(counts.values()), "splits": counts}
