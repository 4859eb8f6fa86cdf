"""The sensor post-pass: a sensor's depth for a dataset's frames, written as a metric prediction set.

``orchardgen predictions sensor DATA --sensor zed2i [--name NAME]`` reads the shards one at a time and writes
``DATA/predictions/<name>/`` through :class:`orchardgen.depth.predictions.Writer` (built beside any old set and
swapped in whole), so ``calibrate``, ``calibrate anchors``, ``predictions eval`` (``--against`` a model's set: both
on the frames they share) and the refiners take a sensor like any depth model. The perfect depth in the shards is untouched.

* Values are planar depth in metres at the frame's resolution; **NaN marks a hole** (no measurement), which
  the study scores at its floor and ``predictions eval`` reports as coverage (:mod:`orchardgen.depth.sensor_score`).
* **Stereo** measures the left view of each rectified stereo pair (:mod:`orchardgen.sensors.stereo`); right
  and centre views, mono frames and rigs that are not rectified pinhole pairs have no measurement (they are
  the set's ``missing`` frames, and the manifest's ``sensor.skipped`` says why, with an example frame).
* **Time of flight** measures every pinhole frame (:mod:`orchardgen.sensors.tof`).
* The manifest's ``sensor`` block records the sensor's type and every parameter, the seed, what was measured,
  the rigs' focal lengths, baselines and disparity ranges, and baselines that differ from the real camera's.
* **Previews**: the first :data:`PREVIEW_PER_SHARD` measured frames of each shard, :data:`PREVIEW_FRAMES` in all
  (as ``dataset preview`` picks its frames), as sheets of RGB |
  perfect depth | sensor depth (one colour scale, holes in magenta) | signed error, with an index.html, in the
  set's own ``preview/`` folder (``DATA/predictions/<name>/preview/index.html``: written in the staging folder
  and swapped in with the set, so they always show the set they sit in; each file written atomically); their
  frame ids are the manifest's ``sensor.previews``. ``dataset preview`` (``make dataset``) is not affected.
"""

from __future__ import annotations

import logging
from collections import Counter

import numpy as np

from orchardgen import ids
from orchardgen.depth.predictions import Writer
from orchardgen.errors import InputError
from orchardgen.sensors import presets, stereo, tof
from orchardgen.sensors.presets import Sensor, StereoSensor

log = logging.getLogger("orchardgen.sensors")

STEREO_COLUMNS = ("frame_id", "group_id", "view", "camera_model", "width", "height", "rgb", "K", "cam2world")
TOF_COLUMNS = ("frame_id", "camera_model", "depth_kind", "width", "height", "rgb", "depth", "K")
#: Frames previewed per shard and per run (see the module docstring); 0 = none.
PREVIEW_PER_SHARD = 2
PREVIEW_FRAMES = 6
PREVIEW_COLUMNS = ("frame_id", "rgb", "depth")


class _Stats:
    def __init__(self):
        self.frames = 0
        self.pixels = 0
        self.valid = 0
        self.skipped: Counter = Counter()
        self.example: dict[str, str] = {}
        self.rigs: Counter = Counter()
        self.tof: Counter = Counter()

    def skip(self, reason: str, frame_id: str, n: int = 1) -> None:
        self.skipped[reason] += n
        self.example.setdefault(reason, frame_id)

    def add(self, depth: np.ndarray) -> None:
        self.frames += 1
        self.pixels += depth.size
        self.valid += int(np.count_nonzero(np.isfinite(depth)))


def _groups(ds, entry, columns):
    """Consecutive rows of one shard sharing a group id (a group never crosses shards)."""
    current, members = None, []
    for f in ds.rows(entry, columns=list(columns)):
        if f["group_id"] != current and members:
            yield members
            members = []
        current = f["group_id"]
        members.append(f)
    if members:
        yield members


def _stereo_rows(ds, entry, sensor: StereoSensor, seed: int, st: _Stats):
    for members in _groups(ds, entry, STEREO_COLUMNS):
        pairs = stereo.pairs_of_group([str(m["view"]) for m in members])
        used = {i for p in pairs for i in p}
        for i, m in enumerate(members):
            if i not in used:
                st.skip("not in a stereo pair (centre or mono view)", m["frame_id"])
        for li, ri in pairs:
            left, right = members[li], members[ri]
            st.skip("right view of a stereo pair (depth is measured in the left camera)", right["frame_id"])
            if left.get("camera_model", "pinhole") != "pinhole" or right.get("camera_model", "pinhole") != "pinhole":
                st.skip("not a pinhole camera", left["frame_id"])
                continue
            rng = presets.frame_rng(seed, left["frame_id"], sensor.name)
            try:
                z, info = stereo.measure(left["rgb"], right["rgb"], left["K"], left["cam2world"], right["K"],
                                         right["cam2world"], sensor, rng)
            except ValueError as exc:
                st.skip(f"rig not rectified: {exc}", left["frame_id"])
                continue
            st.rigs[(round(info["focal_px"], 3), round(info["baseline_m"], 5), info["min_disparity"],
                     info["num_disparities"], tuple(info["matched_at"]), round(info["matched_focal_px"], 3))] += 1
            st.add(z)
            yield left["frame_id"], z


def _tof_rows(ds, entry, sensor, seed: int, st: _Stats):
    for f in ds.rows(entry, columns=list(TOF_COLUMNS)):
        if f.get("camera_model", "pinhole") != "pinhole" or f.get("depth_kind", "planar") != "planar":
            st.skip("not a pinhole camera with planar depth", f["frame_id"])
            continue
        z, info = tof.measure(f["depth"], f["rgb"], f["K"], sensor, presets.frame_rng(seed, f["frame_id"], sensor.name))
        for k in ("flying_pixels", "dropped_dark_or_grazing", "dropped_range"):
            st.tof[k] += info[k]
        st.add(z)
        yield f["frame_id"], z


def _noting(rows, seen: set, keep: list, n_keep: int):
    """The rows, their ids noted in ``seen``; the first ``n_keep`` also appended to ``keep`` (previews)."""
    for fid, z in rows:
        seen.add(fid)
        if len(keep) < n_keep:
            keep.append((fid, z))
        yield fid, z


def _write_previews(ds, out_dir, title: str, picks) -> list[str]:
    """Sensor sheets of the picked frames ((shard entry, frame id, sensor depth)) in ``out_dir``: each shard read
    once more, for the perfect depth and RGB of its picks."""
    from orchardgen.dataset.gallery import write_sensor_gallery

    by_task: dict[str, tuple[dict, dict]] = {}
    for entry, fid, z in picks:
        by_task.setdefault(entry["task_id"], (entry, {}))[1][fid] = z
    items = []
    for entry, want in by_task.values():
        for f in ds.rows(entry, columns=list(PREVIEW_COLUMNS), depth_kind="planar"):
            if f["frame_id"] in want:
                items.append({"frame_id": f["frame_id"], "rgb": f["rgb"], "depth": f["depth"],
                              "sensor": want.pop(f["frame_id"])})
                if not want:
                    break
    write_sensor_gallery(out_dir, title, items)
    return [it["frame_id"] for it in items]


def make_set(data_dir, sensor: Sensor, name: str, split=None, camera_sets=None, seed: int = 0,
             preview_frames: int = PREVIEW_FRAMES) -> dict:
    """Measure the selected shards' frames with ``sensor`` and write prediction set ``name`` (with previews of
    up to ``preview_frames`` frames); returns its manifest (``sensor`` holds what was done)."""
    from orchardgen import dataset

    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise InputError(f"--seed: must be an integer from 0 to 2**63-1, got {seed!r}")
    ids.check("set", name, "--name")
    ds = dataset.open(data_dir)
    entries = ds.select(split=split, camera_set=list(camera_sets) if camera_sets else None)
    if not entries:
        raise InputError(f"{data_dir}: no shards match (split {split!r}, camera sets {list(camera_sets or []) or 'all'})")
    st = _Stats()
    measured: set[str] = set()
    source = {"sensor": sensor.name, "type": sensor.kind, "command": "orchardgen predictions sensor"}
    picks = []  # (shard entry, frame id, sensor depth) of the frames previewed
    with Writer(data_dir, name, "metric", source) as writer:
        for k, e in enumerate(entries):
            rows = (_stereo_rows(ds, e, sensor, seed, st) if isinstance(sensor, StereoSensor)
                    else _tof_rows(ds, e, sensor, seed, st))
            keep: list = []
            n_keep = max(0, min(PREVIEW_PER_SHARD, preview_frames - len(picks)))
            n = writer.write_task(e["task_id"], _noting(rows, measured, keep, n_keep))
            picks += [(e, fid, z) for fid, z in keep]
            log.info(f"{name}: shard {k + 1}/{len(entries)} {e['task_id']}: {n} frames measured")
        if not st.frames:
            why = "; ".join(f"{r} ({c})" for r, c in st.skipped.most_common(3)) or "no frames"
            raise InputError(f"--sensor {sensor.name}: no frame of {data_dir} could be measured: {why}")
        missing = [fid for fid in ds.frame_ids() if fid not in measured]
        rec = _record(sensor, seed, st, split, camera_sets)
        rec["previews"] = _write_previews(ds, writer.tmp / "preview", f"{name}: {sensor.kind} sensor {sensor.name}",
                                          picks) if picks else []
        doc = writer.finish(missing, [], {"sensor": rec})
    _warn(doc["sensor"])
    if doc["sensor"]["previews"]:
        log.info(f"{name}: previews of {len(doc['sensor']['previews'])} frames in {writer.dir / 'preview' / 'index.html'}")
    return doc


def _record(sensor: Sensor, seed: int, st: _Stats, split, camera_sets) -> dict:
    rec = {"name": sensor.name, "type": sensor.kind, "params": presets.params(sensor), "seed": seed,
           "split": split, "camera_sets": list(camera_sets) if camera_sets else None,
           "depth": "planar z in metres at the frame's resolution; NaN = no measurement",
           "frames_measured": st.frames, "valid_fraction": st.valid / st.pixels if st.pixels else 0.0,
           "skipped": {r: {"frames": c, "example": st.example[r]} for r, c in st.skipped.items()}}
    if isinstance(sensor, StereoSensor):
        rec["measured"] = "the left view of each rectified stereo pair"
        rec["rigs"] = [{"focal_px": f, "baseline_m": b, "min_disparity": lo, "num_disparities": n,
                        "matched_at": list(at), "matched_focal_px": fm, "nearest_depth_m": fm * b / (lo + n),
                        "pairs": c}
                       for (f, b, lo, n, at, fm), c in sorted(st.rigs.items())]
        off = [r for r in rec["rigs"] if abs(r["baseline_m"] - sensor.baseline_m) > sensor.baseline_tolerance * sensor.baseline_m]
        rec["baseline_differs"] = {
            "sensor_baseline_m": sensor.baseline_m, "pairs": sum(r["pairs"] for r in off),
            "rig_baselines_m": sorted({r["baseline_m"] for r in off}),
            "note": "the rigs' own baselines are used: their depth noise is that of the rendered baseline"} if off else None
    else:
        rec["measured"] = "every pinhole frame"
        rec["counts"] = dict(st.tof)
    return rec


def _warn(rec: dict) -> None:
    diff = rec.get("baseline_differs")
    if diff:
        log.warning(f"{rec['name']}: {diff['pairs']} stereo pairs have a baseline of"
                    f" {', '.join(f'{b:g}' for b in diff['rig_baselines_m'])} m, not the sensor's"
                    f" {diff['sensor_baseline_m']:g} m; measured with the rigs' own baseline")
    for reason, v in rec["skipped"].items():
        if reason.startswith("rig not rectified") or reason.startswith("not a pinhole"):
            log.warning(f"{rec['name']}: {v['frames']} frames not measured: {reason} (e.g. {v['example']})")
