"""``DATA/dataset.json``: the manifest of a finished dataset (schema ``orchardgen.dataset-manifest/1``).

Written from the plan and the sidecars (no timestamps, so the same shards give the same manifest),
rewritten whenever the set of shards changes and whenever a build finds every task done. Like the plan
it holds no machine path: shards are named relative to the dataset, the scene recipe as the plan has it.
Every finalize runs :func:`orchardgen.dataset.validate.validate` on the dataset it describes, whether or not
``dataset.json`` exists or changes, and writes the manifest only when it passes (:class:`InvalidDataset`
otherwise, and a ``dataset.json`` already there is removed): nothing finalizes a dataset that validate rejects.
Every shard's sha256 is computed again; a shard whose rows were already checked is not read row by row again
only when its stamp is one this user's checker signed (:mod:`orchardgen.stamps`) for these exact bytes (the
sha256 computed now and the same unchanged file), this sidecar and these checks. ``full`` (``dataset finalize
--full``) ignores the stamps and reads every row.
"""

from __future__ import annotations

from pathlib import Path

from orchardgen import atomic, frames
from orchardgen.dataset import fields
from orchardgen.dataset import plan as plans
from orchardgen.dataset import shard as shards
from orchardgen.errors import InputError
from orchardgen.vocab import LABELS, TREE_KINDS

MANIFEST_SCHEMA = "orchardgen.dataset-manifest/1"


class InvalidDataset(Exception):
    """Validation found problems in a dataset about to be finalized (``problems``: the lines)."""

    def __init__(self, data_dir, problems: list[str]):
        super().__init__(f"{data_dir}: {len(problems)} problem(s); dataset.json not written")
        self.problems = list(problems)


def finalize(data_dir, full: bool = False) -> dict:
    """Write ``DATA/dataset.json`` from the plan and the sidecars (every task must be done), after the full
    ``dataset validate`` checks pass (shards stamped by an earlier check of the same bytes are not read row by
    row again, unless ``full``); on problems it raises :class:`InvalidDataset`, writes nothing and removes
    ``dataset.json`` (the dataset is not finalized)."""
    data = Path(data_dir)
    plan = plans.load_plan(data)
    entries = []
    versions = {}
    for t in plan["tasks"]:
        why = shards.verify_task(data, t, full=False)
        if why is not None:
            raise InputError(f"{data}: task {t['task_id']} is not done ({why}); run `orchardgen dataset build`")
        sc = shards.read_sidecar(data, t)
        for k, v in sc.get("versions", {}).items():
            versions.setdefault(k, set()).add(v)
        entries.append(entry_of(t, sc))
    by_split = {}
    for e in entries:
        s = by_split.setdefault(e["split"], {"frames": 0, "shards": 0, "bytes": 0})
        s["frames"] += e["rows"]
        s["shards"] += 1
        s["bytes"] += e["bytes"]
    doc = {
        "schema": MANIFEST_SCHEMA,
        "name": plan["name"],
        "plan_sha256": plan["sha256"],
        "conventions": frames.CONVENTIONS,
        "label_ids": LABELS,
        "shard_schema": shards.SHARD_SCHEMA,
        "scene": plan["scene"],
        "render": plan["render"],
        "splits": plan["splits"],
        # The tree kinds rendered (["trunk"]: trunk-only frames) and each camera set's shot -> position and
        # view count (for selections such as arc[0:4]); a plan made before they were recorded has neither.
        "tree_kinds": plan.get("scene_info", {}).get("tree_kinds", list(TREE_KINDS)),
        "camera_sets": plan.get("scene_info", {}).get("camera_sets"),
        "versions": {k: sorted(v) for k, v in sorted(versions.items())},
        "shards": entries,
        "totals": {"frames": sum(e["rows"] for e in entries), "shards": len(entries),
                   "bytes": sum(e["bytes"] for e in entries), "trees": plan["totals"]["trees"],
                   "by_split": by_split},
    }
    text = atomic.dumps(doc, data / "dataset.json", indent=1) + "\n"
    target = data / "dataset.json"
    from orchardgen.dataset.validate import validate

    problems = validate(data, manifest=doc, use_stamps=not full)
    if problems:  # not finalized: a manifest already there would call it finished; it goes
        target.unlink(missing_ok=True)
        raise InvalidDataset(data_dir, problems)
    try:
        same = target.read_text() == text
    except (OSError, UnicodeDecodeError):
        same = False
    if not same:
        with atomic.dir_lock(data / ".locks" / "dataset.lock"):  # its temp file is not a killed run's
            atomic.write_text(target, text)
    return doc


def entry_of(task: dict, sidecar: dict) -> dict:
    """The manifest's entry for a done task (its plan task and its sidecar)."""
    return {"path": sidecar["shard"], "task_id": task["task_id"], "tree_id": task["tree_id"], "split": task["split"],
            "material": task["material"], "camera_set": task["camera_set"], "rows": sidecar["rows"],
            "bytes": sidecar["bytes"], "sha256": sidecar["sha256"]}


def load(data_dir) -> dict:
    """``DATA/dataset.json``, its shape checked (:func:`check`): a damaged manifest is a one-line error."""
    p = Path(data_dir) / "dataset.json"
    if not p.exists() and not p.is_symlink():
        if not Path(data_dir).is_dir():
            raise InputError(f"{data_dir}: no such dataset directory")
        raise InputError(f"{p}: missing; the dataset is not finalized (run `orchardgen dataset build`"
                         " until every task is done, or `orchardgen dataset finalize`)")
    return check(fields.read_object(p, "a dataset manifest"), p)


def check(doc: dict, p) -> dict:
    """``doc`` if it has the shape of a manifest, else an :class:`InputError` naming ``p`` and the field. Every
    shard entry's ids are checked (:mod:`orchardgen.ids`) and its ``path`` must be the one its split, tree and
    task give (``shards/<split>/<tree_id>/<task_id>.parquet``), so a crafted manifest cannot make a reader
    open a file outside the dataset, nor a writer name one."""
    if not isinstance(doc, dict):
        raise InputError(f"{p}: must be a JSON object, got {type(doc).__name__}")
    if doc.get("schema") != MANIFEST_SCHEMA:
        raise InputError(f"{p}: schema: expected {MANIFEST_SCHEMA!r}, got {doc.get('schema')!r}")
    fields.string(fields.get(doc, "name", p), p, "name")
    fields.splits(fields.get(doc, "splits", p), p)
    totals = fields.obj(fields.get(doc, "totals", p), p, "totals")
    fields.count(fields.get(totals, "frames", p, "totals.frames"), p, "totals.frames")
    for key in ("shards", "bytes", "trees"):
        if key in totals:
            fields.count(totals[key], p, f"totals.{key}")
    for split, s in fields.obj(totals.get("by_split", {}), p, "totals.by_split").items():
        for key in ("frames", "shards", "bytes"):
            fields.count(fields.get(fields.obj(s, p, f"totals.by_split.{split}"), key, p,
                                    f"totals.by_split.{split}.{key}"), p, f"totals.by_split.{split}.{key}")
    seen = set()
    for i, e in enumerate(fields.array(fields.get(doc, "shards", p), p, "shards")):
        where = f"shards[{i}]"
        fields.obj(e, p, where)
        tid = fields.task_id(e, p, where)
        fields.ident("split", fields.get(e, "split", p, f"{where}.split"), p, f"{where}.split")
        if tid in seen:
            raise InputError(f"{p}: {where}.task_id: {tid!r} comes twice")
        seen.add(tid)
        want = shards.shard_relpath(e)
        if fields.get(e, "path", p, f"{where}.path") != want:
            raise InputError(f"{p}: {where}.path: must be {want!r} (its split, tree and task), got {e['path']!r}"[:400])
        for key in ("rows", "bytes"):
            fields.count(fields.get(e, key, p, f"{where}.{key}"), p, f"{where}.{key}")
        fields.sha256(fields.get(e, "sha256", p, f"{where}.sha256"), p, f"{where}.sha256")
    return doc
