"""Data integrity (issue 15, first wave): ids that become file names are checked, outputs never replace their
inputs, prediction sets are complete or absent (SIGKILL, failed imports, overlapping writers), job scripts
run what was tested."""

import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from orchardgen.errors import InputError
from tests.helpers import DATA, ROOT, calibration_json, run_process

RECIPE = DATA / "tiny_dataset.toml"


# ------------------------------------------------------------------------------------------------ ids


# ------------------------------------------------------------------------------- output == input


# ------------------------------------------------------------------------------- prediction sets

@pytest.fixture
def data(ref, tmp_path):
    d = tmp_path / "data"
    shutil.copytree(ref, d)
    return d


def _read_set(d, name):
    from orchardgen.depth.predictions import PredictionSet

    ps = PredictionSet(d, name)
    return {fid: a.copy() for t in ps._files for fid, a in ps.iter_task(t)}, ps.manifest


def _staging(d):
    s = Path(d) / "predictions" / ".staging~"
    return sorted(p.name for p in s.iterdir() if p.name != "lock") if s.is_dir() else []


def _write(d, name, value, tasks=None):
    from orchardgen import dataset
    from orchardgen.depth.predictions import Writer

    ds = dataset.open(d)
    w = Writer(d, name, "metric", {"test": value})
    for e in ds.shards if tasks is None else tasks:
        w.write_task(e["task_id"], ((f["frame_id"], np.full((f["height"], f["width"]), value, np.float32))
                                    for f in ds.frames(split=e["split"], tree=e["tree_id"], camera_set=e["camera_set"],
                                                       material=e["material"], columns=["frame_id", "width", "height"],
                                                       decode=False)))
    return w


@pytest.mark.blender
def test_set_names_and_manifest_task_ids_cannot_leave_the_folder(data, tmp_path):
    from orchardgen.depth.predictions import PredictionSet, Writer, set_dir

    for bad in ("..", ".", "../x", "/abs", "a/b", ".staging~"):
        with pytest.raises(InputError):
            set_dir(data, bad)
    w = Writer(data, "p", "metric", {})
    with pytest.raises(InputError, match="task_id"):
        w.write_task("../../../x", iter([("f", np.zeros((2, 2)))]))
    w.abort()
    assert not list(tmp_path.rglob("x.parquet"))
    _write(data, "p", 1.0).finish([], [])
    man = data / "predictions" / "p" / "predictions.json"
    doc = json.loads(man.read_text())
    doc["files"][0]["task_id"] = "../../../x"
    man.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"files\[0\]\.task_id"):
        PredictionSet(data, "p")
    # Every prediction-set writer goes through Writer.write_task: a dataset manifest naming ../../../x stops
    # `predictions infer` with a one-line error and writes nothing outside DATA.
    dj = data / "dataset.json"
    doc = json.loads(dj.read_text())
    doc["shards"][0]["task_id"] = "../../../x"
    dj.write_text(json.dumps(doc))
    res = run_process("predictions", "infer", data, "--predictor", "test-luma", "--name", "q")
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert not list(tmp_path.rglob("x.parquet")) and not (data / "predictions" / "q").exists()


@pytest.mark.blender
def test_overlapping_writers_and_failed_writers_leave_whole_sets(data):
    from orchardgen import dataset

    _write(data, "o", 1.0).finish([], [])
    first, man1 = _read_set(data, "o")
    assert all(np.all(a == 1.0) for a in first.values())
    shards = dataset.open(data).shards
    a = _write(data, "o", 2.0, shards[:2])  # A starts, B starts, B finishes, A finishes: A's set, whole
    b = _write(data, "o", 3.0)
    b.finish([], [])
    got, _ = _read_set(data, "o")
    assert set(got) == set(first) and all(np.all(v == 3.0) for v in got.values())
    _write(data, "o", 2.0, shards[2:]).abort()  # an aborted writer changes nothing
    for e in shards[2:]:
        a.write_task(e["task_id"], ((fid, np.full_like(v, 2.0)) for fid, v in got.items()
                                    if fid.startswith(e["task_id"] + ".")))
    a.finish([], [])
    got, man = _read_set(data, "o")
    assert set(got) == set(first) and all(np.all(v == 2.0) for v in got.values())
    assert man["generation"] != man1["generation"] and _staging(data) == []
    # A writer that dies with an exception leaves the old set as it was and no staging folder.
    w = _write(data, "o", 9.0, shards[:1])
    del w
    assert _staging(data) == []
    got2, man2 = _read_set(data, "o")
    assert man2 == man and all(np.all(v == 2.0) for v in got2.values())


@pytest.mark.blender
def test_rename_dance_where_no_exchange_and_recovery_of_a_cut_swap(data, monkeypatch):
    from orchardgen.depth import predictions as P

    monkeypatch.setattr(P, "_exchange", lambda a, b: False)  # a file system without renameat2 exchange
    _write(data, "f", 1.0).finish([], [])
    _write(data, "f", 2.0).finish([], [])
    assert all(np.all(v == 2.0) for v in _read_set(data, "f")[0].values()) and _staging(data) == []
    real, calls = os.rename, []

    def cut(a, b):  # the process dies between "old aside" and "new in"
        calls.append(a)
        if len(calls) == 2:
            raise OSError(5, "simulated crash")
        return real(a, b)

    monkeypatch.setattr(P.os, "rename", cut)
    with pytest.raises(OSError):
        _write(data, "f", 3.0).finish([], [])
    monkeypatch.setattr(P.os, "rename", real)
    assert not (data / "predictions" / "f").exists()
    got, _ = _read_set(data, "f")  # the next reader puts the old set back
    assert all(np.all(v == 2.0) for v in got.values()) and (data / "predictions" / "f").is_dir()
    assert _staging(data) == []


@pytest.mark.blender
def test_reader_refuses_a_set_rewritten_under_it(data):
    from orchardgen.depth.predictions import PredictionSet

    _write(data, "r", 1.0).finish([], [])
    ps = PredictionSet(data, "r")
    first = next(iter(ps._files))
    _write(data, "r", 2.0).finish([], [])
    with pytest.raises(InputError, match="rewritten while being read"):
        list(ps.iter_task(first))
    assert all(np.all(v == 2.0) for v in _read_set(data, "r")[0].values())


@pytest.mark.blender
def test_failed_import_keeps_the_old_set(data, tmp_path):
    from orchardgen import dataset

    files = tmp_path / "pred"
    files.mkdir()
    fids = [f["frame_id"] for f in dataset.open(data).frames(columns=["frame_id"], decode=False)]
    for fid in fids:
        np.save(files / f"{fid}.npy", np.full((120, 160), 4.0, np.float32))
    res = run_process("predictions", "import", data, "--name", "imp", "--from", files)
    assert res.returncode == 0, res.stderr
    before, man = _read_set(data, "imp")
    np.save(files / f"{fids[-1]}.npy", np.zeros((120, 160), dtype=[("a", "f4"), ("b", "f4")]))
    for fid in fids[:-1]:
        np.save(files / f"{fid}.npy", np.full((120, 160), 5.0, np.float32))
    res = run_process("predictions", "import", data, "--name", "imp", "--from", files)
    assert res.returncode == 2 and "dtype" in res.stderr and "Traceback" not in res.stderr, res.stderr
    after, man2 = _read_set(data, "imp")
    assert man2 == man and all(np.array_equal(before[k], after[k]) for k in before)
    assert _staging(data) == []


@pytest.mark.blender
def test_calibrate_apply_in_place_rewrites_whole(data, tmp_path):
    _write(data, "c", 1.5).finish([], [])
    calib = calibration_json(alpha=2.0, beta=0.5, pred="c")
    (tmp_path / "calib.json").write_text(json.dumps(calib))
    res = run_process("predictions", "calibrate", data, "--calib", tmp_path / "calib.json", "--pred", "c", "--name", "c")
    assert res.returncode == 0, res.stderr
    got, man = _read_set(data, "c")
    assert man["source"]["calibrated_from"] == "c" and all(np.allclose(v, 3.5) for v in got.values())


SLOW_PREDICT = """
import sys, time
from orchardgen.depth import predictor as P
real = P.LumaPredictor.predict
def slow(self, images):
    time.sleep(0.25)
    return real(self, images)
P.LumaPredictor.predict = slow
from orchardgen.cli import cli
cli(sys.argv[1:], prog_name="orchardgen")
"""


@pytest.mark.blender
def test_sigkill_of_predict_mid_run_keeps_the_old_set_whole(data):
    res = run_process("predictions", "infer", data, "--predictor", "test-vignette", "--name", "p")
    assert res.returncode == 0, res.stderr
    old, man = _read_set(data, "p")
    proc = subprocess.Popen([sys.executable, "-c", SLOW_PREDICT, "predictions", "infer", str(data), "--predictor",
                             "test-luma", "--name", "p"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    staging = data / "predictions" / ".staging~"
    deadline = time.monotonic() + 120
    try:
        while not list(staging.glob("p~new~*/*.parquet")):  # one task written, the next under way
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the slow predict never wrote a task"
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    got, man2 = _read_set(data, "p")  # the old set, whole
    assert man2 == man and set(got) == set(old) and all(np.array_equal(got[k], old[k]) for k in old)
    assert len(_staging(data)) == 1  # the dead writer's folder ...
    res = run_process("predictions", "infer", data, "--predictor", "test-luma", "--name", "p")
    assert res.returncode == 0, res.stderr
    assert _staging(data) == []  # ... is cleaned by the next writer, whose set is whole
    new, man3 = _read_set(data, "p")
    assert set(new) == set(old) and man3["source"]["predictor"] == "test-luma"
    assert not any(np.array_equal(new[k], old[k]) for k in old)


# ------------------------------------------------------------------------------- cluster jobs

def test_sbatch_values_are_quoted_and_newlines_refused(tmp_path):
    from orchardgen.cluster.resources import Resources
    from orchardgen.dataset import submit

    out = tmp_path / "da ta $(touch pwned)"
    text = submit.sbatch_script(RECIPE, out, num_tasks=2, res=Resources.of(partition="gpu", cpus_per_task=4))
    assert shlex.quote(str(out.resolve())) in text and "#SBATCH --partition=gpu" in text
    assert submit.interpreter() == os.path.abspath(sys.executable)
    assert f"cmd=({shlex.quote(os.path.abspath(sys.executable))} -m orchardgen.cluster.job dataset build" in text
    for kw in ({"partition": "cpu\nrm -rf ~"}, {"partition": "a\\b"}, {"partition": "gpu a"}):
        with pytest.raises(InputError, match="--partition"):
            Resources.of(**kw)
    with pytest.raises(InputError, match="--out"):
        submit.sbatch_script(RECIPE, tmp_path / "a\nb", num_tasks=2)
    res = run_process("dataset", "submit", RECIPE, "--out", tmp_path / "x\ny", "--emit-sbatch", tmp_path / "s.sh")
    assert res.returncode == 2 and "line break" in res.stderr and not (tmp_path / "s.sh").exists()
    assert not [p for p in tmp_path.iterdir() if "\n" in p.name]
    res = run_process("dataset", "submit", RECIPE, "--out", tmp_path / "d", "--emit-sbatch", tmp_path / "s.sh",
                      "--partition", "cpu\necho pwned")
    assert res.returncode == 2 and not (tmp_path / "s.sh").exists()
    recipe = tmp_path / "r.toml"  # output == input: the script would replace the recipe it was made from
    recipe.write_text("x")
    with pytest.raises(InputError, match="--emit-sbatch"):
        submit.check_values(recipe, tmp_path / "d", script=recipe)


@pytest.mark.blender
def test_emitted_sbatch_script_runs_as_slurm_would(tmp_path):
    """The script's command is the venv's own python: it runs with no PATH or VIRTUAL_ENV help."""
    out = tmp_path / "da ta"
    script = tmp_path / "job.sbatch"
    res = run_process("dataset", "submit", RECIPE, "--out", out, "--emit-sbatch", script, "--array-size", "1")
    assert res.returncode == 0, res.stderr
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "SLURM_ARRAY_TASK_ID": "0",
           **{k: os.environ[k] for k in ("PYTHONPATH",) if k in os.environ}}  # a checkout run from source
    res = subprocess.run(["bash", str(script)], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert not (tmp_path / "pwned").exists()
    res = run_process("dataset", "status", out, "--json")
    assert res.returncode == 0, res.stderr
    st = json.loads(res.stdout)
    assert not st["failed"] and not st["missing"] and (out / "dataset.json").is_file()


def test_submitit_jobs_run_this_environments_python(tmp_path, monkeypatch):
    from orchardgen.cluster.resources import Resources
    from orchardgen.dataset import submit

    fake = tmp_path / "bin"  # submitit's SLURM executor wants an srun on PATH; it is never called here
    fake.mkdir()
    (fake / "srun").write_text("#!/bin/sh\nexit 1\n")
    (fake / "srun").chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake}{os.pathsep}{os.environ.get('PATH', '')}")
    want = shlex.quote(os.path.abspath(sys.executable))
    for executor in ("slurm", "local"):
        ex = submit.make_executor(tmp_path, executor=executor, res=Resources.of(partition="cpu"))
        inner = getattr(ex, "_executor", ex)
        assert inner.python == want
    slurm = submit.make_executor(tmp_path, executor="slurm")._executor
    assert slurm._submitit_command_str.startswith(f"{want} -u -m submitit.core._submit")
    # The command each job runs imports orchardgen in a bare environment (what a compute node gives it).
    res = subprocess.run([os.path.abspath(sys.executable), "-c", "import orchardgen.dataset.submit"],
                         env={"PATH": "/usr/bin:/bin"}, cwd=tmp_path, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    with pytest.raises(InputError, match="--partition"):
        Resources.of(partition="a\nb")


def test_submit_passes_the_trees_folder_to_every_job(tmp_path):
    """A recipe planned with --trees DIR (the paper's recipes) is submitted with it: the plan is made from
    that folder and the emitted script's build command names it."""
    from orchardgen.dataset import submit

    out, script = tmp_path / "spur", tmp_path / "s.sh"
    recipe = ROOT / "datasets" / "paper_spur.toml"
    res = run_process("dataset", "submit", recipe, "--out", out, "--trees", ROOT / "trees", "--emit-sbatch", script,
                      "--array-size", "3")
    assert res.returncode == 0, res.stderr
    build_line = next(line for line in script.read_text().splitlines() if line.startswith("cmd=("))
    assert build_line.endswith(f"--num-tasks 3 --trees {ROOT / 'trees'} --tasks-per-process auto)")
    assert json.loads((out / "plan.json").read_text())["totals"]["tasks"] == 84
    assert "--trees" not in submit.sbatch_script(RECIPE, out, num_tasks=1)
    with pytest.raises(InputError, match="--trees: must not contain control characters"):
        submit.sbatch_script(RECIPE, out, num_tasks=1, trees_dir=tmp_path / "a\nb")
