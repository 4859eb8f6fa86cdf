"""``dataset view``: a dataset's frames as a Rerun recording (``rerun-sdk``), for a 3-D look at what was rendered.

Entities (timeline ``frame``: the frame's index in the selection; each frame's id in ``frame_id`` as a text log)::

    world                      z up (right-handed), metres
    world/tree                 the current frame's tree: Transform3D tree_to_world, then
    world/tree/trunk|branch|spur   its cylinders as Capsules3D (mean radius), coloured by kind
    world/camera               Transform3D cam2world + Pinhole (K, resolution, OpenCV axes: x right, y down, z fwd)
    world/camera/rgb           Image (8-bit sRGB)
    world/camera/depth         DepthImage, metres (meter = 1), 0 = no surface
    world/camera/labels        SegmentationImage of class ids; the class names and colours are the annotation
                               context logged on ``world/camera``
    world/camera/pred/<NAME>   DepthImage of a prediction set (``--pred NAME``) beside the ground truth
    frame_id                   TextLog of the frame id

The recording is written to a temporary file beside ``OUT`` and renamed when complete. ``--spawn`` then opens it in
the Rerun viewer (the ``rerun`` command rerun-sdk installs) where there is one; without it, open the file with
``rerun OUT.rrd``.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np

from orchardgen import vocab
from orchardgen.errors import InputError
from orchardgen.preview import LABEL_COLOURS

log = logging.getLogger("orchardgen.dataset")

KIND_NAMES = ("trunk", "branch", "spur")


def capsules(tree) -> dict[str, dict]:
    """Per kind: the Capsules3D fields of a tree's cylinders (start at ``translations``, axis +z rotated onto the
    cylinder's axis by ``quaternions`` (x, y, z, w), ``lengths``, ``radii`` the mean of the two end radii)."""
    from orchardgen.trees.model import KINDS

    out = {}
    d = tree.end - tree.start
    length = np.linalg.norm(d, axis=1)
    u = d / np.maximum(length, 1e-12)[:, None]
    # the shortest rotation taking +z onto u: q = (z × u, 1 + z·u), normalised; u = -z turns about x
    q = np.column_stack([-u[:, 1], u[:, 0], np.zeros(len(u)), 1.0 + u[:, 2]])
    flip = q[:, 3] < 1e-9
    q[flip] = [1.0, 0.0, 0.0, 0.0]
    q /= np.linalg.norm(q, axis=1)[:, None]
    for name in KIND_NAMES:
        m = tree.kind == KINDS[name]
        if m.any():
            out[name] = {"translations": tree.start[m], "quaternions": q[m], "lengths": length[m],
                         "radii": 0.5 * (tree.radius_start[m] + tree.radius_end[m]), "class_id": KINDS[name]}
    return out


def _annotations(rr):
    infos = [rr.AnnotationInfo(id=i, label=name, color=tuple(int(c) for c in LABEL_COLOURS[i]))
             for name, i in vocab.LABELS.items()]
    return rr.AnnotationContext(infos)


def write_recording(data_dir, out, split=None, tree=None, camera_set=None, max_frames: int | None = None,
                    pred: str | None = None, spawn: bool = False) -> dict:
    """Write the selected frames (at most ``max_frames``) to the Rerun recording ``out``; returns counts."""
    import rerun as rr

    from orchardgen import dataset
    from orchardgen.trees import model

    ds = dataset.open(data_dir)
    frames = ds.where(split=split, tree=tree, camera_set=camera_set)
    if len(frames) == 0:
        raise InputError(f"{data_dir}: no frames match the selection")
    preds = None
    if pred is not None:
        from orchardgen.depth.predictions import PredictionSet

        preds = PredictionSet(data_dir, pred)
    out = Path(out)
    if out.suffix != ".rrd":
        raise InputError(f"--out: {out}: a Rerun recording file ends in .rrd")
    if not out.parent.is_dir():
        raise InputError(f"--out: {out.parent}: no such folder")
    tmp = out.with_name(f".{out.name}.partial~")
    rec = rr.new_recording(application_id="orchardgen", recording_id=f"{ds.manifest.get('name')}", make_default=False)
    n, trees, current = 0, {}, None
    try:
        rec.save(str(tmp))
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("world/camera", _annotations(rr), static=True)
        pred_maps = {}
        tasks = {(e["tree_id"], e["material"], e["camera_set"]): e["task_id"] for e in frames.entries}
        for f in frames:
            if max_frames is not None and n >= max_frames:
                break
            rec.set_time_sequence("frame", n)
            rec.log("frame_id", rr.TextLog(f["frame_id"]))
            if f["tree_id"] != current:
                current = f["tree_id"]
                if current not in trees:
                    trees[current] = capsules(model.load(ds.root / "trees" / f"{current}.json"))
                for name in KIND_NAMES:
                    c = trees[current].get(name)
                    if c is None:
                        rec.log(f"world/tree/{name}", rr.Clear(recursive=False))
                        continue
                    colour = tuple(int(x) for x in LABEL_COLOURS[c["class_id"]])
                    rec.log(f"world/tree/{name}", rr.Capsules3D(
                        translations=c["translations"], quaternions=c["quaternions"], lengths=c["lengths"],
                        radii=c["radii"], colors=[colour]))
            T = np.asarray(f["tree_to_world"], dtype=np.float64)
            rec.log("world/tree", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            P = np.asarray(f["cam2world"], dtype=np.float64)
            rec.log("world/camera", rr.Transform3D(translation=P[:3, 3], mat3x3=P[:3, :3]))
            rec.log("world/camera", rr.Pinhole(image_from_camera=np.asarray(f["K"], dtype=np.float64),
                                               resolution=[int(f["width"]), int(f["height"])],
                                               camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.3))
            rec.log("world/camera/rgb", rr.Image(f["rgb"]))
            rec.log("world/camera/depth", rr.DepthImage(f["depth"], meter=1.0))
            rec.log("world/camera/labels", rr.SegmentationImage(f["labels"]))
            if preds is not None:
                task = tasks[(f["tree_id"], f["material"], f["camera_set"])]
                if task not in pred_maps:  # one shard's predictions in memory at a time
                    pred_maps = {task: dict(preds.iter_task(task))}
                p = pred_maps[task].get(f["frame_id"])
                if p is not None:
                    rec.log(f"world/camera/pred/{pred}", rr.DepthImage(np.asarray(p, dtype=np.float32), meter=1.0))
            n += 1
        rec.flush(blocking=True)
        rec.disconnect()
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, out)
    except BaseException:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise
    spawned = False
    if spawn:
        viewer = shutil.which("rerun")
        if viewer is None:
            log.warning("--spawn: no Rerun viewer (the `rerun` command) on PATH; open the file where there is one")
        else:
            subprocess.Popen([viewer, str(out)], start_new_session=True, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
            spawned = True
    return {"frames": n, "trees": len(trees), "path": str(out), "spawned": spawned}

