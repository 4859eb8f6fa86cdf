"""The render job as typed records: scene objects, frames, settings, lighting and bark (numpy only; no bpy).

A :class:`RenderJob` is everything one Blender worker process needs to build one scene and render all of
its cameras. It is made in the core (:func:`orchardgen.scene.job.build`), written as JSON by the parent
(:meth:`RenderJob.to_json`) and read back by the worker (:meth:`RenderJob.from_json`); the round trip is
exact (``RenderJob.from_json(j.to_json()) == j``).

Records are frozen. Vectors and matrices are held as tuples of floats (lists and numpy arrays are accepted
and converted); ``meta``, ``recipe`` and ``conventions`` are plain JSON dicts copied into every frame's
metadata as they are. To change a field, make a copy: ``job.updated(frames=job.frames[:2])``.

JSON form (``indent=1``): the job's fields by name; each scene object carries a ``"type"`` tag
(``tree``, ``plane``, ``cylinders``, ``sphere``, ``box``) and its fields flat beside it, e.g.
``{"type": "sphere", "name": "ball", "class_id": 4, "material": "grey", "to_world": null,
"center": [0.2, 0.0, 1.1], "radius": 0.08, "rings": 48, "segments": 96}``.

Scene objects become Blender objects named by ``name`` with ``pass_index = class_id`` (the label id).
A :class:`TreeObject` is one tree file, loaded and meshed once per scene build: with ``split_kinds`` it
becomes one Blender object per kind (``<name>_trunk``, ``<name>_branch``, ``<name>_spur``, each with its
own class id), otherwise one object ``<name>`` holding all its kinds (one class id).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

from orchardgen.camera import Lens
from orchardgen.errors import InputError

if TYPE_CHECKING:
    from orchardgen.fisheye import FisheyeLens

JOB_VERSION = 2  # 2: typed scene objects ("type" tags), one tree object per tree

Vector = tuple[float, ...]
Matrix = tuple[tuple[float, ...], ...]


def _rows(m):
    return m.tolist() if hasattr(m, "tolist") else m


def _vec(v) -> Vector:
    return tuple(float(x) for x in _rows(v))


def _mat(m) -> Matrix | None:
    return None if m is None else tuple(tuple(float(x) for x in row) for row in _rows(m))


def _set(obj, name: str, value) -> None:
    object.__setattr__(obj, name, value)


def plain(x):
    """A record (or tuple, dict, value) as plain JSON data: dataclasses become dicts of their fields in
    order (scene objects first get their ``"type"``), tuples become lists."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        d = {"type": x.TYPE} if isinstance(x, SceneObject) else {}
        for f in dataclasses.fields(x):
            d[f.name] = plain(getattr(x, f.name))
        return d
    if isinstance(x, (tuple, list)):
        return [plain(v) for v in x]
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    return x


# --- scene objects ---------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class SceneObject:
    """What every scene object has: a name, a material (of the job's material set: bark, ground, post,
    wire, metal, noisy_metal, grey) and an optional object-to-world matrix applied to its vertices."""

    TYPE: ClassVar[str] = ""
    name: str
    material: str = "grey"
    to_world: Matrix | None = None

    def __post_init__(self):
        _set(self, "to_world", _mat(self.to_world))

    @classmethod
    def from_dict(cls, d: dict) -> SceneObject:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names - {"type"})
        if unknown:
            raise InputError(f"unknown field {unknown[0]!r} for a {cls.TYPE} object")
        return cls(**{k: v for k, v in d.items() if k != "type"})


@dataclass(frozen=True, kw_only=True)
class TreeObject(SceneObject):
    """A tree model file (``orchardgen.tree/1``) placed by ``to_world``; ``kinds`` and ``class_ids`` are
    parallel (one class id per kind). ``split_kinds``: one Blender object per kind, named ``<name>_<kind>``;
    otherwise one object ``<name>`` (its kinds' class ids must then be equal)."""

    TYPE: ClassVar[str] = "tree"
    tree: str
    kinds: tuple[str, ...]
    class_ids: tuple[int, ...]
    split_kinds: bool = True
    material: str = "bark"

    def __post_init__(self):
        super().__post_init__()
        _set(self, "tree", str(self.tree))
        _set(self, "kinds", tuple(str(k) for k in self.kinds))
        _set(self, "class_ids", tuple(int(c) for c in self.class_ids))
        if len(self.kinds) != len(self.class_ids):
            raise InputError(f"tree object {self.name!r}: {len(self.kinds)} kinds but {len(self.class_ids)} class ids")
        if not self.split_kinds and len(set(self.class_ids)) > 1:
            raise InputError(f"tree object {self.name!r}: one Blender object needs one class id,"
                             f" got {list(self.class_ids)}")


@dataclass(frozen=True, kw_only=True)
class PlaneObject(SceneObject):
    """A square of side ``size`` metres at z = 0, facing +z (the ground)."""

    TYPE: ClassVar[str] = "plane"
    class_id: int
    size: float

    def __post_init__(self):
        super().__post_init__()
        _set(self, "size", float(self.size))


@dataclass(frozen=True, kw_only=True)
class CylindersObject(SceneObject):
    """Straight cylinders (posts, wires) from ``start[i]`` to ``end[i]`` with ``radius[i]``."""

    TYPE: ClassVar[str] = "cylinders"
    class_id: int
    start: tuple[Vector, ...]
    end: tuple[Vector, ...]
    radius: Vector

    def __post_init__(self):
        super().__post_init__()
        _set(self, "start", tuple(_vec(p) for p in _rows(self.start)))
        _set(self, "end", tuple(_vec(p) for p in _rows(self.end)))
        _set(self, "radius", _vec(self.radius))
        if not len(self.start) == len(self.end) == len(self.radius):
            raise InputError(f"cylinders object {self.name!r}: start, end and radius differ in length")


@dataclass(frozen=True, kw_only=True)
class SphereObject(SceneObject):
    """A closed UV sphere (vertices on the true sphere)."""

    TYPE: ClassVar[str] = "sphere"
    class_id: int
    center: Vector
    radius: float
    rings: int = 48
    segments: int = 96

    def __post_init__(self):
        super().__post_init__()
        _set(self, "center", _vec(self.center))
        _set(self, "radius", float(self.radius))


@dataclass(frozen=True, kw_only=True)
class BoxObject(SceneObject):
    """A closed box centred on its origin with edge lengths ``size`` (sx, sy, sz)."""

    TYPE: ClassVar[str] = "box"
    class_id: int
    size: Vector

    def __post_init__(self):
        super().__post_init__()
        _set(self, "size", _vec(self.size))


OBJECT_TYPES: dict[str, type[SceneObject]] = {
    c.TYPE: c for c in (TreeObject, PlaneObject, CylindersObject, SphereObject, BoxObject)}


def object_from_dict(d: dict) -> SceneObject:
    """A scene object from its JSON form, by its ``"type"`` tag."""
    t = d.get("type")
    if t not in OBJECT_TYPES:
        raise InputError(f"object {d.get('name')!r}: type must be one of {', '.join(OBJECT_TYPES)}, got {t!r}")
    return OBJECT_TYPES[t].from_dict(d)


# --- the rest of the job ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class RenderSettings:
    """Cycles settings of a job (recorded in every frame's ``render`` metadata, device overwritten by the
    device actually used). ``seed_per_frame``: each frame renders with its own Cycles seed
    (:meth:`frame_seed`); absent from older job JSON (false)."""

    samples: int
    denoise: str
    max_bounces: int
    cycles_seed: int
    threads: int
    segments: int
    gt_only: bool
    device: str
    seed_per_frame: bool = False

    def frame_seed(self, frame_id: str) -> int:
        """The Cycles seed of frame ``frame_id``: ``cycles_seed``, or with ``seed_per_frame`` a stable hash
        (sha256) of it and the frame id, in [0, 2³¹), so the noise differs between frames and views."""
        if not self.seed_per_frame:
            return int(self.cycles_seed)
        h = hashlib.sha256(f"{int(self.cycles_seed)}:{frame_id}".encode("utf-8")).digest()
        return int.from_bytes(h[:4], "little") % 2**31

    def recorded(self, frame_id: str) -> dict:
        """The settings as frame ``frame_id``'s JSON records them (``render``, before the device): with
        ``seed_per_frame`` also the frame's own seed (``frame_seed``); without it ``seed_per_frame`` is left
        out, so such frames read as those rendered before the option existed."""
        d = plain(self)
        if self.seed_per_frame:
            d["frame_seed"] = self.frame_seed(frame_id)
        else:
            del d["seed_per_frame"]
        return d


@dataclass(frozen=True)
class Sun:
    direction_to_sun: Vector
    strength: float
    color: Vector
    angle_deg: float

    def __post_init__(self):
        _set(self, "direction_to_sun", _vec(self.direction_to_sun))
        _set(self, "color", _vec(self.color))


@dataclass(frozen=True)
class Lighting:
    preset: str
    world_color: Vector
    world_strength: float
    sun: Sun | None = None

    def __post_init__(self):
        _set(self, "world_color", _vec(self.world_color))
        if isinstance(self.sun, dict):
            _set(self, "sun", Sun(**self.sun))


@dataclass(frozen=True)
class Textures:
    color: str
    normal: str


@dataclass(frozen=True)
class Bark:
    """The bark material: one of the procedural materials by ``name``, or a user's images (mapped at
    ``texture_scale`` repeats per metre of object coordinates)."""

    name: str
    textures: Textures | None = None
    texture_scale: float = 0.35

    def __post_init__(self):
        if isinstance(self.textures, dict):
            _set(self, "textures", Textures(**self.textures))


@dataclass(frozen=True)
class BoxAnchor:
    """The box anchor of a camera set with a box (shown or hidden per frame by ``box_to_world``); its
    ``material`` is one of the job's material set (``metal``, or ``noisy_metal``: the seed's)."""

    size: Vector
    class_id: int
    material: str = "metal"

    def __post_init__(self):
        _set(self, "size", _vec(self.size))


@dataclass(frozen=True, kw_only=True)
class FrameSpec:
    """One camera of a scene: its lens (a pinhole :class:`orchardgen.camera.Lens`, plus the
    :class:`orchardgen.fisheye.FisheyeLens` of a fisheye camera), OpenCV camera-to-world pose, the box
    anchor's pose (None: no box in this frame) and the metadata the frame's JSON starts from."""

    frame_id: str
    lens: Lens
    fisheye: FisheyeLens | None = None
    cam2world: Matrix
    box_to_world: Matrix | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        if isinstance(self.lens, dict):
            _set(self, "lens", Lens(**self.lens))
        if isinstance(self.fisheye, dict):
            from orchardgen.fisheye import FisheyeLens

            _set(self, "fisheye", FisheyeLens(**{**self.fisheye, "k": tuple(self.fisheye["k"])}))
        _set(self, "cam2world", _mat(self.cam2world))
        _set(self, "box_to_world", _mat(self.box_to_world))


@dataclass(frozen=True, kw_only=True)
class RenderJob:
    """Everything one worker process needs for one scene (tree × camera set). ``resume``: frames already
    complete in ``out_dir`` from an earlier run of this job (their JSON exists and records what this job
    writes for them, :func:`orchardgen.render.worker.reusable`) are not rendered again."""

    job_version: int = JOB_VERSION
    orchardgen_version: str
    out_dir: str
    recipe: dict  # {"name", "path", "sha256"} of the scene recipe, copied into each frame's metadata
    conventions: dict
    settings: RenderSettings
    lighting: Lighting
    bark: Bark
    objects: tuple[SceneObject, ...] = ()
    box: BoxAnchor | None = None
    frames: tuple[FrameSpec, ...] = ()
    resume: bool = False

    def __post_init__(self):
        _set(self, "out_dir", str(self.out_dir))
        _set(self, "objects", tuple(self.objects))
        _set(self, "frames", tuple(self.frames))

    def updated(self, **changes) -> RenderJob:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return plain(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    @classmethod
    def from_dict(cls, d: dict, where: str = "render job") -> RenderJob:
        try:
            if d.get("job_version") != JOB_VERSION:
                raise InputError(f"job_version: this orchardgen reads version {JOB_VERSION},"
                                 f" got {d.get('job_version')!r}")
            objects = []
            for i, o in enumerate(d["objects"]):
                try:
                    objects.append(object_from_dict(o))
                except (InputError, KeyError, TypeError, ValueError) as exc:
                    raise InputError(f"objects[{i}]: {exc}") from None
            return cls(
                job_version=d["job_version"], orchardgen_version=d["orchardgen_version"], out_dir=d["out_dir"],
                recipe=d["recipe"], conventions=d["conventions"], settings=RenderSettings(**d["settings"]),
                lighting=Lighting(**d["lighting"]), bark=Bark(**d["bark"]), objects=objects,
                box=None if d["box"] is None else BoxAnchor(**d["box"]),
                frames=[FrameSpec(**f) for f in d["frames"]], resume=d.get("resume", False))
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(f"{where}: not a render job ({type(exc).__name__}: {exc})") from None

    @classmethod
    def from_json(cls, text: str, where: str = "render job") -> RenderJob:
        try:
            d = json.loads(text)
        except ValueError as exc:
            raise InputError(f"{where}: not JSON ({exc})") from None
        if not isinstance(d, dict):
            raise InputError(f"{where}: not a render job (a JSON {type(d).__name__})")
        return cls.from_dict(d, where)
