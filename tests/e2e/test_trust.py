"""Nothing accepted that was not checked (issue 33): finalize never trusts a stamp over the bytes, ranges
checked before work starts, one-line errors instead of tracebacks, a sensor never simulated below its
native resolution, every reader path verifies what it reads, refused runs leave nothing behind."""

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from orchardgen.dataset import shard as shards
from orchardgen.dataset import validate as V
from tests.helpers import ROOT, run_process


@pytest.fixture
def data(ref, tmp_path):
    """A copy of the shared dataset without the prediction sets other tests left in it."""
    d = tmp_path / "data"
    shutil.copytree(ref, d, ignore=lambda folder, names: ["predictions"] if folder == str(ref) else [])
    return d


def _man(d):
    return json.loads((d / "dataset.json").read_text())


def _flip(p: Path, offset: int) -> None:
    b = bytearray(p.read_bytes())
    b[offset] ^= 0x01
    p.write_bytes(bytes(b))


def _chunk(p: Path, name: str) -> tuple[int, int]:
    rg = pq.ParquetFile(p).metadata.row_group(0)
    for i in range(rg.num_columns):
        c = rg.column(i)
        if c.path_in_schema == name:
            return c.data_page_offset, c.total_compressed_size
    raise KeyError(name)


def _one_line(res, *needles):
    """Exit 2, no traceback, one error line (log lines beside it are fine) naming what it should."""
    err = res.stderr
    assert res.returncode == 2, (res.returncode, res.stdout, err)
    lines = [ln for ln in err.splitlines() if ln.startswith("orchardgen: error: ")]
    assert "Traceback" not in err and len(lines) == 1, err
    for n in needles:
        assert n in lines[0], (n, err)


# ------------------------------------------------------------------ 1-2: finalize checks what it finalizes

@pytest.mark.blender
@pytest.mark.parametrize("where", ["middle", "footer"])
def test_finalize_refuses_a_flipped_byte_of_a_stamped_shard(data, cli, where):
    e = _man(data)["shards"][0]
    p = data / e["path"]
    assert V.stamp_path(data, e).is_file()  # the build stamped it
    _flip(p, p.stat().st_size // 2 if where == "middle" else p.stat().st_size - 12)
    res = cli("dataset", "finalize", data)
    assert res.exit_code == 1 and "sha256 differs" in res.stdout, res.output
    assert not (data / "dataset.json").exists()


def _rewrite_with_forged_stamp(d: Path, edit) -> dict:
    """Rewrite shard 0 with ``edit(rows)``, its sidecar's sha256 and size to match, and a stamp forged from the validator's own
    recipe (what a stale tool or a hostile user could write)."""
    e = _man(d)["shards"][0]
    p = d / e["path"]
    pf = pq.ParquetFile(p)
    md = json.loads(pf.schema_arrow.metadata[b"orchardgen"])
    rows = pf.read().to_pylist()
    edit(rows)
    shards.write(p, iter(rows), len(rows), md)
    scp = shards.sidecar_path(d, e)
    sc = json.loads(scp.read_text())
    sc.update(sha256=shards.sha256_file(p), bytes=p.stat().st_size)  # its frame ids as they were
    scp.write_text(json.dumps(sc, indent=1) + "\n")
    e = dict(e, sha256=sc["sha256"], bytes=sc["bytes"])
    stamp = json.loads(V.stamp_path(d, e).read_text())
    stamp.update(entry={k: e[k] for k in sorted(e)}, shard_sha256=sc["sha256"],
                 sidecar_sha256=V._sha256_of(scp))
    V.stamp_path(d, e).write_text(json.dumps(stamp, indent=1, sort_keys=True) + "\n")
    return e


def _nan_depth(rows):
    r = rows[0]
    r["depth"] = np.full(r["height"] * r["width"], np.nan, "<f4").tobytes()


def _negative_depth(rows):
    r = rows[0]
    r["depth"] = np.full(r["height"] * r["width"], -1.0, "<f4").tobytes()


def _escaping_id(rows):
    rows[0]["frame_id"] = "../../x"


@pytest.mark.blender
@pytest.mark.parametrize("edit", [_nan_depth, _negative_depth, _escaping_id], ids=["nan", "negative", "dotdot"])
def test_a_stamp_never_stands_for_content_it_did_not_check(data, cli, edit):
    _rewrite_with_forged_stamp(data, edit)
    res = cli("dataset", "finalize", data)
    assert res.exit_code == 1 and "INVALID" in res.stdout, res.output
    assert not (data / "dataset.json").exists()
    assert cli("dataset", "validate", data).exit_code != 0


@pytest.mark.blender
def test_finalize_full_reads_every_row_and_stamps_save_only_work(data, cli, monkeypatch):
    calls = []
    real = V._row_problems
    monkeypatch.setattr(V, "_row_problems", lambda *a: (calls.append(a[0]), real(*a))[1])
    # The copy's files are not the ones the build checked (new inodes): the first finalize reads every row and
    # stamps; the next reads none; --full reads them all again.
    assert cli("dataset", "finalize", data).exit_code == 0
    assert len(calls) == _man(data)["totals"]["frames"]
    calls.clear()
    assert cli("dataset", "finalize", data).exit_code == 0
    assert calls == []
    res = cli("dataset", "finalize", data, "--full")
    assert res.exit_code == 0, res.output
    assert len(calls) == _man(data)["totals"]["frames"]


# ------------------------------------------------------------------ 3: stray files are named, leftovers cleaned

@pytest.mark.blender
def test_validate_names_stray_files_inside_a_dataset(data, cli):
    e = _man(data)["shards"][0]
    tmp = (data / e["path"]).parent / f".{Path(e['path']).name}.ab12cd.tmp"
    tmp.write_bytes(b"PAR1")
    staging = data / "predictions" / ".staging~" / "p~new~host~123~x"
    staging.mkdir(parents=True)
    (data / "sidecars" / ".x.json.zz9.tmp").write_text("{")
    res = cli("dataset", "validate", data)
    assert res.exit_code == 1
    for name in (tmp.name, ".staging~", ".x.json.zz9.tmp"):
        assert name in res.stdout, res.stdout


@pytest.mark.blender
def test_successful_prediction_writes_leave_no_staging_folder(data):
    res = run_process("predictions", "infer", data, "--predictor", "test-luma", "--name", "p")
    assert res.returncode == 0, res.stderr
    assert not (data / "predictions" / ".staging~").exists()


@pytest.mark.blender
@pytest.mark.parametrize("args", [["predictions", "sensor", "{d}", "--sensor", "zed2i", "--camera-set", "front"],
                                  ["predictions", "sensor", "{d}", "--sensor", "zed2i", "--name", "z",
                                   "--camera-set", "front"],
                                  ["predictions", "sensor", "{d}", "--sensor", "zed2i", "--name", ""]],
                         ids=["no-pairs", "named-no-pairs", "empty-name"])
def test_refused_sensor_runs_leave_nothing_in_predictions(data, args):
    res = run_process(*[a.format(d=data) for a in args])
    _one_line(res)
    assert not (data / "predictions").exists() or not any((data / "predictions").iterdir())


# ------------------------------------------------------------------ 8: every reader path verifies what it reads

@pytest.mark.blender
@pytest.mark.parametrize("column", ["depth", "rgb"])
def test_sensors_refuse_a_stereo_shard_with_a_flipped_data_page_byte(data, column):
    """A byte flipped in a data page of a column the stereo pass reads (rgb: its page checksum) or does not read
    (depth: the shard's sha256 against the manifest, or its stamp's unchanged file) stops the run, writing
    nothing."""
    e = next(x for x in _man(data)["shards"] if x["camera_set"] == "box_stereo")
    p = data / e["path"]
    names = [c.name for c in pq.ParquetFile(p).schema_arrow]
    col = column if column in names else next(c for c in ("rgb_zstd", "rgb_qoi", "rgb_png")
                                              if c in names and _chunk(p, c)[1] > 100)
    off, n = _chunk(p, col)
    _flip(p, off + n // 2)
    res = run_process("predictions", "sensor", data, "--sensor", "zed2i")
    _one_line(res, p.name)
    assert not (data / "predictions").exists() or not any((data / "predictions").iterdir())


@pytest.mark.blender
def test_sensors_refuse_a_shard_whose_bytes_differ_from_the_manifest(data):
    """Page checksums miss a byte flipped in a page header or the footer's statistics: the reader also checks
    the shard's size against the manifest before it trusts it."""
    e = next(x for x in _man(data)["shards"] if x["camera_set"] == "box_stereo")
    p = data / e["path"]
    with open(p, "ab") as f:
        f.write(b"\0")
    res = run_process("predictions", "sensor", data, "--sensor", "zed2i")
    _one_line(res, p.name)


# ------------------------------------------------------------------ 5: every range documented and checked


def test_sensor_run_refuses_out_of_range_before_reading(tmp_path):
    res = run_process("predictions", "sensor", tmp_path / "nothing", "--sensor", "zed2i", "--param",
                      "native_focal_px=1e9")
    _one_line(res, "native_focal_px")


# ------------------------------------------------------------------ 6: one line, exit 2, no traceback

def _tree(**cyl):
    c = {"id": 0, "kind": "trunk", "part": "t", "parent": None, "start": [0, 0, 0], "end": [0, 0, 1],
         "radius_start": 0.01, "radius_end": 0.01, **cyl}
    return {"schema": "orchardgen.tree/1", "tree_id": "t", "architecture": "other", "units": "m", "frame": {},
            "source": {}, "cylinders": [c]}


@pytest.mark.parametrize("cyl,words", [({"id": 2 ** 70}, "cylinders[0].id"),
                                       ({"end": [0, 0, 1e30]}, "cylinders[0].end"),
                                       ({"radius_start": 1e30}, "cylinders[0].radius_start")])
def test_trees_validate_refuses_huge_numbers(tmp_path, cyl, words):
    p = tmp_path / "t.json"
    p.write_text(json.dumps(_tree(**cyl)))
    _one_line(run_process("trees", "validate", p), words)


def _lpy(**top):
    cyl = {f"(0, 1, {i})": {"part_name": "trunk_1", "centroid": [0, 0, 0.1 * i + 0.05], "radius": 0.01,
                            "length": 0.1, "orientation": [0, 0, 1]} for i in range(3)}
    return {"hierarchy": {"root": ["trunk_1"], "trunk_1": []},
            "branch_locations": {"trunk_1": {"start": [0, 0, 0], "end": [0, 0, 0.3]}},
            "color_mapping": {}, "cylinder_data": cyl, **top}


@pytest.mark.parametrize("doc,words", [(_lpy(branch_locations={"trunk_1": [0, 0, 0]}), "branch_locations.trunk_1"),
                                       (_lpy(seed_value=float("nan")), "seed_value")])
def test_import_lpy_refuses_bad_values_in_one_line(tmp_path, doc, words):
    p = tmp_path / "tree.json"
    p.write_text(json.dumps(doc))
    _one_line(run_process("trees", "import-lpy", p, "--out", tmp_path / "out"), words)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


SCENE_U = """schema = "orchardgen.scene/1"
name = "u"
[camera_sets."²"]
[[camera_sets."²".shots]]
type = "fixed"
positions = [[0.0, -2.5, 0.62]]
targets = [[0.0, 0.0, 0.62]]
"""


def test_unicode_digit_names_and_numbers_are_one_line_errors(tmp_path):
    (tmp_path / "u.toml").write_text(SCENE_U)
    tree = ROOT / "trees" / "tiny_s0_000.json"
    _one_line(run_process("scene", "render", "--recipe", tmp_path / "u.toml", "--tree", tree, "--out", tmp_path / "o"),
              "camera_sets")
    rec = ROOT / "tests" / "data" / "tiny_dataset.toml"
    _one_line(run_process("dataset", "build", rec, "--out", tmp_path / "d", env={"SLURM_ARRAY_TASK_ID": "²"}),
              "SLURM_ARRAY_TASK_ID")
    from orchardgen.scene import job

    import os
    os.environ["SLURM_CPUS_PER_TASK"] = "²"
    try:
        assert job.cpu_threads() >= 1
    finally:
        del os.environ["SLURM_CPUS_PER_TASK"]


def test_plan_refuses_a_tree_source_holding_nan(tmp_path):
    trees = tmp_path / "trees"
    trees.mkdir()
    doc = _tree()
    doc["source"] = {"scanner": {"gain": float("nan")}}  # free-form, written again into DATA/trees/
    (trees / "t.json").write_text(json.dumps(doc))
    rec = tmp_path / "r.toml"
    text = (ROOT / "tests" / "data" / "tiny_dataset.toml").read_text()
    text = text.replace('scene = "small_scene.toml"', f'scene = "{ROOT / "tests/data/small_scene.toml"}"')
    text = text.replace('generate = [{arch = "tiny", count = 3, seed = 5}]', f'glob = "{trees}/*.json"')
    rec.write_text(text)
    _one_line(run_process("dataset", "plan", rec, "--out", tmp_path / "o", "--no-estimate"), "t.json: source.scanner.gain")
    assert not (tmp_path / "o").exists() or not list((tmp_path / "o").rglob("*.json"))


# ------------------------------------------------------------------ 7: a sensor at a resolution it has

@pytest.mark.blender
def test_a_sensor_below_its_native_resolution_is_simulated_at_its_smallest_mode(data, extra=()):
    """The tiny dataset (160x120) with the zed2i: matched at the camera's smallest mode (VGA 672 px wide) and
    resampled back, so the trunk at 1.8 m is measured (at 160 px the disparity search left no column of the
    trunk matchable) with an error like the real camera's (a few cm at 2 m)."""
    from orchardgen import dataset
    from orchardgen.depth.predictions import PredictionSet
    from orchardgen.sensors import presets

    assert presets.PRESETS["zed2i"].smallest_mode == (672, 376)
    res = run_process("predictions", "sensor", data, "--sensor", "zed2i", *extra)
    assert res.returncode == 0, res.stderr
    ps = PredictionSet(data, "zed2i")
    rig = ps.manifest["sensor"]["rigs"][0]
    assert rig["matched_at"][0] == 672, rig
    ds = dataset.open(data)
    gt = {f["frame_id"]: f for f in ds.frames(columns=["frame_id", "depth", "labels"])}
    cov, err = [], []
    for t in ps._files:
        for fid, z in ps.iter_task(t):
            trunk = gt[fid]["labels"] == 1
            ok = trunk & np.isfinite(z)
            cov.append(ok.sum() / max(1, trunk.sum()))
            err.append(np.abs(z[ok] - gt[fid]["depth"][ok]))
    err = np.concatenate(err)
    print(f"\nzed2i on the tiny dataset: trunk coverage {np.mean(cov):.2f}, median |error| {1000 * np.median(err):.0f} mm")
    assert np.mean(cov) > 0.2  # at 160 px (no resampling): 0
    assert np.median(err) < 0.05  # < 3 % at 1.8 m
