"""The paper's own numbers (orchardgen/study/paper_values.csv), kept as data beside the study that reproduces them."""

import csv
import re

import pytest

from tests.helpers import ROOT

CSV = ROOT / "orchardgen" / "study" / "paper_values.csv"
PAPER = ROOT.parent / "shared" / "papers" / "004_073d656d576c9ba7.txt"


def rows():
    with CSV.open(newline="") as f:
        return list(csv.DictReader(f))


def test_every_table_is_there_with_its_dataset():
    r = rows()
    assert {int(x["table"]) for x in r} == set(range(1, 17))
    for x in r:
        t = int(x["table"])
        assert x["dataset"] == ("" if t == 1 else "TRUNK" if t in (2, 3, 4, 5, 6, 7, 8, 16) else "SPUR"), x
        float(x["mean"]), x["std"] == "" or float(x["std"])
    keys = [(x["table"], x["row"], x["column"]) for x in r]
    assert len(keys) == len(set(keys))
    best = {(x["table"], x["row"]): float(x["mean"]) for x in r if x["column"] == "RMSE"}
    assert best[("1", "DINO RGB+D refinement | DA2-ft depth, 3 pairs")] == 0.0445


@pytest.mark.skipif(not PAPER.is_file(), reason=f"the paper's text is not beside the project ({PAPER})")
def test_each_value_is_the_papers_own():
    text = PAPER.read_text()
    found = {float(m) for m in re.findall(r"\d+(?:\.\d+)?", text)}
    for x in rows():
        for v in (x["mean"], x["std"]):
            assert not v or float(v) in found, (x, v)
