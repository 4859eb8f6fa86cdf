"""What a calibration was made from, recorded and checked.

``calibrate fit`` (calib.json), ``calibrate sweep`` (best.json), ``calibrate anchors`` and ``predictions eval`` record a
``provenance`` object (:func:`record`):

* ``dataset``: its ``name``, ``plan_sha256`` and ``manifest_sha256`` (the sha256 of ``DATA/dataset.json``,
  which lists every shard with its own sha256);
* ``pred``: the prediction set's ``name``, ``kind``, ``generation`` (a fresh id each time the set is
  written, :class:`orchardgen.depth.predictions.Writer`) and ``manifest_sha256`` (of its
  ``predictions.json``);
* the settings of the run: ``mask``, ``space``, ``config`` (preprocessing), ``depth_kind``, ``floor_m``.

:func:`check_provenance` is what ``predictions calibrate``, ``calibrate anchors --best`` and the refiner's ``--calib``
call before using such a file: another dataset, another prediction set, or the same set rewritten since,
is a one-line error; ``force`` turns it into a warning. The documents (:mod:`orchardgen.documents`) require
the record: a file without one is refused when it is read; an empty one (a file written by hand) is used with
a warning that it could not be checked.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

from orchardgen.errors import InputError

log = logging.getLogger("orchardgen.calib")


def _sha256(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def dataset_identity(data_dir) -> dict:
    from orchardgen.dataset import manifest

    man = manifest.load(data_dir)
    return {"name": man.get("name"), "plan_sha256": man.get("plan_sha256"),
            "manifest_sha256": _sha256(Path(data_dir) / "dataset.json")}


def prediction_identity(pred_set) -> dict:
    return {"name": pred_set.name, "kind": pred_set.kind, "generation": pred_set.generation,
            "manifest_sha256": _sha256(pred_set.dir / "predictions.json")}


def record(data_dir, pred_set, **settings) -> dict:
    """The ``provenance`` object of a result made from ``pred_set`` on ``data_dir`` with ``settings``."""
    return {"dataset": dataset_identity(data_dir), "pred": prediction_identity(pred_set), **settings}


def _short(v) -> str:
    return "none" if v is None else str(v)[:12]


def _field(prov: dict, part: str, key: str, where: str):
    block = prov.get(part)
    if not isinstance(block, dict):
        raise InputError(f"{where}: provenance.{part}: must be an object")
    v = block.get(key)
    if v is not None and not isinstance(v, str):
        raise InputError(f"{where}: provenance.{part}.{key}: must be a string, got {v!r}")
    return v


def check_provenance(calib_doc, data, pred, force: bool = False, where: str = "--calib") -> list[str]:
    """Check that ``calib_doc`` (a document with a ``provenance`` record: a calib.json, a best.json, ...) was made from the dataset ``data`` and the
    prediction set ``pred`` (its name or an open :class:`~orchardgen.depth.predictions.PredictionSet`) as
    they are now. A mismatch is a one-line :class:`InputError` naming ``where``, or with ``force`` a warning;
    returns the mismatches found (empty: all agree)."""
    from orchardgen.depth.predictions import PredictionSet

    ps = pred if isinstance(pred, PredictionSet) else PredictionSet(data, pred)
    prov = calib_doc.provenance
    if not prov:
        log.warning(f"{where}: records no provenance (an empty record: written by hand): not checked against"
                    f" dataset {data} and prediction set {ps.name}")
        return []
    problems = []
    ds_now = dataset_identity(data)
    ds_sha = _field(prov, "dataset", "manifest_sha256", where)
    if ds_sha != ds_now["manifest_sha256"]:
        problems.append(f"made from dataset {_field(prov, 'dataset', 'name', where)!r} (dataset.json sha256"
                        f" {_short(ds_sha)}), not {data} (sha256 {_short(ds_now['manifest_sha256'])})")
    name = _field(prov, "pred", "name", where)
    if name != ps.name:
        problems.append(f"made from prediction set {name!r}, not {ps.name!r}")
    else:
        gen = _field(prov, "pred", "generation", where)
        if gen is not None and ps.generation is not None:
            if gen != ps.generation:
                problems.append(f"prediction set {ps.name!r} was rewritten since (generation {_short(gen)},"
                                f" now {_short(ps.generation)})")
        elif _field(prov, "pred", "manifest_sha256", where) != prediction_identity(ps)["manifest_sha256"]:
            problems.append(f"prediction set {ps.name!r} changed since (its predictions.json differs)")
    if problems:
        msg = f"{where}: " + "; ".join(problems)
        if not force:
            raise InputError(msg + " (--force uses it anyway)")
        log.warning(msg + " (--force: used anyway)")
    return problems
