"""The render worker: ``python -m orchardgen.render.worker JOB.json``.

Runs in a fresh process (never forked after ``import bpy``); with ``--serve`` one process renders several
jobs in sequence (:func:`serve`), each from Blender's factory settings. Builds the job's scene once, then
for each frame sets the camera (and box), renders one Cycles image to a 32-bit multilayer EXR with the Z and
object-index passes (no compositor; uncompressed: a temp file), reads it back with OpenEXR and writes the
frame files. A ``gt_only`` job shades every surface with one unlit override material (:func:`gt_material`):
depth and labels are a full render's, bit for bit, at a fraction of the cost. K and the
pose are read back from the bpy camera, not copied from the job. Frames of a scene with the tree also get
its pruning ground truth (part ids, cylinder ids, radii and the parts table, :mod:`orchardgen.trees.parts`:
derived from the same depth sample by back-projection onto the cylinder model; :func:`part_index`,
:func:`frame_truth`).

The job is a :class:`orchardgen.scene.objects.RenderJob`; the process protocol (argv, the ``PROGRESS``,
``TIMING`` and ``SCENE`` stdout lines, the input-error marker) is :mod:`orchardgen.scene.protocol`. The
geometry of the scene objects (:func:`object_parts`, one function per object type, and
:func:`scene_parts`) is numpy only, so it runs and is tested without bpy; each tree file is loaded and
meshed once per scene build. With ``resume`` set in the job, frames already complete in the output
directory are not rendered again: a frame is complete when its JSON (written last) exists and records
what this job would write for it (:func:`reusable`); any other frame there is rendered anew.
"""

from __future__ import annotations

import functools
import json
import os
import queue
import shutil
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from orchardgen import camera, frames
from orchardgen.errors import InputError
from orchardgen.scene import geometry, protocol
from orchardgen.scene.objects import (BoxObject, CylindersObject, PlaneObject, RenderJob, RenderSettings, SceneObject,
                                      SphereObject, TreeObject, plain)
from orchardgen.trees import mesh as meshing
from orchardgen.trees import model
from orchardgen.trees import parts as pruning
from orchardgen.vocab import EXIT_INPUT

NO_HIT = 1e9  # Cycles writes 1e10 where a ray hits nothing


def linear_to_srgb8(rgb: np.ndarray) -> np.ndarray:
    """Scene-linear RGB → 8-bit sRGB, as Blender's 'Standard' view transform does."""
    c = np.clip(rgb, 0.0, 1.0)
    s = np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1.0 / 2.4) - 0.055)
    return np.floor(s * 255.0 + 0.5).astype(np.uint8)


@dataclass
class Part:
    """One Blender object to make: world-space triangles, its label id and material, smooth shading or not."""

    name: str
    class_id: int
    material: str
    vertices: np.ndarray
    faces: np.ndarray
    smooth: bool


@functools.singledispatch
def object_parts(obj, segments: int) -> list[tuple[str, int, np.ndarray, np.ndarray]]:
    """A scene object's meshes in its own coordinates: ``[(blender_name, class_id, V, F), ...]``."""
    raise TypeError(f"scene object {getattr(obj, 'name', obj)!r}: no geometry for objects of type"
                    f" {type(obj).__name__}")


@object_parts.register
def _tree(obj: TreeObject, segments: int):
    meshes = meshing.tree_meshes(model.load(obj.tree), segments)  # once per tree and scene build

    def merged(ms):
        V, F, off = [], [], 0
        for m in ms:
            V.append(m.vertices)
            F.append(m.faces + off)
            off += len(m.vertices)
        return np.concatenate(V), np.concatenate(F)

    if obj.split_kinds:
        return [(f"{obj.name}_{k}", c, *merged([meshes[k]])) for k, c in zip(obj.kinds, obj.class_ids) if k in meshes]
    ms = [m for k, m in meshes.items() if k in obj.kinds]
    return [(obj.name, obj.class_ids[0], *merged(ms))] if ms else []


@object_parts.register
def _plane(obj: PlaneObject, segments: int):
    return [(obj.name, obj.class_id, *geometry.plane(obj.size))]


@object_parts.register
def _cylinders(obj: CylindersObject, segments: int):
    r = np.array(obj.radius)
    m = meshing.frusta(np.array(obj.start), np.array(obj.end), r, r, segments)
    return [(obj.name, obj.class_id, m.vertices, m.faces)]


@object_parts.register
def _sphere(obj: SphereObject, segments: int):
    return [(obj.name, obj.class_id, *geometry.sphere(obj.center, obj.radius, obj.rings, obj.segments))]


@object_parts.register
def _box(obj: BoxObject, segments: int):
    return [(obj.name, obj.class_id, *geometry.box(obj.size))]


SMOOTH = (TreeObject, CylindersObject)  # shaded smooth: cylinder surfaces


def scene_parts(objects: tuple[SceneObject, ...], segments: int) -> list[Part]:
    """Every Blender object of a scene's objects, in order, in world coordinates (numpy only)."""
    out = []
    for obj in objects:
        for name, class_id, V, F in object_parts(obj, segments):
            if obj.to_world is not None:
                V = geometry.transform(V, np.asarray(obj.to_world))
            out.append(Part(name, int(class_id), obj.material, V, F, isinstance(obj, SMOOTH)))
    return out


def _bpy_object(bpy, name: str, V: np.ndarray, F: np.ndarray, smooth: bool):
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(V))
    me.vertices.foreach_set("co", V.astype(np.float32).ravel())
    me.loops.add(F.size)
    me.loops.foreach_set("vertex_index", F.astype(np.int32).ravel())
    me.polygons.add(len(F))
    me.polygons.foreach_set("loop_start", np.arange(0, F.size, 3, dtype=np.int32))
    if smooth:
        me.polygons.foreach_set("use_smooth", np.ones(len(F), dtype=bool))
    me.update(calc_edges=True)
    me.validate(verbose=False)
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def _matrix(m) -> "object":
    from mathutils import Matrix

    return Matrix([list(map(float, row)) for row in m])


def configure(bpy, scene, s: RenderSettings) -> None:
    from orchardgen.render import compat

    scene.render.engine = "CYCLES"
    cyc = scene.cycles
    cyc.samples = int(s.samples)
    cyc.use_adaptive_sampling = False
    cyc.use_denoising = s.denoise == "oidn"
    if cyc.use_denoising:
        cyc.denoiser = "OPENIMAGEDENOISE"
    cyc.seed = int(s.cycles_seed)
    cyc.use_animated_seed = False
    cyc.max_bounces = int(s.max_bounces)
    for attr in ("diffuse_bounces", "glossy_bounces", "transmission_bounces", "volume_bounces",
                 "transparent_max_bounces"):
        setattr(cyc, attr, min(getattr(cyc, attr), int(s.max_bounces)))
    scene.render.threads_mode = "FIXED"
    scene.render.threads = int(s.threads)
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = 1.0
    scene.render.pixel_aspect_y = 1.0
    scene.render.film_transparent = False
    scene.render.use_persistent_data = True
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    scene.render.use_compositing = False  # the passes go straight to the EXR
    scene.render.use_sequencer = False
    vl = scene.view_layers[0]
    vl.use_pass_z = True
    vl.use_pass_object_index = True
    compat.set_multilayer_exr(scene.render.image_settings, compress=False)  # a temp file, read back at once


#: What a ``gt_only`` frame's RGB is (recorded as ``render.gt_rgb``): every surface shaded by one unlit
#: emission ramp on the facing ratio (no bark, no light sampling). Not ground truth: a resumed task may keep
#: GT-only frames rendered before with the scene's materials (their depth and labels are the same).
GT_RGB = "facing-ramp/1"
#: Set to ``scene`` to render GT-only frames with the scene's own materials, as before the override
#: (bench/render_speed.py measures the override's gain this way).
GT_SHADING_ENV = "ORCHARDGEN_GT_SHADING"


def gt_material(bpy):
    """The view layer's override material of a ``gt_only`` job: an emission shader, bright where a surface
    faces the camera, dark at grazing angles. Depth and object ids are those of the first hit, which no
    material of the scene changes (no transparency or displacement), so they are bit-identical to a full
    render's; the shading costs one node evaluation per pixel and no shadow rays."""
    from orchardgen.render import compat

    mat = compat.new_material("orchardgen_gt")
    nt = mat.node_tree
    nt.nodes.clear()
    weight = nt.nodes.new("ShaderNodeLayerWeight")
    ramp = nt.nodes.new("ShaderNodeMath")
    ramp.operation = "MULTIPLY_ADD"  # 0.8 - 0.7 * facing: 0.8 head-on, 0.1 at grazing angles
    ramp.inputs[1].default_value = -0.7
    ramp.inputs[2].default_value = 0.8
    emit = nt.nodes.new("ShaderNodeEmission")
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(weight.outputs["Facing"], ramp.inputs[0])
    nt.links.new(ramp.outputs["Value"], emit.inputs["Strength"])
    nt.links.new(emit.outputs["Emission"], out.inputs["Surface"])
    mat.cycles.emission_sampling = "NONE"  # not a light: no light tree over every triangle of the scene
    return mat


def build_scene(bpy, job: RenderJob):
    """The scene of a job; returns (scene, camera, box anchor or None, device info)."""
    from orchardgen.render import compat, devices
    from orchardgen.render.materials import scene_materials

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    configure(bpy, scene, job.settings)
    device_info = devices.configure(bpy, scene, job.settings.device)
    light = job.lighting
    world = bpy.data.worlds.new("world")
    scene.world = world
    compat.set_world_color(world, list(light.world_color), light.world_strength)
    if light.sun is not None:
        sun = light.sun
        ld = bpy.data.lights.new("sun", type="SUN")
        ld.energy = sun.strength
        ld.color = sun.color
        ld.angle = np.radians(sun.angle_deg)
        ob = bpy.data.objects.new("sun", ld)
        scene.collection.objects.link(ob)
        z = np.asarray(sun.direction_to_sun, dtype=np.float64)  # a sun lamp shines along its local -z
        x = np.cross([0.0, 0.0, 1.0], z) if abs(z[2]) < 0.999 else np.array([1.0, 0.0, 0.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2] = x, y, z
        ob.matrix_world = _matrix(m)
    mats = scene_materials(plain(job.bark))
    for part in scene_parts(job.objects, int(job.settings.segments)):
        ob = _bpy_object(bpy, part.name, part.vertices, part.faces, smooth=part.smooth)
        ob.pass_index = part.class_id
        ob.data.materials.append(mats[part.material])
    box = None
    if job.box is not None:
        V, F = geometry.box(job.box.size)
        box = _bpy_object(bpy, "box_anchor", V, F, smooth=False)
        box.pass_index = int(job.box.class_id)
        box.data.materials.append(mats[job.box.material])
    if job.settings.gt_only and os.environ.get(GT_SHADING_ENV) != "scene":
        scene.view_layers[0].material_override = gt_material(bpy)
    cam_data = bpy.data.cameras.new("camera")
    cam_data.type = "PERSP"
    cam_data.clip_start = 0.02
    cam_data.clip_end = 1000.0
    cam = bpy.data.objects.new("camera", cam_data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    return scene, cam, box, device_info


def set_camera(scene, cam, lens: camera.Lens, cam2world_cv, fish=None) -> None:
    """Set the camera to a frame's lens (``fish``: its orchardgen.fisheye.FisheyeLens) and OpenCV pose."""
    from orchardgen.fisheye import CYCLES_TYPES

    d = cam.data
    if fish is None:
        d.type = "PERSP"
    else:
        d.type = "PANO"
        d.panorama_type = CYCLES_TYPES[fish.model]
        d.fisheye_fov = fish.fov
        d.fisheye_lens = fish.lens_mm
        for i, k in enumerate(fish.k):
            setattr(d, f"fisheye_polynomial_k{i}", k)
        lens = replace(lens, sensor_width_mm=fish.sensor_width_mm, sensor_height_mm=fish.sensor_height_mm,
                       sensor_fit=fish.sensor_fit, shift_x=0.0, shift_y=0.0)
    d.lens = lens.lens_mm
    d.sensor_width = lens.sensor_width_mm
    d.sensor_height = lens.sensor_height_mm
    d.sensor_fit = lens.sensor_fit
    d.shift_x = lens.shift_x
    d.shift_y = lens.shift_y
    scene.render.resolution_x = int(lens.width)
    scene.render.resolution_y = int(lens.height)
    cam.matrix_world = _matrix(np.asarray(cam2world_cv) @ camera.FLIP)


def camera_from_bpy(scene, cam) -> tuple[np.ndarray, np.ndarray, camera.Lens]:
    """K and OpenCV cam2world derived from what Blender will render with."""
    d, r = cam.data, scene.render
    lens = camera.Lens(lens_mm=d.lens, sensor_width_mm=d.sensor_width, sensor_height_mm=d.sensor_height,
                       sensor_fit=d.sensor_fit, width=r.resolution_x * r.resolution_percentage // 100,
                       height=r.resolution_y * r.resolution_percentage // 100, shift_x=d.shift_x, shift_y=d.shift_y,
                       pixel_aspect=r.pixel_aspect_y / r.pixel_aspect_x)
    mw = np.array([list(row) for row in cam.matrix_world], dtype=np.float64)
    if d.type == "PANO":
        from orchardgen import fisheye

        model = {v: k for k, v in fisheye.CYCLES_TYPES.items()}[d.panorama_type]
        fish = fisheye.FisheyeLens(model, lens.width, lens.height, d.fisheye_fov, lens_mm=d.fisheye_lens,
                                   sensor_width_mm=d.sensor_width, sensor_height_mm=d.sensor_height,
                                   sensor_fit=d.sensor_fit,
                                   k=tuple(getattr(d, f"fisheye_polynomial_k{i}") for i in range(5)))
        return fisheye.linear_K(fish), mw @ camera.FLIP, fish
    return camera.intrinsics(lens), mw @ camera.FLIP, lens


def read_exr(path, names: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as f:
        ch = {}
        for part in f.parts:
            for k, v in part.channels.items():
                ch[k] = v.pixels
    rgb = linear_to_srgb8(np.stack([ch[names["R"]], ch[names["G"]], ch[names["B"]]], axis=2))
    z = np.asarray(ch[names["Z"]], dtype=np.float32)
    depth = np.where(z < NO_HIT, z, 0.0).astype(np.float32)
    labels = np.rint(np.asarray(ch[names["index"]])).astype(np.uint8)
    return rgb, depth, labels


#: Label ids of the tree's kinds: the tree object with these (one Blender object per kind) is the one whose
#: pruning ground truth each frame gets.
_TREE_CLASSES = frozenset(model.KINDS.values())
#: Set to 0 to leave the pruning ground truth out (bench/render_speed.py measures its cost this way).
PART_GT_ENV = "ORCHARDGEN_PART_GT"


def part_index(job: RenderJob) -> tuple[pruning.PartIndex, TreeObject] | None:
    """The pruning ground truth's index (parts, cut points, cylinder grid) of the job's tree: the first tree
    object whose kinds carry the trunk/branch/spur label ids; None when there is none (numpy only)."""
    if os.environ.get(PART_GT_ENV, "1") == "0":
        return None
    for obj in job.objects:
        if isinstance(obj, TreeObject) and obj.kinds and set(obj.class_ids) <= _TREE_CLASSES:
            return pruning.PartIndex(model.load(obj.tree), dict(zip(obj.kinds, obj.class_ids))), obj
    return None


def frame_truth(found, depth, labels, K, cam2world, lens) -> pruning.FrameTruth:
    """One frame's part ids, cylinder ids, radii and parts table (``lens``: as :func:`camera_from_bpy` gives)."""
    from orchardgen import fisheye

    index, obj = found
    t2w = np.eye(4) if obj.to_world is None else np.asarray(obj.to_world)
    fish = lens if isinstance(lens, fisheye.FisheyeLens) else None
    return pruning.frame_truth(index, depth, labels, K, cam2world, t2w, fish)


_SETTINGS_THAT_SHAPE_PIXELS = ("samples", "denoise", "max_bounces", "cycles_seed", "segments", "gt_only",
                               "seed_per_frame", "frame_seed")  # the last two: recorded only when set
#: What a setting recorded only when set means when a frame's JSON leaves it out.
_UNRECORDED = {"seed_per_frame": False}


def _as_json(x):
    return json.loads(json.dumps(plain(x)))


def reusable(out, fr, job: RenderJob) -> bool:
    """True when the frame ``fr`` of ``job`` is already complete in ``out`` from an earlier run of the same
    job: its files exist and its JSON records the frame's metadata (``fr.meta``, which for a dataset task
    holds the task's config hash, and the material), pose, box pose, scene recipe, lighting and the render
    settings that shape its pixels. Numpy only."""
    p = frames.paths(out, fr.frame_id)
    if not all(q.is_file() for q in p.values()):
        return False
    try:
        meta = json.loads(p["meta"].read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(meta, dict):
        return False
    if any(meta.get(k) != v for k, v in _as_json(fr.meta).items()):
        return False
    if (meta.get("recipe") != _as_json(job.recipe) or meta.get("lighting") != _as_json(job.lighting)
            or meta.get("box_to_world") != _as_json(fr.box_to_world)):
        return False
    render, settings = meta.get("render"), job.settings.recorded(fr.frame_id)
    if not isinstance(render, dict) or any(render.get(k, _UNRECORDED.get(k)) != settings.get(k, _UNRECORDED.get(k))
                                           for k in _SETTINGS_THAT_SHAPE_PIXELS):
        return False
    try:
        pose = np.asarray(meta.get("cam2world"), dtype=np.float64)
        want = np.asarray(fr.cam2world, dtype=np.float64)
        return pose.shape == (4, 4) and bool(np.allclose(pose, want, rtol=0, atol=1e-4))
    except (TypeError, ValueError):
        return False


_JOBS_IN_PROCESS = [0]  # jobs this process has started (``--serve`` renders several)


def _emit(line: str) -> None:
    """One protocol line in one write (Blender may print from its own threads meanwhile)."""
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


class _FrameWriter:
    """Finishes rendered frames in one background thread, in order, while the next frame renders: reads
    its EXR, derives the pruning ground truth, writes the frame files (JSON last) and prints its lines.
    Never touches bpy. At most ``depth`` frames wait; the first error is raised in the rendering thread at
    the next :meth:`submit` or at :meth:`close`, and no later frame is written."""

    def __init__(self, depth: int = 1):
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._loop, name="orchardgen-frame-writer", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while (fn := self._q.get()) is not None:
            if self._error is None:
                try:
                    fn()
                except BaseException as exc:  # handed to the rendering thread
                    self._error = exc

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error

    def submit(self, fn) -> None:
        self._raise()
        self._q.put(fn)

    def stop(self) -> None:
        """Wait for the frames handed over (also when the rendering thread is raising)."""
        if self._thread.is_alive():
            self._q.put(None)
            self._thread.join()

    def close(self) -> None:
        self.stop()
        self._raise()


def run(job: RenderJob) -> None:
    t_start = time.perf_counter()
    _JOBS_IN_PROCESS[0] += 1
    import bpy

    from orchardgen.render import compat

    t_import = time.perf_counter() - t_start
    t0 = time.perf_counter()
    scene, cam, box, device_info = build_scene(bpy, job)
    t_build = time.perf_counter() - t0
    # built by the writer before the first frame that renders; ``last``: when the last frame was done
    state = {"index": False, "parts_index_s": 0.0, "last": time.perf_counter()}
    names = compat.exr_channel_names()
    out = Path(job.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".render-", dir=out))
    total = len(job.frames)
    lighting = plain(job.lighting)
    versions = {"orchardgen": job.orchardgen_version, "bpy": bpy.app.version_string}
    gt_rgb = job.settings.gt_only and os.environ.get(GT_SHADING_ENV) != "scene"

    def reused(i, fr):
        state["last"] = time.perf_counter()
        _emit(protocol.format_progress(i + 1, total, fr.frame_id, 0.0))

    def finish(i, fr, exr, K, cam2world, lens, t_render):
        t0 = time.perf_counter()
        rgb, depth, labels = read_exr(exr, names)
        exr.unlink()
        t_read = time.perf_counter() - t0
        t0 = time.perf_counter()
        if state["index"] is False:
            state["index"] = part_index(job)
            state["parts_index_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
        found = state["index"]
        truth = None if found is None else frame_truth(found, depth, labels, K, cam2world, lens)
        t_parts = time.perf_counter() - t0
        t0 = time.perf_counter()
        meta = dict(fr.meta)
        meta.update({
            "K": K.tolist(),
            "cam2world": cam2world.tolist(),
            "box_to_world": plain(fr.box_to_world),
            "camera_params": lens.to_dict(),
            "conventions": job.conventions,
            "render": {**job.settings.recorded(fr.frame_id), "device": device_info["device"],
                       "device_info": device_info},
            "lighting": lighting,
            "recipe": job.recipe,
            "versions": versions,
        })
        if gt_rgb:
            meta["render"]["gt_rgb"] = GT_RGB
        instances = None
        if truth is not None:
            meta["parts"] = truth.parts
            instances = truth.pixel_maps()
        timings = {"render_s": t_render, "exr_read_s": t_read, "parts_s": t_parts}
        meta["timings"] = timings
        frames.write(out, fr.frame_id, rgb, depth, labels, meta, instances=instances)
        now = time.perf_counter()
        timings["encode_s"] = now - t0
        timings["frame_s"] = now - state["last"]  # what the frame adds to the job's wall time (overlapped)
        state["last"] = now
        _emit(protocol.format_progress(i + 1, total, fr.frame_id, timings["frame_s"]))
        _emit(protocol.format_timing({"frame_id": fr.frame_id, **timings}))

    writer = _FrameWriter()
    try:
        for i, fr in enumerate(job.frames):
            if job.resume and reusable(out, fr, job):
                # Complete from an earlier, interrupted run of this job (the JSON is written last).
                writer.submit(functools.partial(reused, i, fr))
                continue
            frames.paths(out, fr.frame_id)["meta"].unlink(missing_ok=True)  # a frame of another job: redone
            set_camera(scene, cam, fr.lens, fr.cam2world, fr.fisheye)
            scene.cycles.seed = job.settings.frame_seed(fr.frame_id)  # cycles_seed unless seed_per_frame
            if box is not None:
                present = fr.box_to_world is not None
                box.hide_render = not present
                if present:
                    box.matrix_world = _matrix(fr.box_to_world)
            bpy.context.view_layer.update()
            K, cam2world, lens = camera_from_bpy(scene, cam)
            exr = tmp / f"{i:05d}.exr"
            scene.render.filepath = str(exr)
            t0 = time.perf_counter()
            bpy.ops.render.render(write_still=True)
            t_render = time.perf_counter() - t0
            writer.submit(functools.partial(finish, i, fr, exr, K, cam2world, lens, t_render))
        writer.close()
    finally:
        writer.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    _emit(protocol.format_scene({"import_bpy_s": t_import, "build_s": t_build,
                                 "parts_index_s": state["parts_index_s"], "total_s": time.perf_counter() - t_start,
                                 "job_in_process": _JOBS_IN_PROCESS[0]}))


def serve(lines) -> int:
    """``--serve``: render the job file named on each line of ``lines`` (stdin) in turn, in this one process,
    and answer each with a ``JOB-DONE`` line (:mod:`orchardgen.scene.protocol`). Every job starts from
    Blender's factory settings (:func:`build_scene`), so it renders what a fresh process would; a job that
    fails is reported and the next one is read."""
    import traceback

    from orchardgen.render import devices

    for line in lines:
        path = line.strip()
        if not path:
            continue
        try:
            job = RenderJob.from_json(Path(path).read_text(), where=path)
            run(job)
        except (InputError, devices.DeviceMissing) as exc:
            print(protocol.format_job_done(path, "input-error", str(exc)), flush=True)
        except Exception as exc:  # reported to the parent; the process stays for the next job
            traceback.print_exc(file=sys.stderr)
            sys.stderr.flush()
            print(protocol.format_job_done(path, "failed", f"{type(exc).__name__}: {exc}"), flush=True)
        else:
            print(protocol.format_job_done(path, "ok"), flush=True)
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # SIGTERM (SLURM's warning before a kill, scancel --signal=TERM) reaches every process of a job: the parent
    # takes it and ends this worker after the frame it renders (orchardgen.scene.run), so the worker ignores it.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    args = protocol.parse_argv(argv)
    if args is None:
        print(protocol.USAGE, file=sys.stderr)
        return EXIT_INPUT
    from orchardgen.render import devices

    if args[0] == "list-devices":
        return devices.list_devices_main()
    if args[0] == "serve":
        return serve(sys.stdin)
    try:
        job = RenderJob.from_json(Path(args[1]).read_text(), where=args[1])
    except InputError as exc:
        print(protocol.format_input_error(str(exc)), file=sys.stderr, flush=True)
        return EXIT_INPUT
    try:
        run(job)
    except devices.DeviceMissing as exc:
        print(protocol.format_input_error(str(exc)), file=sys.stderr, flush=True)
        return EXIT_INPUT
    return 0


if __name__ == "__main__":
    sys.exit(main())
