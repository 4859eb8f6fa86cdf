"""Scene recipes (``blender_scenes/*.toml``, schema ``orchardgen.scene/1``): parsed and validated.

A recipe describes everything in a scene except the tree: render settings, intrinsics, ground,
trellis, neighbouring trees, lighting, bark material, the box anchor and named camera sets. See
``blender_scenes/default.toml`` for a commented example of every key. Unknown keys are errors, so a
typo never silently falls back to a default.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

from orchardgen.config import Table
from orchardgen.errors import InputError

SCHEMA = "orchardgen.scene/1"
BARK_MATERIALS = ("bark_brown", "bark_brown_02", "willow_bark", "willow_bark_02")
LIGHTING_PRESETS = ("overcast", "sun", "low_light")
DENOISERS = ("none", "oidn")
SHOT_TYPES = ("levels", "arc", "multiview", "fixed")


@dataclass(frozen=True)
class RenderSettings:
    resolution: tuple[int, int] = (640, 360)
    samples: int = 16
    denoise: str = "none"
    seed: int = 0
    segments: int = 32
    max_bounces: int = 4
    device: str = "auto"  # auto | cpu | cuda | optix | hip


@dataclass(frozen=True)
class Intrinsics:
    lens_mm: float = 28.0
    sensor_width_mm: float = 36.0
    sensor_height_mm: float = 24.0
    sensor_fit: str = "AUTO"
    shift: tuple[float, float] = (0.0, 0.0)
    model: str = "pinhole"  # pinhole | fisheye_equidistant | fisheye_equisolid | fisheye_polynomial
    fov_deg: float = 180.0  # fisheye field of view
    fisheye_lens_mm: float = 10.0  # equisolid focal length
    polynomial: tuple = (0.0, -0.05, 0.0, 0.0, 0.0)  # Cycles' k0..k4 (θ = −Σ k_i r^i, r in mm)
    opencv_fisheye: tuple = ()  # (fx, fy, cx, cy, k1, k2, k3, k4): converted to the polynomial


@dataclass(frozen=True)
class Ground:
    enabled: bool = True
    size: float = 40.0


@dataclass(frozen=True)
class Trellis:
    enabled: bool = True
    post_spacing: float = 5.0
    post_diameter: float = 0.07
    post_height: float = 5.0
    post_y: float = 0.1
    wire_diameter: float = 0.004
    wire_spacing: float = 0.5
    wire_lowest: float = 0.5
    wire_count: int = 7
    length: float = 20.0


@dataclass(frozen=True)
class TreePlacement:
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0
    tilt_deg: float = 0.0
    material: str = "bark_brown"
    anchor: str = "trunk_base"  # trunk_base | centre: what sits at `position` (centre: the middle of the
    # tree's extent along the row, for trees like UFO whose trunk base is at one end)


@dataclass(frozen=True)
class Neighbours:
    trees: tuple[str, ...] = ()
    spacing: float = 1.0


@dataclass(frozen=True)
class Lighting:
    preset: str = "overcast"
    variation: float = 0.1


@dataclass(frozen=True)
class Box:
    size: tuple[float, float, float] = (0.07, 0.07, 0.15)
    distance: float = 0.30
    frame_position: tuple[float, float] = (0.25, 0.75)


@dataclass(frozen=True)
class ShotGen:
    type: str
    heights: tuple[float, ...] = ()
    distance: float = 2.5
    poses: int = 1
    half_angle_deg: float = 0.0
    offset_max: float = 0.0
    stereo_baseline: float = 0.0
    stereo_centre: bool = False
    target_height: float | None = None  # None: look level, at the camera's own height
    pairs: int = 0
    pair_spacing_deg: float = 0.0
    groups: int = 1
    positions: tuple[tuple[float, float, float], ...] = ()
    targets: tuple[tuple[float, float, float], ...] = ()


@dataclass(frozen=True)
class CameraSet:
    name: str
    box: bool
    shots: tuple[ShotGen, ...]
    intrinsics: Intrinsics
    resolution: tuple[int, int]


@dataclass
class SceneRecipe:
    name: str
    path: str
    render: RenderSettings
    intrinsics: Intrinsics
    ground: Ground
    trellis: Trellis
    tree: TreePlacement
    neighbours: Neighbours
    lighting: Lighting
    box: Box
    camera_sets: dict[str, CameraSet] = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["camera_sets"] = {k: asdict(v) for k, v in self.camera_sets.items()}
        return d

    def digest(self) -> str:
        """sha256 of the resolved recipe (what was rendered, not how the file was spelled)."""
        import json

        d = self.to_dict()
        d.pop("path")
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


CAMERA_MODELS = ("pinhole", "fisheye_equidistant", "fisheye_equisolid", "fisheye_polynomial")


def _intrinsics(t: Table, base: Intrinsics) -> Intrinsics:
    opencv = base.opencv_fisheye
    if t.has("opencv_fisheye"):
        o = t.sub("opencv_fisheye")
        opencv = (o.float("fx", lo=0, lo_open=True), o.float("fy", lo=0, lo_open=True), o.float("cx"), o.float("cy"),
                  *o.floats("k", n=4))
    model = t.str("model", "fisheye_polynomial" if t.has("opencv_fisheye") else base.model, choices=CAMERA_MODELS)
    if opencv and model != "fisheye_polynomial":
        t.fail("model", "opencv_fisheye calibrations become the fisheye_polynomial model")
    shift = tuple(t.floats("shift", list(base.shift), n=2, lo=-2, hi=2))
    if model != "pinhole" and any(shift):
        t.fail("shift", "fisheye cameras are centred: a principal-point shift needs the pinhole model")
    return Intrinsics(
        lens_mm=t.float("lens_mm", base.lens_mm, lo=0, lo_open=True),
        sensor_width_mm=t.float("sensor_width_mm", base.sensor_width_mm, lo=0, lo_open=True),
        sensor_height_mm=t.float("sensor_height_mm", base.sensor_height_mm, lo=0, lo_open=True),
        sensor_fit=t.str("sensor_fit", base.sensor_fit, choices=("AUTO", "HORIZONTAL", "VERTICAL")),
        shift=shift, model=model,
        fov_deg=t.float("fov_deg", base.fov_deg, lo=1, hi=360),
        fisheye_lens_mm=t.float("fisheye_lens_mm", base.fisheye_lens_mm, lo=0, lo_open=True),
        polynomial=tuple(t.floats("polynomial", list(base.polynomial), n=5)), opencv_fisheye=opencv,
    )


def read_resolution(t: Table, default) -> tuple[int, int]:
    v = t.raw("resolution", list(default))
    if (not isinstance(v, list) or len(v) != 2
            or not all(isinstance(x, int) and not isinstance(x, bool) and 8 <= x <= 16384 for x in v)):
        t.fail("resolution", f"must be [width, height], integers from 8 to 16384, got {v!r}")
    return (v[0], v[1])


def _shot(t: Table) -> ShotGen:
    kind = t.str("type", choices=SHOT_TYPES)
    if kind == "fixed":
        pos = t.raw("positions")
        if not isinstance(pos, list) or not pos:
            t.fail("positions", "must be a non-empty array of [x, y, z]")
        positions = tuple(tuple(Table({"p": p}, t.file, t.key(f"positions[{i}].")).floats("p", n=3))
                          for i, p in enumerate(pos))
        tg = t.raw("targets", [[0.0, 0.0, 1.0]])
        if not isinstance(tg, list) or len(tg) not in (1, len(positions)):
            t.fail("targets", f"must hold one [x, y, z] or one per position ({len(positions)})")
        targets = tuple(tuple(Table({"p": p}, t.file, t.key(f"targets[{i}].")).floats("p", n=3))
                        for i, p in enumerate(tg))
        return ShotGen(type=kind, positions=positions, targets=targets,
                       offset_max=t.float("offset_max", 0.0, lo=0),
                       stereo_baseline=t.float("stereo_baseline", 0.0, lo=0),
                       stereo_centre=t.bool("stereo_centre", False))
    heights = tuple(t.floats("heights", lo=0.01, hi=50))
    distance = t.float("distance", 2.5, lo=0.05, lo_open=True)
    common = dict(type=kind, heights=heights, distance=distance,
                  offset_max=t.float("offset_max", 0.0, lo=0, hi=5),
                  target_height=t.float("target_height", None, lo=-5, hi=50),
                  stereo_centre=False)
    if kind == "levels":
        common.update(stereo_baseline=t.float("stereo_baseline", 0.0, lo=0, hi=5),
                      stereo_centre=t.bool("stereo_centre", False))
        return ShotGen(**common)
    half = t.float("half_angle_deg", 0.0, lo=0, hi=180)
    if kind == "arc":
        common.update(poses=t.int("poses", lo=1, hi=10000), half_angle_deg=half,
                      stereo_baseline=t.float("stereo_baseline", 0.0, lo=0, hi=5),
                      stereo_centre=t.bool("stereo_centre", False))
        return ShotGen(**common)
    # multiview: groups of N stereo pairs
    baseline = t.float("stereo_baseline", lo=0, hi=5, lo_open=True)
    common.update(pairs=t.int("pairs", lo=1, hi=16), pair_spacing_deg=t.float("pair_spacing_deg", 5.0, lo=0, hi=90),
                  groups=t.int("groups", 1, lo=1, hi=1000), half_angle_deg=half, stereo_baseline=baseline)
    return ShotGen(**common)


def load(path) -> SceneRecipe:
    """Read and validate a scene recipe."""
    t = Table.load(path)
    schema = t.str("schema")
    if schema != SCHEMA:
        t.fail("schema", f"expected {SCHEMA!r}, got {schema!r}")
    name = t.str("name", Path(path).stem)

    r = t.sub("render")
    d = RenderSettings()
    render = RenderSettings(
        resolution=read_resolution(r, d.resolution),
        samples=r.int("samples", d.samples, lo=1, hi=65536),
        denoise=r.str("denoise", d.denoise, choices=DENOISERS),
        seed=r.int("seed", d.seed, lo=0, hi=2**31 - 1),
        segments=r.int("segments", d.segments, lo=3, hi=256),
        max_bounces=r.int("max_bounces", d.max_bounces, lo=0, hi=1024),
        device=r.str("device", d.device, choices=("auto", "cpu", "cuda", "optix", "hip")),
    )
    intr = _intrinsics(t.sub("intrinsics"), Intrinsics())

    g = t.sub("ground")
    ground = Ground(enabled=g.bool("enabled", True), size=g.float("size", 40.0, lo=1))
    tr = t.sub("trellis")
    D = Trellis()
    trellis = Trellis(
        enabled=tr.bool("enabled", D.enabled),
        post_spacing=tr.float("post_spacing", D.post_spacing, lo=0.1, lo_open=True),
        post_diameter=tr.float("post_diameter", D.post_diameter, lo=0, lo_open=True),
        post_height=tr.float("post_height", D.post_height, lo=0, lo_open=True),
        post_y=tr.float("post_y", D.post_y),
        wire_diameter=tr.float("wire_diameter", D.wire_diameter, lo=0, lo_open=True),
        wire_spacing=tr.float("wire_spacing", D.wire_spacing, lo=0, lo_open=True),
        wire_lowest=tr.float("wire_lowest", D.wire_lowest, lo=0),
        wire_count=tr.int("wire_count", D.wire_count, lo=0, hi=100),
        length=tr.float("length", D.length, lo=0, lo_open=True),
    )
    tp = t.sub("tree")
    tree = TreePlacement(
        position=tuple(tp.floats("position", [0.0, 0.0, 0.0], n=3)),
        yaw_deg=tp.float("yaw_deg", 0.0, lo=-360, hi=360),
        tilt_deg=tp.float("tilt_deg", 0.0, lo=-45, hi=45),
        material=tp.str("material", "bark_brown", choices=BARK_MATERIALS),
        anchor=tp.str("anchor", "trunk_base", choices=("trunk_base", "centre")),
    )
    nb = t.sub("neighbours")
    base = Path(path).parent
    trees = []
    for i, f in enumerate(nb.strs("trees", [])):
        p = Path(f) if Path(f).is_absolute() else base / f
        if not p.is_file():
            nb.fail(f"trees[{i}]", f"no such tree file {str(p)!r}")
        trees.append(str(p))
    neighbours = Neighbours(trees=tuple(trees), spacing=nb.float("spacing", 1.0, lo=0.1))
    li = t.sub("lighting")
    lighting = Lighting(preset=li.str("preset", "overcast", choices=LIGHTING_PRESETS),
                        variation=li.float("variation", 0.1, lo=0, hi=1))
    bx = t.sub("box")
    box = Box(size=tuple(bx.floats("size", [0.07, 0.07, 0.15], n=3, lo=0.001, hi=5)),
              distance=bx.float("distance", 0.30, lo=0.01, lo_open=True),
              frame_position=tuple(bx.floats("frame_position", [0.25, 0.75], n=2, lo=0, hi=1)))

    sets = {}
    for sname, st in t.tables("camera_sets").items():
        if not sname.replace("_", "").replace("-", "").isalnum():
            t.fail(f"camera_sets.{sname}", "name must be letters, digits, '_' or '-'")
        shots = tuple(_shot(s) for s in st.subs("shots"))
        if not shots:
            st.fail("shots", "a camera set needs at least one [[...shots]] entry")
        sets[sname] = CameraSet(
            name=sname, box=st.bool("box", False), shots=shots,
            intrinsics=_intrinsics(st.sub("intrinsics"), intr),
            resolution=read_resolution(st, render.resolution),
        )
    if not sets:
        t.fail("camera_sets", "the recipe defines no camera set")
    t.done()
    return SceneRecipe(name=name, path=str(path), render=render, intrinsics=intr, ground=ground, trellis=trellis,
                       tree=tree, neighbours=neighbours, lighting=lighting, box=box, camera_sets=sets)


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
