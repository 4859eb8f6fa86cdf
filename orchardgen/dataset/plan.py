"""The plan: a dataset recipe resolved into trees (copied to ``DATA/trees/``), a split by tree, and
the ordered task list (``DATA/plan.json``). Planning is deterministic, so every array task of a
cluster job computes the same plan and writing it twice is harmless.

A plan is portable: it names files relative to the dataset (``trees/<tree_id>.json``) or to the dataset
recipe (the scene recipe), each with a content hash, and never an absolute path. Its identity (``sha256``)
and every task's ``config_hash`` depend on what is rendered, not on where the recipe files sit, so a
dataset copied elsewhere resumes, with its recipe copied anywhere too.

Planning checks everything before anything is written (:func:`resolve` is pure): the trees, the split, the
neighbour trees (a dataset tree standing beside trees of another split would leak its geometry across the
split) and every task's cameras (:func:`orchardgen.scene.job.cameras`). :func:`write_plan` then refuses a
different plan already in the directory before it writes the trees and the plan."""

from __future__ import annotations

import functools
import hashlib
import json
import os
from dataclasses import replace
from pathlib import Path

from orchardgen import atomic, ids
from orchardgen.dataset import fields
from orchardgen.dataset import recipe as drecipes
from orchardgen.errors import InputError
from orchardgen.parallel import Workers
from orchardgen.scene.job import cpu_threads
from orchardgen.scene.shots import expand
from orchardgen.trees import model
from orchardgen.trees.procedural import generate

PLAN_SCHEMA = "orchardgen.plan/1"


#: Planning spreads tree generation and camera checks over worker processes (at most this many, at most the
#: CPUs this process may use) when there are at least this many trees or tasks; fewer stay in-process.
MAX_WORKERS = 8
PARALLEL_TREES = 16
PARALLEL_TASKS = 256


def workers(limit: int = MAX_WORKERS) -> int:
    """Worker processes for the dataset's CPU-bound passes (plan, validate): the CPUs this process may use
    (``SLURM_CPUS_PER_TASK`` or its affinity), at most ``limit``."""
    return max(1, min(cpu_threads(), limit))


def _ordered_map(fn, items: list, parallel: bool):
    """``fn`` over ``items``, results (or the first exception) in order, as :func:`map` gives them (lazily);
    with ``parallel`` and more than one CPU, in forked worker processes, a few chunks of items each."""
    n = workers() if parallel else 1
    with Workers(n, start="fork") as pool:
        yield from pool.imap(fn, items, chunksize=max(1, len(items) // (4 * n)))


def _tree_text(source) -> tuple[str, str]:
    """(tree_id, canonical JSON text) of a tree file (a path) or a generate spec ((arch, seed, index))."""
    tree = model.load(source) if isinstance(source, str) else generate(*source)
    return tree.tree_id, model.dumps(tree)


def _resolve_trees(recipe: drecipes.DatasetRecipe) -> dict[str, str]:
    """tree_id → canonical JSON text, from files, globs and generate specs (in that order; many trees are
    loaded or generated in worker processes, the results taken in the same order)."""
    sources = [(f, f) for f in recipe.tree_files]
    sources += [((g.arch, g.seed, g.start_index + i), f"generate {g.arch} seed {g.seed}")
                for g in recipe.generate for i in range(g.count)]
    trees: dict[str, str] = {}
    origin: dict[str, str] = {}
    done = _ordered_map(_tree_text, [s for s, _ in sources], parallel=len(sources) >= PARALLEL_TREES)
    for (_, where), (tid, text) in zip(sources, done):
        if tid in trees:
            raise InputError(f"{recipe.path}: trees: tree_id {tid!r} comes twice ({origin[tid]} and {where})")
        trees[tid] = text
        origin[tid] = where
    return trees


def scene_identity(scene) -> str:
    """sha256 of what a scene recipe renders, wherever its files sit: the resolved recipe without its own
    path, each neighbour tree named by the sha256 of its canonical JSON instead of its path."""
    nb = scene.neighbours
    hashes = tuple("sha256:" + hashlib.sha256(model.dumps(model.load(p)).encode()).hexdigest() for p in nb.trees)
    return replace(scene, neighbours=replace(nb, trees=hashes)).digest()


def _geometry_key(text: str) -> str:
    """sha256 of a tree's content (its canonical JSON text) without its name and provenance (tree_id,
    source): a renamed copy of a tree has the same key."""
    doc = json.loads(text)
    for k in ("tree_id", "source"):
        doc.pop(k, None)
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _check_neighbours(recipe: drecipes.DatasetRecipe, scene, trees: dict, split: dict[str, str]) -> None:
    """A neighbour tree that is one of the dataset's trees (same tree_id, or the same geometry) stands beside
    every tree of the dataset: it must not be in another split than any of them. ``trees``: tree_id →
    canonical text."""
    by_geometry = None  # made when a neighbour is not a dataset tree by name
    for i, npath in enumerate(scene.neighbours.trees):
        nb = model.load(npath)
        if nb.tree_id in trees:
            tid = nb.tree_id
        else:
            if by_geometry is None:
                by_geometry = {_geometry_key(text): tid for tid, text in sorted(trees.items())}
            tid = by_geometry.get(_geometry_key(model.dumps(nb)))
        if tid is None:
            continue  # not a dataset tree: any split may see it
        others = sorted(t for t in trees if split[t] != split[tid])
        if others:
            raise InputError(
                f"{recipe.path}: scene {scene.path}: neighbours.trees[{i}] ({npath}) is the dataset's tree {tid!r}"
                f" of split {split[tid]!r} and would stand beside tree {others[0]!r} of split {split[others[0]]!r}"
                " (its geometry would leak across the split); use a tree outside the dataset as a neighbour")


def _task_cameras(scene, cs, seed: int, lenses) -> int:
    """Expand and check one task's cameras (nothing renders a bad pose or lens); returns the frame count."""
    from orchardgen.scene import job as jobs

    return len(jobs.cameras(scene, cs, seed, lenses))


def _set_task_cameras(scene, sets: dict, lenses: dict, item: tuple[str, int]) -> int:
    """:func:`_task_cameras` of (camera set, seed)."""
    cs, seed = item
    return _task_cameras(scene, sets[cs], seed, lenses[cs])


def _frame_counts(scene, sets: dict, lenses: dict, items: list[tuple[str, int]]) -> list[int]:
    """Every task's cameras expanded and checked (:func:`_task_cameras`), in task order: the frame counts, or
    the first task's error. Many tasks are checked in worker processes."""
    return list(_ordered_map(functools.partial(_set_task_cameras, scene, sets, lenses), items,
                             parallel=len(items) >= PARALLEL_TASKS))


def resolve(recipe: drecipes.DatasetRecipe) -> tuple[dict, dict[str, str]]:
    """The plan (not written) and the canonical JSON text of each tree (tree_id → text). Checks the
    trees, the split, the neighbour trees and every task's cameras; writes nothing."""
    from orchardgen.scene import job as jobs

    scene, render = drecipes.scene_and_settings(recipe)
    scene_sha = scene_identity(scene)
    trees = _resolve_trees(recipe)
    split = drecipes.assign_splits(sorted(trees), recipe)
    _check_neighbours(recipe, scene, trees, split)
    sets = {cs: drecipes.camera_set_for(scene, cs, recipe) for cs in recipe.camera_sets}
    lenses = {cs: jobs.lenses_of(scene, sets[cs]) for cs in recipe.camera_sets}  # once per camera set
    keys = [(tid, material, cs, drecipes.task_seed(recipe.seed, tid, material, cs))
            for tid in sorted(trees) for material in recipe.materials for cs in recipe.camera_sets]
    counts = _frame_counts(scene, sets, lenses, [(cs, seed) for _, _, cs, seed in keys])
    tasks = []
    tree_sha = {tid: hashlib.sha256(text.encode()).hexdigest() for tid, text in trees.items()}
    for (tid, material, cs, seed), frames in zip(keys, counts):
        task = {
            "index": len(tasks),
            "task_id": f"{tid}.{material}.{cs}",
            "tree_id": tid,
            "tree_file": f"trees/{tid}.json",
            "tree_sha256": tree_sha[tid],
            "material": material,
            "camera_set": cs,
            "split": split[tid],
            "seed": seed,
            "frames": frames,
        }
        task["config_hash"] = drecipes.config_hash(task, scene_sha, render)
        tasks.append(task)
    by_split: dict[str, list[str]] = {}
    for tid in sorted(trees):
        by_split.setdefault(split[tid], []).append(tid)
    # What the readers select by (derived from the scene, so not part of the plan's identity): the tree
    # kinds rendered and, per camera set, each shot's camera position, number of views and view names.
    info = {"tree_kinds": list(scene.tree.kinds), "camera_sets": {}}
    for cs in recipe.camera_sets:
        shots: dict[int, list] = {}
        for v in expand(sets[cs], 0, lenses[cs]):
            shots.setdefault(v.shot, [v.position, []])[1].append(str(v.view))
        info["camera_sets"][cs] = {"positions": [shots[k][0] for k in sorted(shots)],
                                   "views": [len(shots[k][1]) for k in sorted(shots)],
                                   "view_names": [shots[k][1] for k in sorted(shots)]}
    doc = {
        "schema": PLAN_SCHEMA,
        "name": recipe.name,
        # The recipe by file name and content (for the record only: not part of the identity).
        "recipe": {"file": Path(recipe.path).name, "sha256": hashlib.sha256(Path(recipe.path).read_bytes()).hexdigest()},
        # The scene recipe relative to the dataset recipe; its identity is the content hash.
        "scene": {"path": os.path.relpath(recipe.scene, Path(recipe.path).parent), "sha256": scene_sha,
                  "name": scene.name},
        "render": render,
        "seed": recipe.seed,
        "splits": by_split,
        "tasks": tasks,
        "totals": {"tasks": len(tasks), "frames": sum(t["frames"] for t in tasks), "trees": len(trees)},
        "scene_info": info,
    }
    doc["sha256"] = plan_identity(doc)
    return doc, dict(sorted(trees.items()))


def make_plan(recipe: drecipes.DatasetRecipe, data_dir=None) -> dict:
    """The plan of a recipe (:func:`resolve`), not written; ``data_dir`` is not touched (planning writes
    nothing: :func:`write_plan` does)."""
    return resolve(recipe)[0]


def plan_identity(doc: dict) -> str:
    """sha256 of a plan without the records of where its recipes sat (``recipe``, the scene's ``path``) and
    what is derived from the scene recipe (``scene_info``: its content hash is part of the identity)."""
    ident = {k: v for k, v in doc.items() if k not in ("recipe", "sha256", "scene_info")}
    ident["scene"] = {k: v for k, v in doc["scene"].items() if k != "path"}
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()


def plan_path(data_dir) -> Path:
    return Path(data_dir) / "plan.json"


def check_plan(plan: dict, data_dir) -> None:
    """Refuse a directory that holds a plan made from a different recipe (writes nothing)."""
    p = plan_path(data_dir)
    if p.exists():
        old = load_plan(data_dir)
        if old.get("sha256") != plan["sha256"]:
            was = old.get("recipe")
            was = was.get("file") if isinstance(was, dict) else was
            raise InputError(f"--out: {data_dir} holds a plan made from a different recipe or settings"
                             f" ({was}), or by an older orchardgen; use another --out or delete {p}")


def write_plan(plan: dict, data_dir, trees: dict[str, str] | None = None) -> None:
    """Write the trees (``tree_id`` → canonical text) to DATA/trees/ and then DATA/plan.json, after
    refusing a plan made from a different recipe (:func:`check_plan`): a refusal writes nothing. A
    ``dataset.json`` made under another plan no longer describes what will be built and is removed."""
    check_plan(plan, data_dir)
    data = Path(data_dir)
    with atomic.dir_lock(data / ".locks" / "dataset.lock"):  # their temp files are not a killed run's
        for tid, text in sorted((trees or {}).items()):
            target = tree_path(data, {"tree_id": tid})
            if not target.is_file() or target.read_text() != text:
                atomic.write_text(target, text)
        p = plan_path(data_dir)
        if not p.exists():
            atomic.write_json(p, plan)
    man = data / "dataset.json"
    try:
        stale = json.loads(man.read_text()).get("plan_sha256") != plan["sha256"]
    except (OSError, ValueError, AttributeError):
        stale = False  # absent, or damaged: validate and finalize say so
    if stale:
        man.unlink(missing_ok=True)


def tree_path(data_dir, task: dict) -> Path:
    """``DATA/trees/<tree_id>.json`` of a task (the plan's ``tree_file``), the id checked on its way in."""
    return ids.join(Path(data_dir) / "trees", "tree", task["tree_id"], ".json", where="tree_id")


def load_plan(data_dir) -> dict:
    """``DATA/plan.json``, its shape checked: a damaged plan (not UTF-8 or JSON, a folder, a field of the wrong
    type, an id that could leave its folder, content that does not match its ``sha256``) is a one-line
    :class:`InputError` naming the file and the field."""
    p = plan_path(data_dir)
    if not p.exists() and not p.is_symlink():
        raise InputError(f"{data_dir}: no plan.json (not an orchardgen dataset directory?)")
    doc = fields.read_object(p, "a dataset plan")
    if doc.get("schema") != PLAN_SCHEMA:
        raise InputError(f"{p}: schema: expected {PLAN_SCHEMA!r}, got {doc.get('schema')!r}"[:300])
    fields.string(fields.get(doc, "name", p), p, "name")
    scene = fields.obj(fields.get(doc, "scene", p), p, "scene")
    fields.string(fields.get(scene, "path", p, "scene.path"), p, "scene.path")
    fields.sha256(fields.get(scene, "sha256", p, "scene.sha256"), p, "scene.sha256")
    render = fields.obj(fields.get(doc, "render", p), p, "render")
    fields.integer(fields.get(render, "samples", p, "render.samples"), p, "render.samples", lo=1)
    res = render.get("resolution")
    if res is not None and not (isinstance(res, list) and len(res) == 2
                                and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in res)):
        raise InputError(f"{p}: render.resolution: must be null or [width, height], got {res!r}"[:300])
    fields.splits(fields.get(doc, "splits", p), p)
    tasks = fields.array(fields.get(doc, "tasks", p), p, "tasks")
    for i, t in enumerate(tasks):
        where = f"tasks[{i}]"
        fields.obj(t, p, where)
        fields.task_id(t, p, where)
        fields.ident("split", fields.get(t, "split", p, f"{where}.split"), p, f"{where}.split")
        if fields.get(t, "index", p, f"{where}.index") != i:
            raise InputError(f"{p}: {where}.index: must be {i}, got {t['index']!r}"[:300])
        if fields.get(t, "tree_file", p, f"{where}.tree_file") != f"trees/{t['tree_id']}.json":
            raise InputError(f"{p}: {where}.tree_file: must be 'trees/{t['tree_id']}.json', got {t['tree_file']!r}"[:300])
        fields.count(fields.get(t, "frames", p, f"{where}.frames"), p, f"{where}.frames")
        fields.integer(fields.get(t, "seed", p, f"{where}.seed"), p, f"{where}.seed")
        fields.string(fields.get(t, "config_hash", p, f"{where}.config_hash"), p, f"{where}.config_hash")
    fields.obj(fields.get(doc, "totals", p), p, "totals")
    fields.sha256(fields.get(doc, "sha256", p), p, "sha256")
    try:
        same = plan_identity(doc) == doc["sha256"]
    except (TypeError, ValueError):  # a value JSON cannot hash (cannot happen for a parsed file)
        same = False
    if not same:
        raise InputError(f"{p}: sha256: does not match the plan's content (edited, damaged, or made by an older"
                         f" orchardgen); delete {p} to plan again")
    return doc


def select(tasks: list[dict], task_index: int, num_tasks: int) -> list[dict]:
    """Array task ``i`` of ``N`` runs the planned tasks i, i+N, i+2N, …"""
    if num_tasks < 1:
        raise InputError(f"--num-tasks: must be >= 1, got {num_tasks}")
    if not 0 <= task_index < num_tasks:
        raise InputError(f"--task-index: must be in 0..{num_tasks - 1}, got {task_index}")
    return tasks[task_index::num_tasks]
