"""Nothing accepted that was not checked (issue 33): finalize never trusts a stamp over the bytes, ranges
checked before work starts, one-line errors instead of tracebacks, a sensor never simulated below its
native resolution, every reader path verifies what it reads, refused runs leave nothing behind.

Here: the tests of it that start no process and render nothing; the rest is in tests/e2e/test_trust.py.
"""

import json
import math

import click
import numpy as np
import pytest

from tests.helpers import ROOT


# ------------------------------------------------------------------ 1-2: finalize checks what it finalizes


# ------------------------------------------------------------------ 3: stray files are named, leftovers cleaned


# ------------------------------------------------------------------ 8: every reader path verifies what it reads


def test_every_learner_refuses_non_pinhole_or_non_planar_frames():
    from orchardgen.dataset.select import require_pinhole_planar
    from orchardgen.errors import InputError

    require_pinhole_planar([{"frame_id": "a", "camera_model": "pinhole", "depth_kind": "planar"}], "selfsup")
    for kind, model in (("range", "fisheye_equidistant"), ("range", "pinhole"), ("planar", "fisheye_equisolid")):
        with pytest.raises(InputError, match=r"^selfsup: frame b holds .* planar pinhole"):
            require_pinhole_planar([{"frame_id": "b", "camera_model": model, "depth_kind": kind}], "selfsup")


def test_selfsup_predict_refuses_fisheye_frames(tmp_path, monkeypatch):
    pytest.importorskip("torch")
    from orchardgen.errors import InputError
    from orchardgen.selfsup import predict as P
    from orchardgen.selfsup.config import SelfsupConfig
    from tests.helpers.shards import make_dataset

    d = make_dataset(tmp_path / "fish", fish=True, shards=(("t0", "train", "seq"), ("t1", "val", "seq")))

    class Model:
        def parameters(self):
            import torch
            yield torch.zeros(1)

    monkeypatch.setattr(P, "load_run", lambda run_dir, device: (Model(), SelfsupConfig(camera_sets=())))
    with pytest.raises(InputError, match="planar pinhole"):
        P.predict(tmp_path / "run", d, "ss")
    assert not (d / "predictions").exists() or not any((d / "predictions").iterdir())


def test_selfsup_config_refuses_a_val_split_the_dataset_lacks(tmp_path):
    from orchardgen.errors import InputError
    from orchardgen.selfsup import config as C
    from tests.helpers.shards import make_dataset

    d = make_dataset(tmp_path / "d")
    from orchardgen import dataset

    ds = dataset.open(d)
    C.check_dataset(C.SelfsupConfig(), ds, "cfg.toml")
    with pytest.raises(InputError, match=r"cfg.toml: val_split: .*'nope'.*train, val"):
        C.check_dataset(C.SelfsupConfig(val_split="nope"), ds, "cfg.toml")
    with pytest.raises(InputError, match=r"train_split"):
        C.check_dataset(C.SelfsupConfig(train_split="nope"), ds, "cfg.toml")
    fish = dataset.open(make_dataset(tmp_path / "f", fish=True))
    with pytest.raises(InputError, match=r"cfg.toml: frame .* planar pinhole"):
        C.check_dataset(C.SelfsupConfig(), fish, "cfg.toml")


# ------------------------------------------------------------------ 5: every range documented and checked

def _commands(cmd, path=()):
    if isinstance(cmd, click.Group):
        for n, c in cmd.commands.items():
            yield from _commands(c, path + (n,))
    else:
        yield path, cmd


#: The study command's options belong to the study's up-front checks (issue 33 item 4).
ITEM_4 = {("study", "run")}


def test_every_numeric_option_has_a_range():
    from orchardgen.cli import cli as group
    from orchardgen.commands.types import FiniteFloat

    unbounded = []
    for path, cmd in _commands(group):
        if path in ITEM_4:
            continue
        for p in cmd.params:
            t = p.type
            if isinstance(t, click.types._NumberRangeBase):
                ok = t.min is not None and t.max is not None
            elif isinstance(t, FiniteFloat):
                ok = t.lo is not None and t.hi is not None
            else:
                ok = not isinstance(t, (click.types.IntParamType, click.types.FloatParamType))
            if not ok:
                unbounded.append(f"{' '.join(path)} {p.opts[0]}")
    assert unbounded == []


def test_every_sensor_parameter_has_a_documented_range():
    from dataclasses import fields

    from orchardgen.sensors import presets

    for cls in presets.CLASSES.values():
        for f in fields(cls):
            spec = f.metadata.get("config")
            if f.type in ("int", "float", int, float):
                assert spec is not None and spec.lo is not None and spec.hi is not None, f"{cls.__name__}.{f.name}"
                assert spec.doc, f"{cls.__name__}.{f.name}"


@pytest.mark.parametrize("param", ["native_focal_px=1e9", "min_depth_m=1e9", "max_depth_m=1e30", "p2=1e12",
                                   "edge_jump_px=1e9"])
def test_sensor_parameters_out_of_range_are_refused(param):
    from orchardgen.errors import InputError
    from orchardgen.sensors import presets

    with pytest.raises(InputError, match=f"^--param: {param.split('=')[0]}: must be"):
        presets.resolve("zed2i", [param])


# ------------------------------------------------------------------ 6: one line, exit 2, no traceback


def test_json_writes_refuse_non_finite_values_naming_the_field(tmp_path):
    from orchardgen import atomic
    from orchardgen.errors import InputError

    with pytest.raises(InputError, match=r"x.json: a.b\[1\]: must be a finite number, got nan"):
        atomic.write_json(tmp_path / "x.json", {"a": {"b": [1.0, math.nan]}})
    with pytest.raises(InputError, match=r"x.json: k: must be a finite number, got inf"):
        atomic.write_json(tmp_path / "x.json", {"k": np.float32("inf")})
    assert not list(tmp_path.iterdir())
    atomic.write_json(tmp_path / "x.json", {"a": [1, 2.5]})
    assert json.loads((tmp_path / "x.json").read_text()) == {"a": [1, 2.5]}


#: JSON writers in modules other sessions are rewriting now (the training skeleton, the study, typed documents,
#: data formats): they move to atomic.write_json / document.py with those rewrites.
REWRITTEN_ELSEWHERE = ("orchardgen/train/", "orchardgen/selfsup/train.py", "orchardgen/refine/train.py",
                       "orchardgen/study/", "orchardgen/dataset/export.py")


def test_no_json_writer_lets_non_finite_values_through():
    """Every JSON file written goes through atomic.write_json (or a document's to_json): a write of json.dumps
    text, or json.dump to a file, that does not refuse NaN is a finding."""
    import re

    offenders = []
    for p in sorted((ROOT / "orchardgen").rglob("*.py")):
        rel = str(p.relative_to(ROOT))
        if rel.startswith(REWRITTEN_ELSEWHERE):
            continue
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if re.search(r"(write_text|write_bytes|\.write)\(.*json\.dumps|json\.dump\(", line) \
                    and "allow_nan=False" not in line:
                offenders.append(f"{rel}:{i}")
    assert offenders == []


def test_unicode_digits_and_letters_are_not_ids(tmp_path):
    from orchardgen import ids

    for kind in ("camera_set", "tree", "split", "set"):
        for bad in ("²", "٣", "ａ", "ß", "x²"):
            assert not ids.valid(kind, bad), (kind, bad)


# ------------------------------------------------------------------ 7: a sensor at a resolution it has

