"""What is read is what was written (issue 15, second wave): ids checked where they are read and joined into
paths through one helper (nothing written outside its folder), Parquet page checksums verified on read,
``dataset validate`` checking sidecars, every column's decoded form and unreadable shards, damaged
dataset.json / plan.json / sidecars as one-line errors, atomic writes naming their file, bounded sizes.

Each test copies the session's reference dataset (``ref``) before damaging it."""

import errno
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from orchardgen.dataset import shard as shards
from orchardgen.errors import InputError

pytestmark = pytest.mark.blender  # the reference dataset is rendered once per session


# ----------------------------------------------------------------------------------------------- helpers

@pytest.fixture
def data(ref, tmp_path):
    d = tmp_path / "data"
    shutil.copytree(ref, d)
    return d


def _manifest(d: Path) -> dict:
    return json.loads((d / "dataset.json").read_text())


def _sidecar_file(d: Path, task_id: str) -> Path:
    return d / "sidecars" / f"{task_id}.json"


def _rewrite(d: Path, k: int, edit) -> dict:
    """Rewrite shard ``k`` of the manifest with ``edit(rows)`` (a list of row dicts, edited in place), as a
    build would have written it: page checksums on, the manifest and the sidecar updated to the new file (so
    sha256, sizes and rows agree and only the content can be wrong)."""
    man = _manifest(d)
    e = man["shards"][k]
    p = d / e["path"]
    pf = pq.ParquetFile(p)
    md = json.loads(pf.schema_arrow.metadata[b"orchardgen"])
    rows = pf.read().to_pylist()
    edit(rows)
    shards.write(p, iter(rows), len(rows), md)
    e.update(bytes=p.stat().st_size, sha256=shards.sha256_file(p), rows=len(rows))
    (d / "dataset.json").write_text(json.dumps(man, indent=1))
    sc = json.loads(_sidecar_file(d, e["task_id"]).read_text())
    sc.update(bytes=e["bytes"], sha256=e["sha256"], rows=e["rows"], frames=[r["frame_id"] for r in rows])
    _sidecar_file(d, e["task_id"]).write_text(json.dumps(sc, indent=1))
    return e


def _one_line(res, *needles) -> str:
    """Exit 2, no traceback, one error line that names what it should."""
    err = res.stderr
    assert res.exit_code == 2, (res.exit_code, res.output, err)
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if "error" in ln.lower()]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def _files_under(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


def _column_chunk(path: Path, name: str) -> tuple[int, int]:
    """(offset, length) of column ``name``'s data in the file's first row group."""
    rg = pq.ParquetFile(path).metadata.row_group(0)
    for i in range(rg.num_columns):
        c = rg.column(i)
        if c.path_in_schema == name:
            return c.data_page_offset, c.total_compressed_size
    raise KeyError(name)


def _flip(path: Path, offset: int) -> None:
    b = bytearray(path.read_bytes())
    b[offset] ^= 0x01
    path.write_bytes(bytes(b))


# ------------------------------------------------------------------ ids read from shards and manifests

@pytest.mark.parametrize("bad", ["../../x", "ABS"], ids=["dotdot", "absolute"])
def test_frame_id_that_leaves_its_folder_is_refused_and_nothing_is_written_outside(data, tmp_path, cli, bad):
    bad = str(tmp_path / "abs_target") if bad == "ABS" else bad

    def edit(rows):
        rows[0]["frame_id"] = bad
        meta = json.loads(rows[0]["meta_json"])
        meta["frame_id"] = bad
        rows[0]["meta_json"] = json.dumps(meta, sort_keys=True)

    _rewrite(data, 0, edit)
    res = cli("dataset", "validate", data)  # before: "valid"
    assert res.exit_code == 1 and "frame_id: must be" in res.output, res.output
    before = _files_under(tmp_path)
    outs = {}
    for cmd in ("export", "preview", "rectify"):
        outs[cmd] = tmp_path / "o1" / "o2" / cmd
        _one_line(cli("dataset", cmd, data, "--out", outs[cmd]), "frame_id")
    written = {p for p in _files_under(tmp_path) - before if not any(o in p.parents for o in outs.values())}
    assert written == set(), written
    assert not (tmp_path / "abs_target.rgb.png").exists() and not (tmp_path / "o1" / "x.rgb.png").exists()
    from orchardgen import dataset

    with pytest.raises(InputError, match="frame_id: must be"):
        list(dataset.open(data).frames(columns=["frame_id"]))


@pytest.mark.parametrize("field,value", [("task_id", "../../../x"), ("tree_id", ".."), ("split", "/abs"),
                                         ("path", "../../outside.parquet")])
def test_manifest_ids_and_paths_that_leave_the_dataset_are_refused(data, tmp_path, cli, field, value):
    man = _manifest(data)
    man["shards"][0][field] = value
    (data / "dataset.json").write_text(json.dumps(man))
    for args in (("dataset", "validate", data), ("dataset", "info", data),
                 ("dataset", "export", data, "--out", tmp_path / "exp"),
                 ("predictions", "infer", data, "--predictor", "test-luma", "--name", "q")):
        _one_line(cli(*args), "dataset.json", f"shards[0].{field}")
    assert not list(tmp_path.rglob("x.parquet")) and not (data / "predictions" / "q").exists()
    assert not (tmp_path / "exp").exists()


def test_validate_checks_every_id_column_and_the_task(data, cli):
    def edit(rows):
        rows[0]["group_id"] = "../g"
        rows[1]["tree_id"] = "a/b"
        rows[1]["material"] = "oak"  # valid id, but not the shard's

    e = _rewrite(data, 1, edit)
    out = cli("dataset", "validate", data).output
    assert "group_id: must be" in out and "tree_id: must be" in out, out
    assert e["path"] in out


# ----------------------------------------------------------------------------- page checksums on read

def test_flipped_byte_in_a_depth_page_is_refused_by_every_reader(data, tmp_path, cli):
    from orchardgen import dataset
    from orchardgen.depth.predictions import PredictionSet, Writer

    ds = dataset.open(data)
    w = Writer(data, "p", "metric", {"test": True})
    for e in ds.shards:
        w.write_task(e["task_id"], ((f["frame_id"], f["depth"] * 0.5 + 0.1) for f in ds.rows(e, ["frame_id", "depth"])))
    w.finish([], [])
    assert cli("calibrate", "fit", data, "--pred", "p", "--out", tmp_path / "ok.json").exit_code == 0
    e = ds.shards[0]
    p = data / e["path"]
    off, n = _column_chunk(p, "depth")
    _flip(p, off + n // 2)
    with pytest.raises(InputError, match=f"{p.name}: damaged shard"):
        list(dataset.open(data).frames(columns=["depth"]))
    with pytest.raises(InputError, match="damaged shard"):
        list(dataset.open(data).rows(e))
    with pytest.raises(InputError, match="damaged shard"):  # even a column whose pages are intact: its sha256
        next(dataset.open(data).rows(e, ["frame_id"]))
    fid = json.loads(_sidecar_file(data, e["task_id"]).read_text())["frames"][0]
    with pytest.raises(InputError, match="damaged shard"):
        dataset.open(data).get(fid)
    _one_line(cli("calibrate", "fit", data, "--pred", "p", "--out", tmp_path / "bad.json"), p.name)
    assert not (tmp_path / "bad.json").exists()
    assert cli("dataset", "validate", data).exit_code == 1
    # The prediction writer writes page checksums too, and the prediction reader verifies them.
    ps = PredictionSet(data, "p")
    q = ps._files[e["task_id"]]
    off, n = _column_chunk(q, "pred")
    _flip(q, off + n // 2)
    with pytest.raises(InputError, match=f"{q.name}: damaged prediction file"):
        list(PredictionSet(data, "p").iter_task(e["task_id"]))


# -------------------------------------------------------------------------------- validate checks more

def test_validate_checks_sidecars_against_shards_and_manifest(data, cli):
    man = _manifest(data)
    a, b = man["shards"][0]["task_id"], man["shards"][1]["task_id"]
    _sidecar_file(data, a).unlink()  # deleted
    shutil.copy(_sidecar_file(data, b), _sidecar_file(data, man["shards"][2]["task_id"]))  # swapped
    sc = json.loads(_sidecar_file(data, b).read_text())
    sc["rows"] += 1
    sc["frames"].append(sc["frames"][-1] + "x")
    _sidecar_file(data, b).write_text(json.dumps(sc))  # row count off
    res = cli("dataset", "validate", data)
    assert res.exit_code == 1
    out = res.output
    assert f"sidecars/{a}.json: missing" in out, out
    assert f"sidecars/{man['shards'][2]['task_id']}.json: task_id" in out and "another task's" in out, out
    assert f"sidecars/{b}.json: rows" in out and "its sidecar says" in out, out


@pytest.mark.parametrize("damage", ["truncated", "zero_bytes", "no_footer"])
def test_validate_reports_unreadable_shards_as_problems(data, cli, damage):
    e = _manifest(data)["shards"][0]
    p = data / e["path"]
    raw = p.read_bytes()
    p.write_bytes({"truncated": raw[: len(raw) // 2], "zero_bytes": b"", "no_footer": raw[:-8]}[damage])
    res = cli("dataset", "validate", data)
    assert res.exit_code == 1 and "Traceback" not in res.output, res.output
    assert any(e["path"] in ln and ("cannot be read" in ln or "empty file" in ln) for ln in res.output.splitlines())
    _one_line(cli("dataset", "export", data, "--out", data.parent / "exp"), p.name)


def _png16(h, w):
    import cv2

    ok, buf = cv2.imencode(".png", np.zeros((h, w), np.uint16))
    return buf.tobytes()


@pytest.mark.parametrize("column,value,words", [
    ("labels_png", "PNG16", "8-bit single-channel"),
    ("depth", b"\0" * 7, "not a whole number of float32"),
    ("width", 0, "width must be an integer in 1..16384"),
    ("height", 1 << 20, "height must be an integer in 1..16384"),
    ("meta_json", "[1, 2]", "meta_json must be a JSON object"),
    ("camera_params", "{", "camera_params"),
    ("shot", -1, "shot must be an integer >= 0"),
    ("view", "../l", "view must be"),
])
def test_validate_checks_each_column_through_the_table(data, cli, column, value, words):
    def edit(rows):
        rows[0][column] = _png16(rows[0]["height"], rows[0]["width"]) if value == "PNG16" else value

    e = _rewrite(data, 0, edit)
    res = cli("dataset", "validate", data)
    assert res.exit_code == 1 and "Traceback" not in res.output, res.output
    assert any(e["path"] in ln and words in ln for ln in res.output.splitlines()), res.output


# ----------------------------------------------------------- damaged internal JSON: one loader per kind

@pytest.mark.parametrize("content", ["[]", b"\xff\xfe{", "DIR", '{"schema": "S", "tasks": 5}'],
                         ids=["shape", "utf8", "folder", "fields"])
@pytest.mark.parametrize("kind", ["dataset.json", "plan.json", "sidecar"])
def test_damaged_manifest_plan_and_sidecar_are_one_line_errors(data, cli, kind, content):
    man = _manifest(data)
    target = _sidecar_file(data, man["shards"][0]["task_id"]) if kind == "sidecar" else data / kind
    schema = {"dataset.json": "orchardgen.dataset-manifest/1", "plan.json": "orchardgen.plan/1",
              "sidecar": shards.SIDECAR_SCHEMA}[kind]
    target.unlink()
    if content == "DIR":
        target.mkdir()
    elif isinstance(content, bytes):
        target.write_bytes(content)
    else:
        target.write_text(content.replace('"S"', json.dumps(schema)))
    cmds = {"dataset.json": [("dataset", "info", data), ("dataset", "validate", data)],
            "plan.json": [("dataset", "status", data), ("dataset", "finalize", data)],
            "sidecar": [("dataset", "status", data), ("dataset", "finalize", data)]}[kind]
    for args in cmds:
        _one_line(cli(*args), target.name)
    if kind == "sidecar":  # validate names it as a problem
        res = cli("dataset", "validate", data)
        assert res.exit_code == 1 and f"sidecars/{target.name}" in res.output, res.output


def test_edited_plan_is_refused(data, cli):
    plan = json.loads((data / "plan.json").read_text())
    plan["tasks"][0]["tree_file"] = "../../elsewhere.json"
    (data / "plan.json").write_text(json.dumps(plan))
    _one_line(cli("dataset", "status", data), "plan.json", "tasks[0].tree_file")
    plan["tasks"][0]["tree_file"] = f"trees/{plan['tasks'][0]['tree_id']}.json"
    plan["tasks"][0]["frames"] = 1  # a well-formed edit: the plan no longer matches its sha256
    (data / "plan.json").write_text(json.dumps(plan))
    _one_line(cli("dataset", "status", data), "plan.json", "sha256")


# ------------------------------------------------------------------------ atomic writes name their file

def test_atomic_write_errors_name_the_target(tmp_path, monkeypatch):
    import os

    from orchardgen import atomic
    from orchardgen.errors import describe

    target = tmp_path / "out" / "doc.json"

    def full(*a):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError) as info:
        atomic.write_text(target, "x")
    assert info.value.filename == str(target) and info.value.errno == errno.ENOSPC
    assert str(target) in describe(info.value) and "no space left" in describe(info.value)
    monkeypatch.undo()
    with pytest.raises(OSError) as info:  # a writer inside (pyarrow) that names no file
        with atomic.atomic_path(target):
            raise OSError(errno.ENOSPC, "Error writing bytes to file")
    assert info.value.filename == str(target)
    assert not target.exists() and not list(target.parent.glob(".*.tmp"))


# ------------------------------------------------------------------------------------- numbers, sizes

def test_numeric_options_are_bounded_before_anything_runs(data, tmp_path, cli):
    _one_line(cli("predictions", "tile", data, "--predictor", "test-luma", "--name", "t", "--overlap", "nan"), "--overlap")
    for cmd in (("predictions", "tile", data), ("predictions", "infer", data)):
        _one_line(cli(*cmd, "--predictor", "test-luma", "--name", "t", "--input-size", "100000"),
                  "--input-size", "4096")
    _one_line(cli("dataset", "rectify", data, "--out", tmp_path / "r", "--width", "100000"), "--width")
    from orchardgen.rectify import check_size

    with pytest.raises(InputError, match="more than"):
        check_size(16384, 16384)
    run = tmp_path / "run"
    _one_line(cli("da2", "train", data, "--out", run, "--init", "tiny", "--max-steps", "1", "--device", "meta"),
              "--device")
    assert not run.exists()


def test_prediction_import_reads_each_shard_through_rows(data, tmp_path, monkeypatch):
    from orchardgen import dataset
    from orchardgen.dataset.reader import Dataset
    from orchardgen.depth.importers import import_dir
    from orchardgen.depth.predictions import PredictionSet

    src = tmp_path / "src"
    src.mkdir()
    for f in dataset.open(data).frames(columns=["frame_id", "width", "height"], decode=False):
        np.save(src / f"{f['frame_id']}.npy", np.full((f["height"], f["width"]), 2.0, np.float32))

    def no(*a, **kw):
        raise AssertionError("import re-selected a shard through Dataset.frames")

    monkeypatch.setattr(Dataset, "frames", no)
    doc = import_dir(data, "imp", src, "{frame_id}.npy")
    assert doc["frames"] == 12 and not doc["missing"]
    ps = PredictionSet(data, "imp")
    assert all(np.all(a == 2.0) for t in ps._files for _, a in ps.iter_task(t))
