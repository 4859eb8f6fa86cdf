"""Everything a study will read, checked before its first step writes anything.

The recipe's values are checked when it is read (:mod:`orchardgen.study.recipe`) and each step's configuration
when the study is planned (:func:`orchardgen.study.steps.plan` builds and checks them). What is left is the
world the recipe points at: every path it will read (datasets, weights, imported sets, configurations, a
DINOv2 folder), every predictor it names, every camera set it selects, and an OUT that must not be, hold or lie
inside an input dataset (the study writes data/, calib/, tables/ there). :func:`check_inputs` refuses the first
problem with one line naming the recipe key.
"""

from __future__ import annotations

from pathlib import Path

from orchardgen.errors import InputError


def _exists(rec, value: str, key: str) -> str:
    p = Path(rec.path(value))
    if not p.exists():
        raise InputError(f"{key}: {value}: no such file or directory")
    return str(p)


def known_predictor(name: str) -> bool:
    """A built-in predictor or a name a registered family takes (the DA2 family: ``da2-*``)."""
    from orchardgen.depth import predictor
    from orchardgen.train import predictors as da2

    da2.register()
    return name in predictor.BUILTIN or any(f.matches(name) for f in predictor.FAMILIES)


def _have(rec, label: str) -> tuple[set[str], set[str]]:
    """The camera sets and materials of dataset ``label``: a built dataset's manifest, a planned one's plan, or
    a dataset recipe's (planned, not rendered)."""
    spec = rec.datasets[label]
    if spec.path is not None:
        from orchardgen.dataset import manifest
        from orchardgen.dataset import plan as plans

        d = Path(rec.path(spec.path))
        if (d / "dataset.json").is_file():
            man = manifest.load(d)
            return set(man.get("camera_sets") or {s["camera_set"] for s in man["shards"]}), \
                {s["material"] for s in man["shards"]}
        tasks = plans.load_plan(d)["tasks"]
        return {t["camera_set"] for t in tasks}, {t["material"] for t in tasks}
    from orchardgen.dataset import recipe as drecipes

    r = drecipes.load(rec.path(spec.recipe))
    return set(r.camera_sets), set(r.materials)


def _check_sets(rec, labels, selections, key: str) -> None:
    from orchardgen.dataset.select import parse_camera_sets

    for label in labels:
        have = _have(rec, label)[0]
        for sel in parse_camera_sets(list(selections), key) or []:
            if sel.name not in have:
                raise InputError(f"{key}: {sel.name!r} is not a camera set of dataset {label}"
                                 f" (it has: {', '.join(sorted(have))})")


def check_out(rec, out) -> None:
    """OUT is not an input dataset, does not hold one and does not lie inside one."""
    o = Path(out).expanduser().resolve()
    for label, spec in rec.datasets.items():
        if spec.path is None:
            continue
        d = Path(rec.path(spec.path)).resolve()
        if o == d or d in o.parents or o in d.parents:
            how = "is" if o == d else ("lies inside" if d in o.parents else "holds")
            raise InputError(f"--out: {out} {how} the input dataset {label} ({d}); give the study its own folder")


def _check_materials(rec, labels, materials, key: str) -> None:
    for label in labels:
        have = _have(rec, label)[1]
        for m in materials:
            if m not in have:
                raise InputError(f"{key}: {m!r} is not a material of dataset {label}"
                                 f" (it has: {', '.join(sorted(have))})")


def _check_selection(rec, labels, sel, key: str) -> None:
    _check_sets(rec, labels, sel.camera_sets, f"{key}.camera_sets")
    _check_materials(rec, labels, sel.materials, f"{key}.materials")


def check_inputs(rec, out, recipe_path=None, planned: bool = False) -> None:
    """Every path, predictor, camera set and material the study ``rec`` will use, and its OUT (see the module
    notes); a recipe key's refusal names ``recipe_path`` too. ``planned``: a dataset ``path`` may be planned and
    not built (``plan.json``: what the dry run counts frames on)."""
    check_out(rec, out)
    try:
        _check_recipe(rec, planned)
    except InputError as exc:
        raise InputError(f"{recipe_path}: {exc}" if recipe_path else str(exc)) from None


def _check_recipe(rec, planned: bool = False) -> None:
    for label, spec in rec.datasets.items():
        if spec.path is not None:
            p = _exists(rec, spec.path, f"datasets.{label}.path")
            if planned and not (Path(p) / "dataset.json").is_file() and (Path(p) / "plan.json").is_file():
                continue
            if not (Path(p) / "dataset.json").is_file():
                raise InputError(f"datasets.{label}.path: {spec.path}: not a finished dataset (no dataset.json)")
        else:
            from orchardgen.dataset import recipe as drecipes

            drecipes.load(_exists(rec, spec.recipe, f"datasets.{label}.recipe"))
    for m in rec.models:
        if m.weights is not None and m.weights != "tiny":
            _exists(rec, m.weights, f"models.{m.name}.weights")
        if m.imported is not None:
            _exists(rec, m.imported, f"models.{m.name}.import")
        if m.predictor is not None and not known_predictor(m.predictor):
            from orchardgen.depth import predictor

            raise InputError(f"models.{m.name}.predictor: {m.predictor!r} is not a predictor"
                             f" (built in: {', '.join(predictor.BUILTIN)}; or da2-*)")
    ft, rf, an = rec.finetune, rec.refine, rec.anchor
    if ft.enabled:
        if ft.config is not None:
            _exists(rec, ft.config, "finetune.config")
        if ft.init != "tiny":
            _exists(rec, ft.init, "finetune.init")
        for c in ft.compositions:
            _check_sets(rec, ft.datasets, c.camera_sets, f"finetune.compositions.{c.name}.camera_sets")
            _check_materials(rec, ft.datasets, c.materials or [], f"finetune.compositions.{c.name}.materials")
    used = set(rec.datasets)  # the recipe's [select] holds for every step without its own
    _check_selection(rec, sorted(used), rec.select, "select")
    for key, part in (("calibration", rec.calibration), ("anchor", an), ("finetune", ft), ("refine", rf)):
        if part.enabled and part.select is not None:
            _check_selection(rec, part.datasets, part.select, f"{key}.select")
    if rf.enabled:
        if rf.config is not None:
            _exists(rec, rf.config, "refine.config")
        if any(r.model == "dino" for d in rf.datasets for r in rf.runs(d)) and rf.dino not in (None, "tiny"):
            _exists(rec, rf.dino, "refine.dino")
