"""Rendering for the tests: a recipe's jobs for the tiny tree in one Blender process (``render_jobs``), a
rendered frame folder packed into a dataset (``pack_frames``), and the distance of camera-space points to the
tree's cylinders (``surface_error``). Only tests under tests/render and tests/e2e use this module."""

import json
from pathlib import Path

import numpy as np

from tests.helpers import TINY


def render_jobs(out_dir, recipe_path, *, seed=0, gt_only=True, sets=None, edit=None, samples=None):
    """Build the jobs of a recipe for the tiny tree, optionally edit them, merge them into one job
    (one Blender process) and render it. Returns the output directory.

    ``edit`` gets each job as its JSON dict (``RenderJob.to_dict()``) and returns it edited; scene objects it
    puts in may also be written the short way, ``{"name", "class_id", "material", "to_world"?}`` plus one
    geometry key (``"sphere": {"center", "radius", ...}``, ``"box": [sx, sy, sz]``, ``"plane": size``,
    ``"cylinders": {"start", "end", "radius"}``), and are turned into typed objects here."""
    from dataclasses import replace

    from orchardgen.scene import job as jobs
    from orchardgen.scene import recipe as recipes
    from orchardgen.scene.objects import RenderJob
    from orchardgen.scene.run import run_job
    from orchardgen.trees import model

    rec = recipes.load(recipe_path)
    tree = model.load(TINY)
    built = [jobs.build(rec, tree, TINY, cs, out_dir=out_dir, seed=seed, samples=samples or rec.render.samples,
                        gt_only=gt_only) for cs in recipes.pick_sets(rec, sets)]
    if edit is not None:
        built = [RenderJob.from_dict(_typed_objects(edit(j.to_dict()))) for j in built]
    merged = replace(built[0], frames=[f for j in built for f in j.frames],
                     box=next((j.box for j in built if j.box), built[0].box))
    run_job(merged, Path(out_dir) / ".job.json")
    return Path(out_dir)


def _typed_objects(job: dict) -> dict:
    """Give the short-form scene objects of an edited job dict their JSON form (a "type" tag, flat fields)."""
    out = []
    for o in job["objects"]:
        if "type" not in o:
            o = dict(o)
            kind = next(k for k in ("sphere", "box", "plane", "cylinders") if k in o)
            geo = o.pop(kind)
            o.update(geo if isinstance(geo, dict) else {"size": geo})
            o["type"] = kind
        out.append(o)
    return {**job, "objects": out}


def pack_frames(src, root, name, split="val"):
    """The complete frames in ``src`` as a dataset at ``root``: one shard, one tree."""
    from orchardgen import frames
    from orchardgen.dataset import manifest, shard

    ids = frames.list_ids(src)
    tree_id = json.loads((src / f"{ids[0]}.json").read_text())["tree_id"]
    task = f"{tree_id}.bark_brown.{name}"
    path = root / "shards" / split / tree_id / f"{task}.parquet"
    shard.write(path, (shard.frame_row(src, fid, split) for fid in ids), len(ids),
                {"schema": shard.SHARD_SCHEMA, "task": {"task_id": task}})
    shard.write_sidecar(root, {"task_id": task, "index": 0, "split": split, "tree_id": tree_id,
                               "config_hash": "0" * 64, "seed": 0}, len(ids), {})
    entry = {"path": str(path.relative_to(root)), "task_id": task, "tree_id": tree_id, "split": split,
             "material": "bark_brown", "camera_set": name, "rows": len(ids), "bytes": path.stat().st_size,
             "sha256": shard.sha256_file(path)}
    (root / "dataset.json").write_text(json.dumps({
        "schema": manifest.MANIFEST_SCHEMA, "name": name, "splits": {split: [tree_id]}, "shards": [entry],
        "totals": {"frames": len(ids), "shards": 1, "trees": 1, "bytes": entry["bytes"]}}))
    return root


def camera_points(p, m):
    """Points ``p`` (N×3) through the 4×4 transform ``m``."""
    m = np.asarray(m)
    return p @ m[:3, :3].T + m[:3, 3]


def surface_error(points, tree, rows, to_world):
    """For each camera-space point, its distance to the surface of the nearest of the tree's cylinders ``rows``."""
    a = camera_points(tree.start[rows], to_world)
    b = camera_points(tree.end[rows], to_world)
    r0, r1 = tree.radius_start[rows], tree.radius_end[rows]
    ab = b - a
    t = np.clip(np.einsum("nmk,mk->nm", points[:, None, :] - a[None], ab) / (ab * ab).sum(1), 0, 1)
    foot = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(points[:, None, :] - foot, axis=2)
    return np.abs(d - (r0 + t * (r1 - r0))).min(axis=1)
