"""The paper's own numbers (004, Tables 1–16: ``paper_values.csv`` beside this module) and the cells of them a
study table is compared with.

``paper_values.csv`` holds one paper cell a line: ``table, dataset, row, column, mean, std`` (the row label as
the paper prints it, several label columns joined by `` | ``; std empty where the paper gives none).
:func:`values` is its one reader: an unknown table or column, a dataset that is not the table's, a value that
is not a number or a repeated cell is a one-line error naming the file and the line.

A study table says which of its numbers have a paper counterpart through a list of :class:`Cell` (its
mapping, :mod:`orchardgen.study.specs`): the paper's (table, row, column) and our (dataset, row keys, column).
"""

from __future__ import annotations

import csv
import functools
import io
import math
from dataclasses import dataclass
from pathlib import Path

from orchardgen.errors import InputError, read_text

VALUES = Path(__file__).with_name("paper_values.csv")

#: The paper's tables (004: TRUNK in 2–8 and 16, SPUR in 9–15; every study table has a dataset column, so one
#: study table is the analogue of a TRUNK and a SPUR table) and the study table that is their analogue.
PAPER_TABLES = {
    "1": ("stages", "main results: the best of each stage, per dataset"),
    "2": ("calibration", "TRUNK: RMSE by model and stage (uncalibrated, calibrated, best preprocessing)"),
    "3": ("anchors", "TRUNK: box-anchor strategies (base, fix β, fix α, λ-merge)"),
    "4": ("compositions", "TRUNK: view diversity (half-and-half, box-only, cam-only compositions; Table 5's"
                          " trunk-mask values, compared there)"),
    "5": ("compositions", "TRUNK: data composition ablation of fine-tuning"),
    "6": ("box_modes", "TRUNK: box-anchor loss modes A–D of fine-tuning"),
    "7": ("refiner_inputs", "TRUNK: refiner encoder, inputs and depth source"),
    "8": ("calib_fusion", "TRUNK: refiner calibration (raw, α β, fine-tuned) × fusion, with best epoch"),
    "9": ("calibration", "SPUR: RMSE by model and stage"),
    "10": ("anchors", "SPUR: box-anchor strategies"),
    "11": ("compositions", "SPUR: view diversity"),
    "12": ("box_modes", "SPUR: box-anchor loss modes"),
    "13": ("refiner_inputs", "SPUR: refiner encoder, inputs and depth source"),
    "14": ("calib_fusion", "SPUR: refiner calibration × fusion"),
    "15": ("stereo_pairs", "SPUR: stereo-pair sweep of the refiners"),
    "16": ("best_refiners", "TRUNK: the best refiner configuration per encoder"),
}
#: The dataset of each paper table (Table 1 summarises across them: none).
TABLE_DATASET = {k: None if k == "1" else "SPUR" if 9 <= int(k) <= 15 else "TRUNK" for k in PAPER_TABLES}

_CAL = ("Uncal. RMSE (m)", "Calib. RMSE (m)", "Best preproc. (m)")
_ANCHOR = ("Base", "Fix β", "Fix α", "λ -merge")
_RF = ("Val RMSE (m)", "Best epoch")
#: The value columns of each paper table, as the paper heads them.
COLUMNS = {"1": ("RMSE",), "2": _CAL, "3": _ANCHOR, "4": ("Val RMSE (m)",), "5": _RF, "6": ("RMSE (m)",),
           "7": ("Val RMSE (m)",), "8": _RF, "9": _CAL, "10": _ANCHOR, "11": ("Val RMSE (m)",),
           "12": ("RMSE (m)",), "13": ("Val RMSE (m)",), "14": _RF,
           "15": ("DINO RMSE (m)", "DINO Best ep.", "CNN RMSE (m)", "CNN Best ep."), "16": _RF}
HEADER = ["table", "dataset", "row", "column", "mean", "std"]


@dataclass(frozen=True)
class Value:
    """One cell of the paper: mean ± std over its seeds (std None where the paper gives none)."""

    table: str
    row: str
    column: str
    mean: float
    std: float | None

    def to_json(self) -> dict:
        return {"mean": self.mean, "std": self.std, "table": self.table, "row": self.row, "column": self.column}


@dataclass(frozen=True)
class Cell:
    """One entry of a table's mapping: the paper's cell (table, row label, column) is the counterpart of our
    column ``ours`` in the rows of ``dataset`` whose keys equal ``keys`` ((key, value) pairs)."""

    table: str
    row: str
    column: str
    dataset: str
    keys: tuple
    ours: str

    def matches(self, row: dict) -> bool:
        return row.get("dataset") == self.dataset and all(row.get(k) == v for k, v in self.keys)


def _number(text: str, path, line: int, field: str, required: bool) -> float | None:
    if not text.strip() and not required:
        return None
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        raise InputError(f"{path}: line {line}: {field}: not a number: {text!r}")
    return v


@functools.lru_cache(maxsize=4)
def values(path: str | Path = VALUES) -> dict[tuple[str, str, str], Value]:
    """The paper's cells by (table, row, column), checked."""
    rows = list(csv.reader(io.StringIO(read_text(path, "a CSV file"))))
    if not rows or rows[0] != HEADER:
        raise InputError(f"{path}: line 1: header: expected {','.join(HEADER)}")
    out = {}
    for line, r in enumerate(rows[1:], start=2):
        if not r:
            continue
        if len(r) != len(HEADER):
            raise InputError(f"{path}: line {line}: expected {len(HEADER)} fields, got {len(r)}")
        table, dataset, row, column, mean, std = r
        if table not in PAPER_TABLES:
            raise InputError(f"{path}: line {line}: table: {table!r} is not one of the paper's tables 1–16")
        want = TABLE_DATASET[table] or ""
        if dataset != want:
            raise InputError(f"{path}: line {line}: dataset: table {table} is {want or 'no dataset (empty)'},"
                             f" got {dataset!r}")
        if column not in COLUMNS[table]:
            raise InputError(f"{path}: line {line}: column: {column!r} is not a column of table {table}"
                             f" ({', '.join(COLUMNS[table])})")
        if not row.strip():
            raise InputError(f"{path}: line {line}: row: empty")
        key = (table, row, column)
        if key in out:
            raise InputError(f"{path}: line {line}: table {table}, row {row!r}, column {column!r}: given twice")
        out[key] = Value(table, row, column, _number(mean, path, line, "mean", True),
                         _number(std, path, line, "std", False))
    return out


def value(cell: Cell, where: str, path: str | Path = VALUES) -> Value:
    """The paper's value of a mapping's cell; a cell the file lacks is a one-line error naming both."""
    v = values(path).get((cell.table, cell.row, cell.column))
    if v is None:
        raise InputError(f"{path}: no value for table {cell.table}, row {cell.row!r}, column {cell.column!r}"
                         f" ({where} compares with it)")
    return v
