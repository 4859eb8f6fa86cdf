"""Render jobs: everything one Blender process needs to build one scene (tree × camera set) and render
all of its cameras, as a :class:`orchardgen.scene.objects.RenderJob`. Built here, in the core, so that every
choice (seeds, lighting, placement, cameras, the box) is made and recorded before Blender starts.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from orchardgen import __version__, camera, ids
from orchardgen.errors import InputError
from orchardgen.frames import CONVENTIONS
from orchardgen.scene.objects import (JOB_VERSION, Bark, BoxAnchor, CylindersObject, FrameSpec, Lighting,
                                     PlaneObject, RenderJob, RenderSettings, SceneObject, Sun, TreeObject)
from orchardgen.scene.recipe import BARK_MATERIALS, CameraSet, SceneRecipe
from orchardgen.vocab import LABELS
from orchardgen.scene.shots import CameraLenses, camera_lenses, expand, name_key
from orchardgen.trees import model

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".exr")


def cpu_threads() -> int:
    """Threads for Cycles: SLURM_CPUS_PER_TASK when set, else this process's CPU affinity."""
    v = ids.natural(os.environ.get("SLURM_CPUS_PER_TASK", "").strip())
    if v is not None and v > 0:
        return v
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def find_textures(texture_dir) -> dict:
    """A user's bark texture folder: one colour image and one normal map, picked by name."""
    d = Path(texture_dir)
    if not d.is_dir():
        raise InputError(f"--texture-dir: {texture_dir}: no such directory")
    images = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)

    def pick(words, what):
        hits = [p for p in images if any(w in p.stem.lower() for w in words)]
        if not hits:
            raise InputError(f"--texture-dir: {texture_dir}: no {what} image (a name containing"
                             f" {' or '.join(repr(w) for w in words)})")
        return str(hits[0].resolve())

    normal = pick(("normal", "nrm", "nor"), "normal-map")
    colour = pick(("color", "colour", "diff", "albedo", "base"), "colour")
    return {"color": colour, "normal": normal}


def _rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    m = np.eye(4)
    m[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return m


def _rot_x(deg: float) -> np.ndarray:
    a = np.radians(deg)
    m = np.eye(4)
    m[1:3, 1:3] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return m


def _translate(p) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = p
    return m


def lean(recipe: SceneRecipe) -> np.ndarray:
    """The tree's lean as a 4×4 rotation about the row axis (x): ``tilt_deg`` towards +y (the trellis), or
    towards -y (the cameras) with ``toward_camera``; the top of a vertical trunk moves that way."""
    t = recipe.tree
    return _rot_x(t.tilt_deg if t.toward_camera else -t.tilt_deg)


def tree_to_world(recipe: SceneRecipe, tree, position=None, yaw_deg=None) -> np.ndarray:
    """Tree-local → world: (with anchor ``centre``, shift the tree along the row so the middle of its
    extent is at its origin), lean (:func:`lean`), turn ``yaw_deg``, then place."""
    t = recipe.tree
    shift = np.zeros(3)
    if t.anchor == "centre":
        xs = np.concatenate([tree.start[:, 0], tree.end[:, 0]])
        shift[0] = -(xs.min() + xs.max()) / 2.0
    pos = t.position if position is None else position
    yaw = t.yaw_deg if yaw_deg is None else yaw_deg
    return _translate(pos) @ _rot_z(yaw) @ lean(recipe) @ _translate(shift)


def lighting(recipe: SceneRecipe, rng: np.random.Generator) -> Lighting:
    """World colour/strength and an optional sun, with the recipe's seeded variation."""
    var = recipe.lighting.variation
    preset = recipe.lighting.preset

    def jitter(x, scale=1.0):
        return float(x * (1.0 + var * scale * rng.uniform(-1.0, 1.0)))

    def sun(elev_range, strength, colour):
        el = np.radians(rng.uniform(*elev_range))
        az = np.radians(rng.uniform(0.0, 360.0))
        towards_sun = [float(np.cos(el) * np.cos(az)), float(np.cos(el) * np.sin(az)), float(np.sin(el))]
        return Sun(direction_to_sun=towards_sun, strength=jitter(strength), color=colour, angle_deg=1.0)

    if preset == "overcast":
        col = [float(np.clip(c * (1.0 + 0.3 * var * rng.uniform(-1, 1)), 0, 1)) for c in (0.7, 0.75, 0.82)]
        return Lighting(preset=preset, world_color=col, world_strength=jitter(0.5), sun=None)
    if preset == "sun":
        return Lighting(preset=preset, world_color=[0.55, 0.65, 0.85], world_strength=jitter(0.35),
                        sun=sun((25.0, 65.0), 3.0, [1.0, 0.97, 0.9]))
    return Lighting(preset=preset, world_color=[0.35, 0.4, 0.55], world_strength=jitter(0.08),
                    sun=sun((3.0, 12.0), 0.6, [1.0, 0.75, 0.5]))


def _trellis(recipe: SceneRecipe) -> list[CylindersObject]:
    tr = recipe.trellis
    if not tr.enabled:
        return []
    half = tr.length / 2.0
    n = int(np.floor(half / tr.post_spacing + 0.5))
    xs = (np.arange(-n, n) + 0.5) * tr.post_spacing  # posts between trees, never through the trunk
    xs = xs[np.abs(xs) <= half]
    zs = [tr.wire_lowest + j * tr.wire_spacing for j in range(tr.wire_count)]
    zs = [z for z in zs if z <= tr.post_height]
    # Along a post: vertical, or (tilt_with_tree) leaning with the tree about the row axis, from its foot.
    up = lean(recipe)[:3, 2] if tr.tilt_with_tree else np.array([0.0, 0.0, 1.0])

    def at(x, along):
        return [float(x), float(tr.post_y + along * up[1]), float(along * up[2])]

    out = []
    if len(xs):
        out.append(CylindersObject(name="posts", class_id=LABELS["trellis"], material="post",
                                   start=[at(x, 0.0) for x in xs], end=[at(x, tr.post_height) for x in xs],
                                   radius=[tr.post_diameter / 2.0] * len(xs)))
    if zs:
        out.append(CylindersObject(name="wires", class_id=LABELS["trellis"], material="wire",
                                   start=[at(-half, z) for z in zs], end=[at(half, z) for z in zs],
                                   radius=[tr.wire_diameter / 2.0] * len(zs)))
    return out


def box_to_world(recipe: SceneRecipe, K: np.ndarray, cam2world: np.ndarray, width: int, height: int) -> np.ndarray:
    """The box anchor's pose: face towards the camera at ``distance``, face centre at ``frame_position``
    (fractions of the image), box axes along the camera's (x right, y down, z forward)."""
    b = recipe.box
    u = b.frame_position[0] * (width - 1)
    v = b.frame_position[1] * (height - 1)
    z_face = b.distance
    x = (u - K[0, 2]) / K[0, 0] * z_face
    y = (v - K[1, 2]) / K[1, 1] * z_face
    return cam2world @ _translate([x, y, z_face + b.size[2] / 2.0])


def fisheye_box_to_world(recipe: SceneRecipe, lens, cam2world: np.ndarray) -> np.ndarray:
    """The box anchor for a fisheye frame: its face ``distance`` metres along the ray through
    ``frame_position``, facing the camera."""
    from orchardgen import fisheye

    b = recipe.box
    px = np.array([[b.frame_position[0] * (lens.width - 1), b.frame_position[1] * (lens.height - 1)]])
    rays, ok = fisheye.unproject(lens, px)
    if not ok[0]:
        raise InputError(f"box.frame_position: {list(b.frame_position)} lies outside the fisheye's field of view")
    m = np.eye(4)
    m[:3, :3] = fisheye.look_along(rays[0])
    m[:3, 3] = rays[0] * (b.distance + b.size[2] / 2.0)
    return cam2world @ m


def lenses_of(recipe: SceneRecipe, cs: CameraSet) -> CameraLenses:
    """A camera set's lenses (:func:`orchardgen.scene.shots.camera_lenses`: checked), bad ones a one-line
    :class:`InputError` naming the recipe file and the camera set."""
    try:
        return camera_lenses(cs)
    except InputError as exc:
        raise InputError(f"{recipe.path}: {exc}") from None


def cameras(recipe: SceneRecipe, cs: CameraSet, seed: int, lenses: CameraLenses | None = None) -> list[tuple]:
    """The views of a camera set (:func:`orchardgen.scene.shots.expand`, every pose and lens checked), each
    with the box anchor's pose in it (None: no box). A bad pose or lens, or a box pose that is not a finite
    rigid transform, is a one-line :class:`InputError` naming the recipe file and the camera set: it is
    refused before anything renders."""
    try:
        return _cameras(recipe, cs, seed, lenses if lenses is not None else camera_lenses(cs))
    except InputError as exc:
        raise InputError(f"{recipe.path}: {exc}") from None


def _cameras(recipe: SceneRecipe, cs: CameraSet, seed: int, lenses: CameraLenses) -> list[tuple]:
    out = []
    for v in expand(cs, seed, lenses):
        if not v.box:
            box = None
        elif v.fisheye is None:
            box = box_to_world(recipe, camera.intrinsics(v.lens), v.cam2world, v.lens.width, v.lens.height)
        else:
            box = fisheye_box_to_world(recipe, v.fisheye, v.cam2world)
        if box is not None and not camera.is_rigid(box, tol=1e-6):
            raise InputError(f"camera_sets.{cs.name}: shot {v.shot} view {v.view}: the box anchor's pose is not"
                             " a finite rigid transform")
        out.append((v, box))
    return out


def build(recipe: SceneRecipe, tree, tree_path, cs: CameraSet, *, out_dir, seed: int, samples: int,
          gt_only: bool = False, material: str | None = None, texture_dir=None, denoise: str | None = None,
          threads: int | None = None, extra_objects: list[SceneObject] | None = None,
          device: str | None = None) -> RenderJob:
    """The job for one (tree, camera set) scene."""
    material = material or recipe.tree.material
    if material not in BARK_MATERIALS and texture_dir is None:
        raise InputError(f"--material: must be one of {', '.join(BARK_MATERIALS)}, got {material!r}")
    textures = find_textures(texture_dir) if texture_dir is not None else None
    if textures is not None:
        material = Path(texture_dir).name.replace(" ", "_") or "texture"
    prefix = f"{tree.tree_id}.{material}"
    scene_rng = np.random.default_rng(np.random.SeedSequence(
        seed, spawn_key=(name_key("scene"), name_key(tree.tree_id), name_key(material), name_key(cs.name))))
    light = lighting(recipe, scene_rng)
    t2w = tree_to_world(recipe, tree)

    objects: list[SceneObject] = []
    wanted = recipe.tree.kinds  # [tree] kinds: trunk only for the paper's TRUNK datasets (neighbours too)
    kinds = tuple(k for k, code in model.KINDS.items() if k in wanted and np.any(tree.kind == code))
    if kinds:  # one object, one Blender object per kind: tree_trunk, tree_branch, tree_spur
        objects.append(TreeObject(name="tree", tree=str(Path(tree_path).resolve()), kinds=kinds,
                                  class_ids=[LABELS[k] for k in kinds], to_world=t2w, material="bark"))
    if recipe.ground.enabled:
        objects.append(PlaneObject(name="ground", class_id=LABELS["ground"], size=recipe.ground.size,
                                   material="ground"))
    objects += _trellis(recipe)
    for i, npath in enumerate(recipe.neighbours.trees):
        k = i // 2 + 1
        x = recipe.neighbours.spacing * k * (1 if i % 2 == 0 else -1)
        yaw = float(scene_rng.choice([0.0, 180.0]) + scene_rng.uniform(-10, 10))  # neighbours vary
        m = tree_to_world(recipe, model.load(npath), position=[x, recipe.tree.position[1], recipe.tree.position[2]],
                          yaw_deg=yaw)
        objects.append(TreeObject(name=f"neighbour_{i}", tree=npath, kinds=wanted,
                                  class_ids=[LABELS["other_trees"]] * len(wanted), split_kinds=False, to_world=m,
                                  material="bark"))
    objects += list(extra_objects or [])

    settings = RenderSettings(
        samples=1 if gt_only else samples,
        denoise="none" if gt_only else (denoise or recipe.render.denoise),
        max_bounces=0 if gt_only else recipe.render.max_bounces,
        cycles_seed=int(seed % (2**31)),
        threads=int(threads or cpu_threads()),
        segments=recipe.render.segments,
        gt_only=gt_only,
        device=device or recipe.render.device,
        seed_per_frame=recipe.render.seed_per_frame,
    )
    lenses = lenses_of(recipe, cs)  # an OpenCV fisheye calibration is converted here, once per camera set
    fit_px = lenses.opencv_fit_px
    if fit_px is not None:  # how well Cycles' polynomial reproduces the calibration
        import logging

        logging.getLogger("orchardgen.render").info(
            f"camera set {cs.name}: OpenCV fisheye calibration fitted to Cycles' lens polynomial, worst error"
            f" {fit_px:.3f} px over the field of view")
    frames = []
    for v, box in cameras(recipe, cs, seed, lenses):
        frames.append(FrameSpec(
            frame_id=v.frame_id(prefix),
            lens=v.lens,
            fisheye=v.fisheye,
            cam2world=v.cam2world,
            box_to_world=box,
            meta={
                "frame_id": v.frame_id(prefix), "tree_id": tree.tree_id, "material": material,
                "camera_set": cs.name, "shot": v.shot, "view": v.view, "group_id": v.group_id(prefix),
                "position": v.position, "tree_kinds": list(wanted),
                "width": v.lens.width, "height": v.lens.height, "tree_to_world": t2w.tolist(),
                "box_present": v.box, "box_size": list(recipe.box.size) if v.box else None, "seed": seed,
                "camera_model": "pinhole" if v.fisheye is None else v.fisheye.model,
                "depth_kind": "planar" if v.fisheye is None else "range",
                **({"opencv_fisheye_fit_worst_px": fit_px} if fit_px is not None else {}),
            },
        ))
    return RenderJob(
        job_version=JOB_VERSION,
        orchardgen_version=__version__,
        out_dir=str(Path(out_dir).resolve()),
        recipe={"name": recipe.name, "path": Path(recipe.path).name, "sha256": recipe.digest()},
        conventions=CONVENTIONS,
        settings=settings,
        lighting=light,
        bark=Bark(name=material, textures=textures, texture_scale=recipe.tree.texture_scale),
        objects=objects,
        box=BoxAnchor(size=recipe.box.size, class_id=LABELS["box"], material=recipe.box.material) if cs.box else None,
        frames=frames,
    )
