"""The frames each study step reads, per seed and split: what ``orchardgen study run --dry-run`` prints per table.

The counts are the readers' own selection (:func:`orchardgen.dataset.select.resolve_splits` with the step's
draw: its seed's trees, camera sets, materials, rig views and, for fine-tuning, one view per rig) over the
dataset's manifest, or over its plan when it is planned and not built (``dataset plan``), or over the plan of
its recipe (a dataset the study builds): nothing is rendered or read but the documents.
"""

from __future__ import annotations

from pathlib import Path

#: step kind / fine-tuning group → (the analogue's name, the paper's TRUNK tables, its SPUR tables)
TABLES = {"calibration": ("calibration", "2", "9"), "anchor": ("anchors", "3", "10"),
          "composition": ("compositions", "4, 5", "11"), "mode": ("box modes", "6", "12"),
          "refine": ("refiners", "7, 8, 16", "13, 14, 15")}
_KIND = {"sweep": "calibration", "fit": "calibration", "anchor": "anchor", "refine": "refine"}


def open_data(rec, label: str, out):
    """Dataset ``label`` for counting: built (dataset.json), planned (plan.json), or the plan of its recipe."""
    from orchardgen.dataset import plan as plans
    from orchardgen.dataset import reader

    spec = rec.datasets[label]
    d = Path(rec.path(spec.path)) if spec.path else Path(out).resolve() / "data" / label
    if (d / "dataset.json").is_file():
        return reader.Dataset(d)
    if (d / "plan.json").is_file():
        return reader.planned(plans.load_plan(d), d)
    if spec.recipe is None:
        from orchardgen.errors import InputError

        raise InputError(f"datasets.{label}.path: {spec.path}: neither built (dataset.json) nor planned (plan.json)")
    from orchardgen.dataset import recipe as drecipes

    return reader.planned(plans.resolve(drecipes.load(rec.path(spec.recipe)))[0], d)


def frames_read(ds, reads: dict) -> dict[str, int]:
    """``{"train": n, "val": n}``: the frames of a step's ``reads`` (its meta: draw and view mode) in ``ds``."""
    from orchardgen.dataset.select import resolve_splits

    d = reads["draw"]
    seeded = d.split_seed is not None
    res = resolve_splits(ds, split_seed=d.split_seed, split_trees=d.split_trees if seeded else None,
                         val_fraction=d.val_fraction if seeded else None,
                         camera_set=list(d.camera_sets) if d.camera_sets else None,
                         material=list(d.materials) if d.materials else None,
                         view=list(d.views) if d.views else None, views=reads["views"], view_seed=d.split_seed or 0)
    return {s: sum(int(e["rows"]) for e in es) for s, es in res.entries.items()}


def table_of(step) -> tuple[str, str] | None:
    """(the analogue, the paper's tables for the step's dataset) of a step that reads frames to fit or train."""
    kind = step.meta.get("group") if step.kind == "train" else _KIND.get(step.kind)
    if kind is None or "reads" not in step.meta:
        return None
    name, trunk, spur = TABLES[kind]
    label = step.meta["dataset"]
    paper = trunk if label.upper() == "TRUNK" else spur if label.upper() == "SPUR" else f"{trunk} / {spur}"
    return name, paper


def rows(rec, steps, out) -> list[dict]:
    """One row per (table, dataset, variant, selection, target): the frames per seed its steps read."""
    data: dict = {}
    groups: dict[tuple, dict] = {}
    for s in steps:
        t = table_of(s)
        if t is None:
            continue
        label = s.meta["dataset"]
        if label not in data:
            data[label] = open_data(rec, label, out)
        # fine-tuning: a row per variant; calibration (sweep, fit) and the refiner grid read alike: one row
        variant = s.meta["variant"] if s.kind == "train" else s.kind if s.kind != "fit" else "sweep"
        key = (t[0], t[1], label, variant, s.meta["selection"], s.meta.get("target", ""), s.meta["reads"]["views"])
        g = groups.setdefault(key, {"seeds": {}, "configs": set()})
        g["configs"].add(s.meta.get("config") or s.meta.get("model"))
        seed = s.meta["seed"]
        if seed not in g["seeds"]:
            g["seeds"][seed] = frames_read(data[label], s.meta["reads"])
    out_rows = []
    for (name, paper, label, variant, selection, target, views), g in groups.items():
        if variant == "refine":
            variant = f"{len(g['configs'])} configurations"
        elif variant == "sweep":
            variant = "sweep, fit, eval"
        out_rows.append({"table": name, "paper": paper, "dataset": label, "variant": variant,
                         "selection": selection, "target": target, "views": views, "seeds": g["seeds"]})
    return out_rows


def text(rows_: list[dict]) -> str:
    """The rows as the dry run prints them: ``train / val`` frames per seed (one figure when every seed agrees)."""
    lines = ["frames per seed each step reads (train / val), from the datasets' manifests or plans:"]
    for r in rows_:
        counts = {(c.get("train", 0), c.get("val", 0)) for c in r["seeds"].values()}
        if len(counts) == 1:
            (tr, va), = counts
            each = f"{tr} / {va}"
        else:
            each = ", ".join(f"s{k} {c.get('train', 0)} / {c.get('val', 0)}" for k, c in sorted(r["seeds"].items()))
        how = f"{r['selection']}" + (" · one view per rig" if r["views"] == "one-per-rig" else "")
        lines.append(f"  Table {r['paper']:<10} {r['table']:<13} {r['dataset']:<6} {r['variant']:<20} "
                     f"{each:>13}  ({how}; mask {r['target']})")
    return "\n".join(lines)
