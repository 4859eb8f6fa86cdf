"""The tree model ``orchardgen.tree/1``: a validated set of tapered cylinders.

A tree file is a JSON object::

    {
      "schema": "orchardgen.tree/1",
      "tree_id": "envy_7_000",            # letters, digits, _ . - only (not "." or ".."; orchardgen.ids)
      "architecture": "envy",             # envy | ufo | qsm | other
      "units": "m",
      "frame": {"origin": "trunk base", "up": "+z", "row": "+x"},
      "source": {...},                    # how it was made (importer, generator, seed, ...)
      "cylinders": [
        {"id": 0, "kind": "trunk", "part": "trunk_1", "parent": null,
         "start": [x, y, z], "end": [x, y, z], "radius_start": r0, "radius_end": r1},
        ...
      ]
    }

In memory a :class:`Tree` holds the cylinders as numpy arrays (one row per cylinder), which is what
the mesh builder and the renderer consume. :func:`load` validates everything and raises
:class:`~orchardgen.errors.InputError` with a one-line message naming the file, the cylinder and the
field; :func:`dumps` writes a canonical document (same tree → same bytes).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from orchardgen import atomic
from orchardgen.ids import check as check_id
from orchardgen.errors import InputError, parse_json, read_text
from orchardgen.vocab import KIND_LABELS

SCHEMA = "orchardgen.tree/1"
ARCHITECTURES = ("envy", "ufo", "qsm", "other")
#: Cylinder kinds and their class ids in the label images (DESIGN §3).
KINDS = KIND_LABELS  # a cylinder's kind code is its label id
KIND_NAMES = {v: k for k, v in KINDS.items()}
FRAME = {"origin": "trunk base", "up": "+z", "row": "+x"}
#: Decimal places kept when writing coordinates and radii (0.1 µm).
DECIMALS = 7
#: Documented ranges (a tree is metres around its trunk base): every coordinate within ±MAX_COORD_M, every
#: radius at most MAX_RADIUS_M, cylinder ids 64-bit integers. Sizes derived from a tree (meshes, scenes, the
#: camera placement) then stay bounded; a coordinate of 1e30 is refused, not rendered.
MAX_COORD_M = 1000.0
MAX_RADIUS_M = 10.0
ID_RANGE = (-(2 ** 63), 2 ** 63 - 1)


@dataclass
class Tree:
    """A tree as arrays. ``parent`` holds row indices (-1 for none), not ids."""

    tree_id: str
    architecture: str
    ids: np.ndarray  # (n,) int64
    kind: np.ndarray  # (n,) uint8, values of KINDS
    part: list[str]
    parent: np.ndarray  # (n,) int64 row index or -1
    start: np.ndarray  # (n, 3) float64
    end: np.ndarray  # (n, 3) float64
    radius_start: np.ndarray  # (n,) float64
    radius_end: np.ndarray  # (n,) float64
    source: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @property
    def lengths(self) -> np.ndarray:
        return np.linalg.norm(self.end - self.start, axis=1)

    def select(self, kind: str) -> np.ndarray:
        """Boolean row mask of the cylinders of one kind."""
        return self.kind == KINDS[kind]

    def info(self) -> dict:
        """Summary figures: counts and lengths by kind, height, bounding box."""
        pts = np.concatenate([self.start, self.end])
        lengths = self.lengths
        counts = {k: int(np.count_nonzero(self.kind == c)) for k, c in KINDS.items()}
        by_kind = {k: round(float(lengths[self.kind == c].sum()), 4) for k, c in KINDS.items()}
        # Bounding box of the surfaces: endpoints grown by the larger radius.
        r = np.concatenate([self.radius_start, self.radius_end])[:, None]
        lo, hi = (pts - r).min(axis=0), (pts + r).max(axis=0)
        return {
            "tree_id": self.tree_id,
            "architecture": self.architecture,
            "cylinders": len(self),
            "counts": counts,
            "height_m": round(float(hi[2]), 4),
            "bbox_min_m": [round(float(v), 4) for v in lo],
            "bbox_max_m": [round(float(v), 4) for v in hi],
            "total_length_m": round(float(lengths.sum()), 4),
            "length_by_kind_m": by_kind,
        }


# ----------------------------------------------------------------------------------------- building


def from_records(tree_id: str, architecture: str, records: list[dict], source: dict,
                 origin: str = "<memory>") -> Tree:
    """Build and validate a :class:`Tree` from cylinder dicts (as in the JSON document)."""
    doc = {
        "schema": SCHEMA,
        "tree_id": tree_id,
        "architecture": architecture,
        "units": "m",
        "frame": dict(FRAME),
        "source": source,
        "cylinders": records,
    }
    return from_document(doc, origin)


def from_arrays(tree_id: str, architecture: str, *, kind, part, parent, start, end,
                radius_start, radius_end, source: dict, origin: str = "<memory>") -> Tree:
    """Build a tree from arrays (ids are the row numbers), rounded as it will be written, validated."""
    n = len(part)
    start = np.round(np.asarray(start, dtype=np.float64).reshape(n, 3), DECIMALS)
    end = np.round(np.asarray(end, dtype=np.float64).reshape(n, 3), DECIMALS)
    r0 = np.round(np.asarray(radius_start, dtype=np.float64).reshape(n), DECIMALS)
    r1 = np.round(np.asarray(radius_end, dtype=np.float64).reshape(n), DECIMALS)
    kind = np.asarray(kind, dtype=np.uint8).reshape(n)
    parent = np.asarray(parent, dtype=np.int64).reshape(n)
    records = [
        {
            "id": i,
            "kind": KIND_NAMES[int(kind[i])],
            "part": part[i],
            "parent": None if parent[i] < 0 else int(parent[i]),
            "start": start[i].tolist(),
            "end": end[i].tolist(),
            "radius_start": float(r0[i]),
            "radius_end": float(r1[i]),
        }
        for i in range(n)
    ]
    return from_records(tree_id, architecture, records, source, origin)


# ----------------------------------------------------------------------------------------- validation


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _describe(v) -> str:
    if isinstance(v, str):
        s = json.dumps(v)
        return s if len(s) <= 40 else s[:37] + '..."'
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, dict)):
        return f"{'an array' if isinstance(v, list) else 'an object'} of length {len(v)}"
    return repr(v)


def _finite_number(path, fld: str, v) -> float:
    if not _is_number(v):
        raise InputError(f"{path}: {fld}: must be a number, got {_describe(v)}")
    x = float(v)
    if not math.isfinite(x):
        raise InputError(f"{path}: {fld}: must be finite, got {_describe(v)}")
    return x


def _vector3(path, fld: str, v) -> list[float]:
    if not isinstance(v, list):
        raise InputError(f"{path}: {fld}: must be an array of 3 numbers, got {_describe(v)}")
    if len(v) != 3:
        raise InputError(f"{path}: {fld}: must have 3 components, got {len(v)}")
    out = [_finite_number(path, f"{fld}[{i}]", x) for i, x in enumerate(v)]
    for i, x in enumerate(out):
        if abs(x) > MAX_COORD_M:
            raise InputError(f"{path}: {fld}[{i}]: must be within ±{MAX_COORD_M:g} m of the trunk base, got {x:g}")
    return out


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def from_document(doc, path="<memory>") -> Tree:
    """Validate a parsed JSON document and return the :class:`Tree`."""
    if not isinstance(doc, dict):
        kind = "an array" if isinstance(doc, list) else type(doc).__name__
        raise InputError(f"{path}: document must be a JSON object, got {kind}")
    for key in ("schema", "tree_id", "architecture", "units", "frame", "source", "cylinders"):
        if key not in doc:
            raise InputError(f"{path}: {key}: missing")
    if doc["schema"] != SCHEMA:
        raise InputError(f"{path}: schema: expected {SCHEMA!r}, got {_describe(doc['schema'])}")
    tree_id = check_id("tree", doc["tree_id"], f"{path}: tree_id")
    if doc["architecture"] not in ARCHITECTURES:
        raise InputError(f"{path}: architecture: must be one of {', '.join(ARCHITECTURES)},"
                         f" got {_describe(doc['architecture'])}")
    if doc["units"] != "m":
        raise InputError(f"{path}: units: must be \"m\", got {_describe(doc['units'])}")
    for key in ("frame", "source"):
        if not isinstance(doc[key], dict):
            raise InputError(f"{path}: {key}: must be an object, got {_describe(doc[key])}")
        hit = atomic.non_finite(doc[key], key)  # written again with the tree (JSON has no NaN)
        if hit:
            raise InputError(f"{path}: {hit[0]}: must be a finite number, got {hit[1]}")
    cyls = doc["cylinders"]
    if not isinstance(cyls, list):
        raise InputError(f"{path}: cylinders: must be an array, got {_describe(cyls)}")
    if not cyls:
        raise InputError(f"{path}: cylinders: must not be empty")

    fast = _cylinders_checked(cyls)
    if fast is not None:
        ids, kind, parts, parent, start, end, r0, r1 = fast
        return Tree(tree_id=tree_id, architecture=doc["architecture"], ids=ids, kind=kind, part=parts,
                    parent=parent, start=start, end=end, radius_start=r0, radius_end=r1, source=doc["source"])
    # Something is wrong (or unusual): the cylinders are checked one by one, the first problem named.
    n = len(cyls)
    ids = np.empty(n, dtype=np.int64)
    kind = np.empty(n, dtype=np.uint8)
    parent_ids: list[int | None] = []
    parts: list[str] = []
    start = np.empty((n, 3))
    end = np.empty((n, 3))
    r0 = np.empty(n)
    r1 = np.empty(n)
    index_of: dict[int, int] = {}
    for i, c in enumerate(cyls):
        at = f"cylinders[{i}]"
        if not isinstance(c, dict):
            raise InputError(f"{path}: {at}: must be an object, got {_describe(c)}")
        for key in ("id", "kind", "part", "parent", "start", "end", "radius_start", "radius_end"):
            if key not in c:
                raise InputError(f"{path}: {at}.{key}: missing")
        if not _is_int(c["id"]):
            raise InputError(f"{path}: {at}.id: must be an integer, got {_describe(c['id'])}")
        if not ID_RANGE[0] <= c["id"] <= ID_RANGE[1]:
            raise InputError(f"{path}: {at}.id: must be an integer within 64 bits, got {_describe(c['id'])}"[:300])
        if c["id"] in index_of:
            raise InputError(f"{path}: {at}.id: duplicate id {c['id']} (also cylinders[{index_of[c['id']]}])")
        index_of[c["id"]] = i
        ids[i] = c["id"]
        if c["kind"] not in KINDS:
            raise InputError(f"{path}: {at}.kind: must be one of {', '.join(KINDS)}, got {_describe(c['kind'])}")
        kind[i] = KINDS[c["kind"]]
        if not isinstance(c["part"], str):
            raise InputError(f"{path}: {at}.part: must be a string, got {_describe(c['part'])}")
        parts.append(c["part"])
        p = c["parent"]
        if p is not None and (not _is_int(p) or not ID_RANGE[0] <= p <= ID_RANGE[1]):
            raise InputError(f"{path}: {at}.parent: must be a cylinder id or null, got {_describe(p)}")
        parent_ids.append(p)
        start[i] = _vector3(path, f"{at}.start", c["start"])
        end[i] = _vector3(path, f"{at}.end", c["end"])
        for key, arr in (("radius_start", r0), ("radius_end", r1)):
            r = _finite_number(path, f"{at}.{key}", c[key])
            if r <= 0:
                raise InputError(f"{path}: {at}.{key}: must be > 0, got {_describe(c[key])}")
            if r > MAX_RADIUS_M:
                raise InputError(f"{path}: {at}.{key}: must be <= {MAX_RADIUS_M:g} m, got {_describe(c[key])}")
            arr[i] = r
        length = float(np.linalg.norm(end[i] - start[i]))
        if not length > 0:
            raise InputError(f"{path}: {at}: zero length (start equals end)")

    parent = np.full(n, -1, dtype=np.int64)
    for i, p in enumerate(parent_ids):
        if p is None:
            continue
        if p not in index_of:
            raise InputError(f"{path}: cylinders[{i}].parent: no cylinder has id {p}")
        if index_of[p] == i:
            raise InputError(f"{path}: cylinders[{i}].parent: a cylinder cannot be its own parent")
        parent[i] = index_of[p]
    _check_acyclic(path, parent)
    if not np.any(kind == KINDS["trunk"]):
        raise InputError(f"{path}: cylinders: the tree has no trunk cylinder")

    return Tree(tree_id=tree_id, architecture=doc["architecture"], ids=ids, kind=kind, part=parts,
                parent=parent, start=start, end=end, radius_start=r0, radius_end=r1,
                source=doc["source"])


_CYLINDER_KEYS = ("id", "kind", "part", "parent", "start", "end", "radius_start", "radius_end")


def _cylinders_checked(cyls: list):
    """The arrays :func:`from_document` makes of a cylinder list, when every check it makes there passes here,
    on whole columns (about 5x faster for a tree file); None when one fails or a value is of an unusual type
    (an int subclass, say), and the one-by-one checks then decide."""
    try:
        cols = list(zip(*[[c[k] for k in _CYLINDER_KEYS] for c in cyls]))
    except (TypeError, KeyError):
        return None
    ids, kinds, parts, parents, starts, ends, r0s, r1s = cols
    n = len(ids)
    number = (int, float)
    if not (all(type(i) is int for i in ids) and all(type(k) is str and k in KINDS for k in kinds)
            and all(type(p) is str for p in parts) and all(p is None or type(p) is int for p in parents)
            and all(type(v) is list and len(v) == 3 and type(v[0]) in number and type(v[1]) in number
                    and type(v[2]) in number for vs in (starts, ends) for v in vs)
            and all(type(r) in number for rs in (r0s, r1s) for r in rs)):
        return None
    index_of = {i: row for row, i in enumerate(ids)}
    if len(index_of) != n or not all(p is None or p in index_of for p in parents):
        return None
    try:
        start, end = np.array(starts, dtype=np.float64), np.array(ends, dtype=np.float64)
        r0, r1 = np.array(r0s, dtype=np.float64), np.array(r1s, dtype=np.float64)
        id_array = np.array(ids, dtype=np.int64)
    except OverflowError:
        return None
    parent = np.array([-1 if p is None else index_of[p] for p in parents], dtype=np.int64)
    kind = np.array([KINDS[k] for k in kinds], dtype=np.uint8)
    if not (np.isfinite(start).all() and np.isfinite(end).all() and np.isfinite(r0).all() and np.isfinite(r1).all()
            and (np.abs(start) <= MAX_COORD_M).all() and (np.abs(end) <= MAX_COORD_M).all()
            and (r0 > 0).all() and (r1 > 0).all() and (r0 <= MAX_RADIUS_M).all() and (r1 <= MAX_RADIUS_M).all() and (np.sqrt(np.add.reduce((end - start) ** 2, axis=1)) > 0).all()
            and not (parent == np.arange(n)).any() and (kind == KINDS["trunk"]).any()):
        return None
    if not (parent < np.arange(n)).all():  # else every chain of parents descends: no cycle
        try:
            _check_acyclic("<memory>", parent)
        except InputError:
            return None
    return id_array, kind, list(parts), parent, start, end, r0, r1


def _check_acyclic(path, parent: np.ndarray) -> None:
    """Raise if following parents from any cylinder comes back to it."""
    n = parent.shape[0]
    state = np.zeros(n, dtype=np.uint8)  # 0 unvisited, 1 on current walk, 2 known good
    for i in range(n):
        walk = []
        j = i
        while j >= 0 and state[j] == 0:
            state[j] = 1
            walk.append(j)
            j = int(parent[j])
        if j >= 0 and state[j] == 1:
            raise InputError(f"{path}: cylinders[{j}].parent: parent chain forms a cycle")
        state[walk] = 2


# ----------------------------------------------------------------------------------------- file I/O


def loads(text: str, path="<memory>") -> Tree:
    return from_document(parse_json(text, path), path)


def load(path) -> Tree:
    """Read and validate a tree file."""
    return loads(read_text(path, "a tree JSON file"), path)


def _num(x: float) -> float | int:
    return round(float(x), DECIMALS)


def to_document_header(tree: Tree) -> dict:
    """The document of :func:`to_document` without its cylinders."""
    return {"schema": SCHEMA, "tree_id": tree.tree_id, "architecture": tree.architecture, "units": "m",
            "frame": dict(FRAME), "source": tree.source}


def to_document(tree: Tree) -> dict:
    ids = tree.ids
    return {
        **to_document_header(tree),
        "cylinders": [
            {
                "id": int(ids[i]),
                "kind": KIND_NAMES[int(tree.kind[i])],
                "part": tree.part[i],
                "parent": None if tree.parent[i] < 0 else int(ids[tree.parent[i]]),
                "start": [_num(v) for v in tree.start[i]],
                "end": [_num(v) for v in tree.end[i]],
                "radius_start": _num(tree.radius_start[i]),
                "radius_end": _num(tree.radius_end[i]),
            }
            for i in range(len(tree))
        ],
    }


def dumps(tree: Tree) -> str:
    """Canonical JSON text: header keys indented, one cylinder per line, trailing newline. Each cylinder's
    line is what ``json.dumps`` makes of its record in :func:`to_document` (floats as ``repr``), written
    directly (one format per line, not one encoder call per record)."""
    doc = to_document_header(tree)
    head = atomic.dumps(doc, f"tree {tree.tree_id}", indent=2, sort_keys=False)
    ids = tree.ids.tolist()
    parents = ["null" if p < 0 else str(ids[p]) for p in tree.parent.tolist()]
    nums = np.concatenate([tree.start, tree.end, tree.radius_start[:, None], tree.radius_end[:, None]], axis=1)
    flat = nums.ravel()
    # round(v, DECIMALS) is v itself where v is already the double nearest a multiple of 10^-DECIMALS (a tree
    # made by from_arrays, or read from a file: that is what np.round gives back unchanged) and small enough
    # (|v| < 1e6) that no two such multiples share a double: only the others are rounded one by one.
    done = (np.round(flat, DECIMALS) == flat) & (np.abs(flat) < 1e6)
    flat = flat.tolist()
    if not done.all():
        for k in np.flatnonzero(~done).tolist():
            flat[k] = round(flat[k], DECIMALS)
    # Every number as json.dumps writes it (its repr), all in one call: "[a, b, ...]" split at ", ".
    flat = json.dumps(flat, allow_nan=False)[1:-1].split(", ")
    nums = [flat[k:k + 8] for k in range(0, len(flat), 8)]
    names = {}
    lines = []
    for i, (k, part, par, v) in enumerate(zip(tree.kind.tolist(), tree.part, parents, nums)):
        name = names.get(part)
        if name is None:
            name = names[part] = json.dumps(part)
        lines.append(f'    {{"id": {ids[i]}, "kind": "{KIND_NAMES[k]}", "part": {name}, "parent": {par}, "start": [{v[0]},'
                     f' {v[1]}, {v[2]}], "end": [{v[3]}, {v[4]}, {v[5]}], "radius_start": {v[6]}, "radius_end": {v[7]}}}')
    return head[:-2] + ',\n  "cylinders": [\n' + ",\n".join(lines) + "\n  ]\n}\n"


def save(tree: Tree, path) -> None:
    """Write a tree file atomically."""
    atomic.write_text(path, dumps(tree))
