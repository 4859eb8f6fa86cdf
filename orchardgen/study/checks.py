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


def _camera_sets(rec, label: str) -> set[str]:
    """The camera sets of dataset ``label``: a built dataset's manifest, or a dataset recipe's (planned, not
    rendered)."""
    spec = rec.datasets[label]
    if spec.path is not None:
        from orchardgen.dataset import manifest

        return set(manifest.load(rec.path(spec.path)).get("camera_sets") or {})
    from orchardgen.dataset import recipe as drecipes

    return set(drecipes.load(rec.path(spec.recipe)).camera_sets)


def _check_sets(rec, labels, selections, key: str) -> None:
    from orchardgen.dataset.select import parse_camera_sets

    for label in labels:
        have = _camera_sets(rec, label)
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


def check_inputs(rec, out, recipe_path=None) -> None:
    """Every path, predictor and camera set the study ``rec`` will use, and its OUT (see the module notes); a
    recipe key's refusal names ``recipe_path`` too."""
    check_out(rec, out)
    try:
        _check_recipe(rec)
    except InputError as exc:
        raise InputError(f"{recipe_path}: {exc}" if recipe_path else str(exc)) from None


def _check_recipe(rec) -> None:
    for label, spec in rec.datasets.items():
        if spec.path is not None:
            p = _exists(rec, spec.path, f"datasets.{label}.path")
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
    if an.enabled and an.camera_sets:
        _check_sets(rec, an.datasets, an.camera_sets, "anchor.camera_sets")
    if rf.enabled:
        if rf.config is not None:
            _exists(rec, rf.config, "refine.config")
        if "dino" in rf.models and rf.dino not in (None, "tiny"):
            _exists(rec, rf.dino, "refine.dino")
