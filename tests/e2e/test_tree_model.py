
import numpy as np
import pytest

from orchardgen.trees import model
from tests.helpers import ROOT
from tests.helpers.trees import _reference_dumps, _set, _write_case


def test_malformed_in_a_fresh_process_has_no_traceback(tmp_path):
    from tests.helpers import run_process

    path = _write_case(tmp_path, "neg", _set(["cylinders", 3, "radius_start"], -0.01))
    res = run_process("trees", "validate", path)
    assert res.returncode == 2
    assert res.stderr.strip() == f"orchardgen: error: {path}: cylinders[3].radius_start: must be > 0, got -0.01"


def test_dumps_rounds_what_is_not_yet_rounded():
    """Unrounded, large, tiny and negative-zero values: the same text as the encoder's, and no NaN written."""
    rng = np.random.default_rng(5)
    tree = model.load(ROOT / "trees" / "tiny_s0_000.json")
    for scale in (1e-9, 1e-3, 1.0, 1e3, 1e5, 1e6, 3e7, 1e12):
        tree.start = rng.normal(size=tree.start.shape) * scale
        tree.end = tree.start + rng.normal(size=tree.start.shape) * scale + 1
        tree.radius_start = np.abs(rng.normal(size=len(tree))) * scale + 1e-3
        tree.start[0, 0] = -0.0
        tree.end[0, 1] = 0.1 + 0.2
        assert model.dumps(tree) == _reference_dumps(tree), scale
    tree.end[1, 2] = np.nan
    with pytest.raises(ValueError):
        model.dumps(tree)


