"""Scene recipes (``blender_scenes/*.toml``, schema ``orchardgen.scene/1``): parsed and validated.

A recipe describes everything in a scene except the tree: render settings, intrinsics, ground,
trellis, neighbouring trees, lighting, bark material, the box anchor and named camera sets. See
``blender_scenes/default.toml`` for a commented example of every key. Each key's default, bounds and
choices live on the dataclass fields below (:func:`orchardgen.config.opt`), read by
:func:`orchardgen.config.fill`. Unknown keys are errors, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from orchardgen.config import REQUIRED, Spec, Table, _show, check_schema, fill, opt, read_field, read_value
from orchardgen import ids
from orchardgen.errors import InputError
from orchardgen.vocab import RENDER_DEVICES, TREE_KINDS

SCHEMA = "orchardgen.scene/1"
BARK_MATERIALS = ("bark_brown", "bark_brown_02", "willow_bark", "willow_bark_02")
LIGHTING_PRESETS = ("overcast", "sun", "low_light")
DENOISERS = ("none", "oidn")
SHOT_TYPES = ("levels", "arc", "multiview", "fixed", "sequence")
SEQUENCE_PATHS = ("row", "arc")
LOOKS = ("ahead", "tree")
OFFSET_MODES = ("isotropic", "away", "row_normal")
ORIENTATIONS = ("look_at", "reference")
BOX_MATERIALS = ("metal", "noisy_metal")
CAMERA_MODELS = ("pinhole", "fisheye_equidistant", "fisheye_equisolid", "fisheye_polynomial")
# [width, height] in pixels, wherever a resolution is given (render, camera sets, dataset recipes)
RESOLUTION = dict(lo=8, hi=16384, form="[width, height], integers from 8 to 16384")


@dataclass(frozen=True)
class RenderSettings:
    resolution: tuple[int, int] = opt((640, 360), **RESOLUTION)
    samples: int = opt(16, lo=1, hi=65536, doc="Cycles samples per pixel")
    denoise: str = opt("none", choices=DENOISERS)
    seed: int = opt(0, lo=0, hi=2**31 - 1, doc="scene seed: camera offsets, lighting variation, Cycles seed")
    segments: int = opt(32, lo=3, hi=256, doc="vertices per ring of each tree cylinder")
    max_bounces: int = opt(4, lo=0, hi=1024)
    device: str = opt("auto", choices=RENDER_DEVICES)
    seed_per_frame: bool = opt(False, doc="each frame's Cycles seed drawn from the seed and the frame's id")


@dataclass(frozen=True)
class OpenCVFisheye:
    """An OpenCV fisheye (Kannala-Brandt) calibration, ``opencv_fisheye = {fx, fy, cx, cy, k = [k1..k4]}``."""

    fx: float = opt(lo=0, lo_open=True)
    fy: float = opt(lo=0, lo_open=True)
    cx: float = opt()
    cy: float = opt()
    k: tuple[float, float, float, float] = opt()


def _read_opencv(t: Table, key: str, default) -> tuple:
    """The calibration table, flattened to (fx, fy, cx, cy, k1, k2, k3, k4)."""
    if not t.has(key):
        return t.raw(key, default)
    o = fill(OpenCVFisheye, t.sub(key))
    return (o.fx, o.fy, o.cx, o.cy, *o.k)


@dataclass(frozen=True)
class Intrinsics:
    lens_mm: float = opt(28.0, lo=0, lo_open=True)
    sensor_width_mm: float = opt(36.0, lo=0, lo_open=True)
    sensor_height_mm: float = opt(24.0, lo=0, lo_open=True)
    sensor_fit: str = opt("AUTO", choices=("AUTO", "HORIZONTAL", "VERTICAL"))
    shift: tuple[float, float] = opt((0.0, 0.0), lo=-2, hi=2, doc="principal-point shift, fractions of the larger side")
    model: str = opt("pinhole", choices=CAMERA_MODELS)
    fov_deg: float = opt(180.0, lo=1, hi=360, doc="fisheye field of view")
    fisheye_lens_mm: float = opt(10.0, lo=0, lo_open=True, doc="equisolid focal length")
    polynomial: tuple[float, float, float, float, float] = opt(
        (0.0, -0.05, 0.0, 0.0, 0.0), doc="Cycles' k0..k4 (θ = −Σ k_i r^i, r in mm)")
    opencv_fisheye: tuple[float, ...] = opt(
        (), read=_read_opencv, doc="(fx, fy, cx, cy, k1, k2, k3, k4): converted to the polynomial")

    def config_check(self, t: Table) -> "Intrinsics":
        out = self
        if t.has("opencv_fisheye") and not t.has("model"):
            out = replace(self, model="fisheye_polynomial")
        if out.opencv_fisheye and out.model != "fisheye_polynomial":
            t.fail("model", "opencv_fisheye calibrations become the fisheye_polynomial model")
        if out.model != "pinhole" and any(out.shift):
            t.fail("shift", "fisheye cameras are centred: a principal-point shift needs the pinhole model")
        return out


@dataclass(frozen=True)
class Ground:
    enabled: bool = opt(True)
    size: float = opt(40.0, lo=1)


@dataclass(frozen=True)
class Trellis:
    enabled: bool = opt(True)
    post_spacing: float = opt(5.0, lo=0.1, lo_open=True)
    post_diameter: float = opt(0.07, lo=0, lo_open=True)
    post_height: float = opt(5.0, lo=0, lo_open=True)
    post_y: float = opt(0.1)
    wire_diameter: float = opt(0.004, lo=0, lo_open=True)
    wire_spacing: float = opt(0.5, lo=0, lo_open=True)
    wire_lowest: float = opt(0.5, lo=0)
    wire_count: int = opt(7, lo=0, hi=100)
    length: float = opt(20.0, lo=0, lo_open=True)
    tilt_with_tree: bool = opt(False, doc="posts and wires lean with the tree (tree.tilt_deg about the row axis)")


@dataclass(frozen=True)
class TreePlacement:
    position: tuple[float, float, float] = opt((0.0, 0.0, 0.0))
    yaw_deg: float = opt(0.0, lo=-360, hi=360)
    tilt_deg: float = opt(0.0, lo=-45, hi=45, doc="lean about the row axis, towards the trellis (+y)")
    toward_camera: bool = opt(False, doc="lean towards the cameras (-y) instead (the seed's scene)")
    material: str = opt("bark_brown", choices=BARK_MATERIALS)
    anchor: str = opt("trunk_base", choices=("trunk_base", "centre"))  # trunk_base | centre: what sits at
    # `position` (centre: the middle of the tree's extent along the row, for trees like UFO whose trunk base
    # is at one end)
    kinds: tuple[str, ...] = opt(TREE_KINDS, choices=TREE_KINDS, min_len=1,
                                 doc="tree parts rendered (trunk only: the paper's TRUNK datasets)")
    texture_scale: float = opt(0.35, lo=0.001, hi=1000, lo_open=True,
                               doc="a user's bark images (--texture-dir): the mapping scale on object coordinates,"
                               " repeats per metre (the seed's 0.35)")

    def config_check(self, t: Table) -> "TreePlacement":
        if len(set(self.kinds)) != len(self.kinds):
            t.fail("kinds", f"names a kind twice: {list(self.kinds)}")
        return replace(self, kinds=tuple(k for k in TREE_KINDS if k in self.kinds))  # canonical order


@dataclass(frozen=True)
class Neighbours:
    trees: tuple[str, ...] = opt((), doc="tree files, relative to the recipe")
    spacing: float = opt(1.0, lo=0.1)

    def config_check(self, t: Table) -> "Neighbours":
        base = Path(t.file).parent
        trees = []
        for i, f in enumerate(self.trees):
            p = Path(f) if Path(f).is_absolute() else base / f
            if not p.is_file():
                t.fail(f"trees[{i}]", f"no such tree file {str(p)!r}")
            trees.append(str(p))
        return replace(self, trees=tuple(trees))


@dataclass(frozen=True)
class Lighting:
    preset: str = opt("overcast", choices=LIGHTING_PRESETS)
    variation: float = opt(0.1, lo=0, hi=1, doc="seeded relative variation of strength and colour")


@dataclass(frozen=True)
class Box:
    size: tuple[float, float, float] = opt((0.07, 0.07, 0.15), lo=0.001, hi=5, doc="face width, face height, depth")
    distance: float = opt(0.30, lo=0.01, lo_open=True, doc="camera to the box face")
    frame_position: tuple[float, float] = opt((0.25, 0.75), lo=0, hi=1, doc="face centre, fractions of the image")
    material: str = opt("metal", choices=BOX_MATERIALS, doc="noisy_metal: the seed's noisy metallic box")


_XYZ = tuple[tuple[float, float, float], ...]


@dataclass(frozen=True)
class ShotGen:
    """A shot generator; which keys a type reads, and where its defaults differ, is in ``SHOT_KEYS``."""

    type: str = opt(choices=SHOT_TYPES)
    heights: tuple[float, ...] = opt((), lo=0.01, hi=50, min_len=1)
    distance: float = opt(2.5, lo=0.05, lo_open=True)
    poses: int = opt(1, lo=1, hi=10000)
    half_angle_deg: float = opt(0.0, lo=0, hi=180)
    offset_max: float = opt(0.0, lo=0, hi=5)
    offset_mode: str = opt("isotropic", choices=OFFSET_MODES,
                           doc="isotropic: any direction, per shot; away: straight away from the tree, per position;"
                           " row_normal: away from the row's plane (-y), per position, the camera not re-aimed (the seed's)")
    orientation: str = opt("look_at", choices=ORIENTATIONS,
                           doc="look_at: at the trunk axis; reference: the seed's (pitch_down_deg, yaw along the arc)")
    pitch_down_deg: float = opt(1.8, lo=-89, hi=89, doc="orientation = reference: below the horizontal")
    stereo_baseline: float = opt(0.0, lo=0, hi=5)
    stereo_centre: bool = opt(False)
    target_height: float | None = opt(None, lo=-5, hi=50)  # None: look level, at the camera's own height
    pairs: int = opt(0, lo=1, hi=16)
    pair_spacing_deg: float = opt(0.0, lo=0, hi=90)
    groups: int = opt(1, lo=1, hi=1000)
    positions: _XYZ = opt((), min_len=1, form="a non-empty array of [x, y, z]")
    targets: _XYZ = opt((), form="an array of [x, y, z]")
    path: str = opt("row", choices=SEQUENCE_PATHS, doc="sequence: along the row (x) or on an arc around the tree")
    step: float = opt(0.0, lo=-360, hi=360, doc="sequence: metres along the row, or degrees on the arc (not 0)")
    count: int = opt(2, lo=2, hi=10000, doc="sequence: frames per height")
    start: float | None = opt(None, lo=-1000, hi=1000, doc="sequence: the first x or angle (None: centred)")
    look: str | None = opt(None, choices=LOOKS, doc="sequence: ahead (+y, at the trellis plane) or at the tree axis;"
                           " None: ahead on the row, at the tree on the arc")
    jitter: float = opt(0.0, lo=0, hi=1, doc="sequence: seeded per-frame position jitter, at most this many metres")
    jitter_deg: float = opt(0.0, lo=0, hi=30, doc="sequence: seeded per-frame rotation jitter, at most this angle")

    def config_check(self, t: Table) -> "ShotGen":
        if self.type == "sequence":
            return self._sequence_check(t)
        if self.type == "fixed" and len(self.targets) not in (1, len(self.positions)):
            t.fail("targets", f"must hold one [x, y, z] or one per position ({len(self.positions)})")
        if self.type == "multiview" and self.stereo_baseline <= 0:
            t.fail("stereo_baseline", f"must be > 0, got {_show(t.raw('stereo_baseline'))}")
        if self.orientation == "reference" and self.target_height is not None:
            t.fail("target_height", "orientation = \"reference\" sets the camera's rotation: no target height")
        if self.orientation != "reference" and t.has("pitch_down_deg"):
            t.fail("pitch_down_deg", "only with orientation = \"reference\"")
        return self

    def sequence_start(self) -> float:
        """The first x (row) or angle (arc) of a sequence: ``start``, or centred on the tree."""
        return -(self.count - 1) * self.step / 2.0 if self.start is None else self.start

    def _sequence_check(self, t: Table) -> "ShotGen":
        out = self if self.look is not None else replace(self, look="ahead" if self.path == "row" else "tree")
        if self.step == 0:
            t.fail("step", "must not be 0 (every frame of a sequence would stand in one place)")
        if self.path == "row" and abs(self.step) > 10:
            t.fail("step", f"must be within ±10 m along the row, got {_show(t.raw('step'))}")
        span = abs(self.step) * (self.count - 1)
        if self.path == "arc":
            if span >= 360:
                t.fail("count", f"{self.count} steps of {self.step:g}° span {span:g}°: more than one turn")
            a0 = out.sequence_start()
            a1 = a0 + self.step * (self.count - 1)
            if out.look == "ahead" and max(abs(a0), abs(a1)) >= 90:
                t.fail("look", f"\"ahead\" faces the trellis plane: every angle must be within ±90°, the arc"
                               f" runs from {a0:g}° to {a1:g}°")
        elif self.start is not None and abs(self.start + self.step * (self.count - 1)) > 1000:
            t.fail("count", "the sequence runs more than 1000 m along the row")
        return out


_AIMED = ("heights", "distance", "offset_max", "offset_mode", "target_height", "orientation", "pitch_down_deg",
          "stereo_baseline")
# The keys each shot type reads (any other key is unknown) and its defaults where they differ from ShotGen's.
SHOT_KEYS = {
    "levels": (_AIMED + ("stereo_centre",), {"heights": REQUIRED}),
    "arc": (_AIMED + ("stereo_centre", "poses", "half_angle_deg"), {"heights": REQUIRED, "poses": REQUIRED}),
    "multiview": (_AIMED + ("half_angle_deg", "pairs", "pair_spacing_deg", "groups"),
                  {"heights": REQUIRED, "stereo_baseline": REQUIRED, "pairs": REQUIRED, "pair_spacing_deg": 5.0}),
    "fixed": (("positions", "targets", "offset_max", "offset_mode", "stereo_baseline", "stereo_centre"),
              {"positions": REQUIRED, "targets": ((0.0, 0.0, 1.0),)}),
    "sequence": (("heights", "distance", "target_height", "stereo_baseline", "stereo_centre", "path", "step",
                  "count", "start", "look", "jitter", "jitter_deg"),
                 {"heights": REQUIRED, "step": REQUIRED, "count": REQUIRED}),
}


def _read_shots(t: Table, key: str, default) -> tuple:
    shots = []
    for s in t.subs(key):
        kind = read_field(ShotGen, "type", s)
        keys, defaults = SHOT_KEYS[kind]
        shots.append(fill(ShotGen, s, only=keys, defaults=defaults, type=kind))
    if not shots:
        t.fail(key, "a camera set needs at least one [[...shots]] entry")
    return tuple(shots)


@dataclass(frozen=True)
class CameraSet:
    name: str = opt(toml=False)
    box: bool = opt(False, doc="place the box anchor in this set's frames")
    shots: tuple[ShotGen, ...] = opt((), read=_read_shots)
    intrinsics: Intrinsics = opt(factory=Intrinsics, doc="default: the recipe's [intrinsics]")
    resolution: tuple[int, int] = opt(RenderSettings.resolution, **RESOLUTION,
                                      doc="default: the recipe's render.resolution")


@dataclass
class SceneRecipe:
    name: str = opt(doc="default: the file name without .toml")
    path: str = opt(toml=False)
    render: RenderSettings = opt(factory=RenderSettings)
    intrinsics: Intrinsics = opt(factory=Intrinsics)
    ground: Ground = opt(factory=Ground)
    trellis: Trellis = opt(factory=Trellis)
    tree: TreePlacement = opt(factory=TreePlacement)
    neighbours: Neighbours = opt(factory=Neighbours)
    lighting: Lighting = opt(factory=Lighting)
    box: Box = opt(factory=Box)
    camera_sets: dict[str, CameraSet] = opt(factory=dict, toml=False)  # read by load(): defaults from the above

    def to_dict(self) -> dict:
        d = asdict(self)
        d["camera_sets"] = {k: asdict(v) for k, v in self.camera_sets.items()}
        return d

    def digest(self) -> str:
        """sha256 of the resolved recipe (what was rendered, not how the file was spelled)."""
        import json

        d = self.to_dict()
        d.pop("path")
        for section, keys in _LATER.items():  # options added later: absent while at their default
            for k, v in keys.items():
                if d[section].get(k) == v:
                    del d[section][k]
        for cs in d["camera_sets"].values():
            for shot in cs["shots"]:
                for k, v in _LATER_SHOT.items():
                    if shot.get(k) == v:
                        del shot[k]
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


# Options added after recipes were first hashed, with their defaults: a recipe that leaves them at their
# default keeps its digest (and its datasets' config hashes, so their builds resume).
_LATER = {"trellis": {"tilt_with_tree": False},
          "tree": {"toward_camera": False, "kinds": TREE_KINDS, "texture_scale": 0.35},
          "box": {"material": "metal"}, "render": {"seed_per_frame": False}}
_LATER_SHOT = {"offset_mode": "isotropic", "orientation": "look_at", "pitch_down_deg": 1.8, "path": "row", "step": 0.0,
               "count": 2, "start": None, "look": None, "jitter": 0.0, "jitter_deg": 0.0}


def read_resolution(t: Table, default) -> tuple[int, int] | None:
    """A ``resolution = [width, height]`` key of ``t`` (``default`` when absent, which may be None)."""
    return read_value(t, "resolution", tuple[int, int] | None, Spec(**RESOLUTION), default)


def load(path) -> SceneRecipe:
    """Read and validate a scene recipe."""
    t = Table.load(path)
    check_schema(t, SCHEMA)
    recipe = fill(SceneRecipe, t, defaults={"name": Path(path).stem}, path=str(path))
    sets = {}
    for sname, st in t.tables("camera_sets").items():
        why = ids.problem("camera_set", sname)
        if why:
            t.fail(f"camera_sets.{sname}", why)
        sets[sname] = fill(CameraSet, st, name=sname,
                           defaults={"intrinsics": recipe.intrinsics, "resolution": recipe.render.resolution})
    if not sets:
        t.fail("camera_sets", "the recipe defines no camera set")
    t.done()
    recipe.camera_sets = sets
    return recipe


def pick_sets(recipe: SceneRecipe, names) -> list[CameraSet]:
    """The named camera sets (all of them, in recipe order, when ``names`` is empty)."""
    if not names:
        return list(recipe.camera_sets.values())
    out = []
    for n in names:
        if n not in recipe.camera_sets:
            raise InputError(f"--camera-set: {recipe.path} has no camera set {n!r}"
                             f" (it has: {', '.join(recipe.camera_sets)})")
        out.append(recipe.camera_sets[n])
    return out
