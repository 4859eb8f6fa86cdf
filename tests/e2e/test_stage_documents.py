"""The stage documents (orchardgen.documents): every reader refuses a renamed, missing or schema-less file with
one line naming the file and the key — the CLI, the refiners' calibration input and the study's tables.

Here: the tests of it that run the CLI or other programs in processes; the rest is in tests/unit/test_stage_documents.py.
"""

import json


from tests.helpers import run_process
from tests.helpers.documents import _edit, _sweep_best, _written


def test_cli_refuses_a_renamed_calibration_key(tmp_path):
    p = _written(tmp_path)
    _edit(p, lambda d: d.update(globl=d.pop("global")))
    res = run_process("predictions", "calibrate", tmp_path, "--calib", p, "--pred", "a", "--name", "b")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("orchardgen: error: --calib: ") and "globl: unknown key" in lines[0]


def test_sweep_best_refused_by_fit_and_anchor(tmp_path):
    p = tmp_path / "best.json"
    p.write_text(json.dumps({"best": _sweep_best()["best"]}))  # an older best.json: no schema
    for args in (("calibrate", "fit", tmp_path, "--pred", "a", "--best", p, "--out", tmp_path / "c.json"),
                 ("calibrate", "anchors", tmp_path, "--pred", "a", "--best", p, "--out", tmp_path / "a.json")):
        res = run_process(*args)
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 2 and len(lines) == 1, res.stderr
        assert "--best: " in lines[0] and "schema: expected 'orchardgen.sweep-best/1'" in lines[0]
    assert not (tmp_path / "c.json").exists() and not (tmp_path / "a.json").exists()


