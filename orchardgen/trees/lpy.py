"""Importer for the lab's L-Py tree metadata (``<tree>_metadata.json``, DESIGN §4).

The rules, in the order they are applied:

* **Kinds** come from the part-name prefix: ``trunk_`` → trunk, ``branch_`` / ``nontrunk_`` (Envy) /
  ``tertiarybranch_`` (UFO) → branch, ``spur_`` → spur. The original part name is kept in ``part``.
  Any other prefix is an error naming the part (nothing is dropped silently).
* **Trunk** is the part named by ``hierarchy["root"][0]`` (its name varies: ``trunk_1``, ``trunk_85``).
* **Order within a part**: the records of a part, in file order, form the chain from the part's
  ``branch_locations`` start to its end (reversed if the last centroid is nearer the start).
* **Axis**: the recorded ``orientation`` (a PCA direction, arbitrary sign) is flipped to point along the
  chain, from parent to child. Where it disagrees with the chain tangent by more than 45° the record
  was a cylinder wider than it is long, whose PCA axis is radial (every UFO trunk cylinder, and the
  first record of many parts): the axis is then the chain tangent, the length is the centroid step,
  and the radius is half the recorded ``length`` (the recorded length is the diameter).
  Cylinders are centred on their recorded centroid. Taper is not recorded: radius_start = radius_end.
* **Root collar**: the record keyed ``(0, 0, 0)`` (a flared collar that PCA got wrong, a fat
  near-horizontal log) is not imported; in its place the trunk gets one upright cylinder from the
  trunk part's start point to the start of the next trunk cylinder, with that cylinder's radius. If
  that gap is under 1 mm, no cylinder replaces it.
* **Parents**: within a part, each cylinder's parent is the previous one. A part's first cylinder hangs
  from the cylinder of its parent part (from ``hierarchy``; parts without cylinders are skipped up to
  their own parent) whose axis segment is nearest to its start point.
* **Frame**: the trunk part's start point becomes the origin (it is the origin in the lab's files).
* Hierarchy parts that have no cylinders are reported as warnings.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from orchardgen.camera import norm3  # (lengths the same on every machine)
from orchardgen.errors import InputError, parse_json, read_text
from orchardgen.trees.model import KINDS, Tree, from_arrays

PREFIX_KIND = {
    "trunk": "trunk",
    "branch": "branch",
    "nontrunk": "branch",
    "tertiarybranch": "branch",
    "spur": "spur",
}
COLLAR_KEY = "(0, 0, 0)"
#: |cos| between recorded orientation and chain tangent below which the orientation is radial.
DISAGREE_COS = math.cos(math.radians(45.0))
_KEY_RE = re.compile(r"^\(\s*-?\d+\s*,\s*-?\d+\s*,\s*-?\d+\s*\)$")


@dataclass
class ImportResult:
    tree: Tree
    warnings: list[str]
    repaired_axes: int
    collar: str  # what happened to the root collar


def _kind_of(path, part: str) -> str:
    """The kind of the known prefix the part's name starts with (``spur_1_2`` and ``spur_n3`` are spurs);
    whatever follows the prefix is an id."""
    for prefix in sorted(PREFIX_KIND, key=len, reverse=True):
        if part == prefix or part.startswith(prefix + "_"):
            return PREFIX_KIND[prefix]
    raise InputError(f"{path}: cylinder_data: part {part!r}: unknown part prefix {part.split('_', 1)[0]!r}"
                     f" (known: {', '.join(PREFIX_KIND)})")


def _vec(path, where: str, v) -> np.ndarray:
    if not isinstance(v, list) or len(v) != 3 or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
        raise InputError(f"{path}: {where}: must be 3 finite numbers, got {json.dumps(v)[:60]}")
    return np.asarray(v, dtype=np.float64)


def _pos(path, where: str, v) -> float:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
        raise InputError(f"{path}: {where}: must be a finite number > 0, got {json.dumps(v)[:60]}")
    return float(v)


def _read(path) -> dict:
    doc = parse_json(read_text(path, "an L-Py metadata JSON file"), path)
    if not isinstance(doc, dict):
        raise InputError(f"{path}: document must be a JSON object")
    for key in ("hierarchy", "branch_locations", "cylinder_data"):
        if key not in doc:
            raise InputError(f"{path}: {key}: missing (not an L-Py tree metadata file?)")
        if not isinstance(doc[key], dict):
            raise InputError(f"{path}: {key}: must be an object")
    for part, loc in doc["branch_locations"].items():
        if not isinstance(loc, dict):
            raise InputError(f"{path}: branch_locations.{part}: must be an object with start and end,"
                             f" got {json.dumps(loc)[:60]}"[:300])
    seed = doc.get("seed_value")
    if isinstance(seed, bool) or not (seed is None or isinstance(seed, (int, str))
                                      or (isinstance(seed, float) and math.isfinite(seed))):
        raise InputError(f"{path}: seed_value: must be a whole number, a string or absent, got {seed!r}"[:300])
    if isinstance(seed, int) and not -(2 ** 63) <= seed < 2 ** 64:
        raise InputError(f"{path}: seed_value: must be a 64-bit integer, got {seed}"[:300])
    return doc


def _tree_id(path, doc) -> str:
    name = Path(path).name
    for suffix in (".json",):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
    if name.endswith("_metadata"):
        name = name[: -len("_metadata")]
    name = re.sub(r"[^A-Za-z0-9_.\-]", "_", name)
    return "lpy_tree" if name in ("", ".", "..") else name


def _architecture(tree_id: str, parts) -> str:
    low = tree_id.lower()
    if "ufo" in low or any(p.startswith("tertiarybranch_") for p in parts):
        return "ufo"
    if "envy" in low or any(p.startswith("nontrunk_") for p in parts):
        return "envy"
    return "other"


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from point p (3,) to each segment a[i]–b[i]."""
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-30), 0.0, 1.0)
    return np.linalg.norm(a + t[:, None] * ab - p, axis=1)


def import_lpy(path) -> ImportResult:
    """Read one L-Py metadata file and return the validated tree with its import report."""
    doc = _read(path)
    hierarchy, locations, cyl_data = doc["hierarchy"], doc["branch_locations"], doc["cylinder_data"]
    root = hierarchy.get("root")
    if not isinstance(root, list) or not root or not isinstance(root[0], str):
        raise InputError(f"{path}: hierarchy.root: must be a list naming the trunk part")
    trunk_part = root[0]
    if not trunk_part.startswith("trunk_"):
        raise InputError(f"{path}: hierarchy.root: the root part {trunk_part!r} is not a trunk_ part")

    # Group records by part, in file order.
    by_part: dict[str, list[tuple[str, dict]]] = {}
    for key, rec in cyl_data.items():
        where = f"cylinder_data[{key!r}]"
        if not isinstance(rec, dict):
            raise InputError(f"{path}: {where}: must be an object")
        for fld in ("part_name", "centroid", "radius", "length", "orientation"):
            if fld not in rec:
                raise InputError(f"{path}: {where}.{fld}: missing")
        if not isinstance(rec["part_name"], str):
            raise InputError(f"{path}: {where}.part_name: must be a string")
        by_part.setdefault(rec["part_name"], []).append((key, rec))
    if trunk_part not in by_part:
        raise InputError(f"{path}: hierarchy.root: trunk part {trunk_part!r} has no cylinders")

    # Parent part of every part, from the hierarchy.
    parent_part: dict[str, str] = {}
    for par, children in hierarchy.items():
        if par == "root":
            continue
        if not isinstance(children, list):
            raise InputError(f"{path}: hierarchy[{par!r}]: must be a list of part names")
        for ch in children:
            if not isinstance(ch, str):
                raise InputError(f"{path}: hierarchy[{par!r}]: must be a list of part names")
            if ch in parent_part and parent_part[ch] != par:
                raise InputError(f"{path}: hierarchy: part {ch!r} has two parents"
                                 f" ({parent_part[ch]!r} and {par!r})")
            parent_part[ch] = par
    named = set(hierarchy) | set(parent_part)
    named.discard("root")
    warnings = [f"{path}: part {p!r} is in the hierarchy but has no cylinders"
                for p in sorted(named - set(by_part), key=lambda s: (s.rsplit('_', 1)[0], s))]
    for p in by_part:
        if p != trunk_part and p not in parent_part:
            raise InputError(f"{path}: cylinder_data: part {p!r} is not in the hierarchy")

    origin = _vec(path, f"branch_locations[{trunk_part!r}].start",
                  locations.get(trunk_part, {}).get("start", [0.0, 0.0, 0.0]))

    # Order parts so that every parent part comes before its children (breadth first from the trunk).
    children_of: dict[str, list[str]] = {}
    for ch, par in parent_part.items():
        children_of.setdefault(par, []).append(ch)
    order, queue, seen = [], [trunk_part], {trunk_part}
    while queue:
        p = queue.pop(0)
        order.append(p)
        for ch in hierarchy.get(p, []) if isinstance(hierarchy.get(p), list) else []:
            if ch not in seen:
                seen.add(ch)
                queue.append(ch)
    missing = [p for p in by_part if p not in seen]
    if missing:
        raise InputError(f"{path}: hierarchy: part {missing[0]!r} is not reachable from the trunk"
                         " (cyclic or detached hierarchy)")

    kinds, parts, parents, starts, ends, radii = [], [], [], [], [], []
    first_row: dict[str, int] = {}
    rows_of: dict[str, list[int]] = {}
    repaired = 0
    collar = "absent"
    for part in order:
        recs = by_part.get(part)
        if not recs:
            continue
        kind = _kind_of(path, part)
        if part == trunk_part and recs[0][0] == COLLAR_KEY:
            collar_rec = recs[0][1]
            recs = recs[1:]
            collar = "dropped"
            _pos(path, f"cylinder_data[{COLLAR_KEY!r}].radius", collar_rec["radius"])
            if not recs:
                raise InputError(f"{path}: cylinder_data: the trunk has only its root collar record")
        C = np.stack([_vec(path, f"cylinder_data[{k!r}].centroid", r["centroid"]) for k, r in recs]) - origin
        O = np.stack([_vec(path, f"cylinder_data[{k!r}].orientation", r["orientation"]) for k, r in recs])
        R = np.array([_pos(path, f"cylinder_data[{k!r}].radius", r["radius"]) for k, r in recs])
        L = np.array([_pos(path, f"cylinder_data[{k!r}].length", r["length"]) for k, r in recs])
        on = np.linalg.norm(O, axis=1)
        if np.any(on < 1e-12):
            k = recs[int(np.argmin(on))][0]
            raise InputError(f"{path}: cylinder_data[{k!r}].orientation: zero vector")
        O = O / on[:, None]
        loc = locations.get(part, {}) if isinstance(locations.get(part), dict) else {}
        p_start = _vec(path, f"branch_locations[{part!r}].start", loc["start"]) - origin if "start" in loc else C[0]
        if len(C) > 1 and norm3(C[-1] - p_start) < norm3(C[0] - p_start):
            C, O, R, L = C[::-1], O[::-1], R[::-1], L[::-1]
            recs = recs[::-1]
        m = len(C)
        if m > 1:
            T = np.gradient(C, axis=0)
            steps = np.linalg.norm(np.diff(C, axis=0), axis=1)
            step = np.empty(m)
            step[0], step[-1] = steps[0], steps[-1]
            step[1:-1] = 0.5 * (steps[:-1] + steps[1:])
        else:
            p_end = (_vec(path, f"branch_locations[{part!r}].end", loc["end"]) - origin
                     if "end" in loc else C[0] + O[0])
            T = (p_end - p_start)[None, :]
            if norm3(T[0]) < 1e-12:
                T = O.copy()
            step = L.copy()
        T = T / np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-30)
        cos = (O * T).sum(1)
        agree = np.abs(cos) >= DISAGREE_COS
        axis = np.where(agree[:, None], O * np.sign(cos)[:, None], T)
        length = np.where(agree, L, step)
        radius = np.where(agree, R, L / 2.0)
        repaired += int(np.count_nonzero(~agree))
        s = C - 0.5 * length[:, None] * axis
        e = C + 0.5 * length[:, None] * axis

        base = len(kinds)
        if part == trunk_part and collar == "dropped":
            gap = norm3(s[0])
            if gap >= 1e-3:
                kinds.append(kind); parts.append(part); parents.append(-1)
                starts.append(np.zeros(3)); ends.append(s[0].copy()); radii.append(radius[0])
                collar = "replaced by an upright trunk cylinder from the trunk base"
                base = len(kinds)
        if part == trunk_part:
            first_parent = base - 1 if base > 0 else -1
        else:
            anc = parent_part[part]
            while anc not in rows_of and anc in parent_part:
                anc = parent_part[anc]
            cand = np.asarray(rows_of.get(anc, rows_of[trunk_part]))
            a = np.stack([starts[i] for i in cand])
            b = np.stack([ends[i] for i in cand])
            first_parent = int(cand[int(np.argmin(_segment_distance(s[0], a, b)))])
        for i in range(m):
            kinds.append(kind)
            parts.append(part)
            parents.append(first_parent if i == 0 else base + i - 1)
            starts.append(s[i])
            ends.append(e[i])
            radii.append(radius[i])
        first_row[part] = base
        rows_of[part] = list(range(base, base + m))

    code = np.array([KINDS[k] for k in kinds], dtype=np.uint8)
    tree_id = _tree_id(path, doc)
    source = {
        "importer": "orchardgen.trees.lpy",
        "file": Path(path).name,
        "seed": doc.get("seed_value"),
        "records": len(cyl_data),
        "repaired_axes": repaired,
        "root_collar": collar,
        "origin_offset": [float(v) for v in origin],
    }
    r = np.asarray(radii)
    tree = from_arrays(tree_id, _architecture(tree_id, by_part), kind=code, part=parts,
                       parent=np.asarray(parents), start=np.stack(starts), end=np.stack(ends),
                       radius_start=r, radius_end=r, source=source, origin=str(path))
    return ImportResult(tree=tree, warnings=warnings, repaired_axes=repaired, collar=collar)
