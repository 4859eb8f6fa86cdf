"""Render devices: the auto order, the absent-device error, what is recorded, CPU against GPU."""

import json
import subprocess
import sys

import numpy as np
import pytest

from tests.helpers import DATA, ROOT, TINY, run_process
from tests.helpers.render import render_jobs


def _cycles_devices():
    res = subprocess.run([sys.executable, "-m", "orchardgen.render.worker", "--list-devices"], capture_output=True,
                         text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


pytestmark = pytest.mark.blender


def test_enumeration_in_a_fresh_process():
    found = _cycles_devices()
    assert "CPU" in found and found["CPU"]
    res = run_process("scene", "devices")
    assert res.returncode == 0 and "--render-device auto would use:" in res.stdout


def test_absent_device_is_a_one_line_error(tmp_path):
    found = _cycles_devices()
    missing = next((d for d in ("optix", "cuda", "hip") if d.upper() not in found), None)
    if missing is None:
        pytest.skip("every GPU type is present")
    out = tmp_path / "out"
    res = run_process("scene", "render", "--recipe", DATA / "small_scene.toml", "--tree", TINY, "--out", out,
                      "--render-device", missing, "--camera-set", "front")
    assert res.returncode == 2
    assert res.stderr.strip() == (f"orchardgen: error: --render-device {missing}: Cycles reports no {missing.upper()} device"
                                  f" here (it reports: {', '.join(f'{k} ({len(v)})' for k, v in found.items() if k != 'CPU') or 'no GPU'})")
    assert not out.exists()


def test_device_is_recorded_in_frames_and_sidecars(ref):
    sc = json.loads(next((ref / "sidecars").glob("*.json")).read_text())
    found = _cycles_devices()
    expected = next((t.lower() for t in ("OPTIX", "CUDA", "HIP") if t in found), "cpu")
    assert sc["device"] == [expected] and sc["device_info"]["names"]
    from orchardgen import dataset

    f = next(dataset.open(ref).frames())
    assert f["meta"]["render"]["device"] == expected and f["meta"]["render"]["device_info"]["requested"] == "auto"


def test_gpu_depth_and_labels_match_cpu(tmp_path):
    found = _cycles_devices()
    gpu = next((t.lower() for t in ("OPTIX", "CUDA", "HIP") if t in found), None)
    if gpu is None:
        pytest.skip("Cycles reports no GPU on this machine: the CPU/GPU comparison needs one")
    from orchardgen import frames

    outs = {}
    for dev in ("cpu", gpu):
        def edit(job, dev=dev):
            job["settings"]["device"] = dev
            return job
        d = render_jobs(tmp_path / dev, DATA / "geometry_scene.toml", edit=edit)
        outs[dev] = {fid: frames.read(d, fid) for fid in frames.list_ids(d)}
    for fid, f in outs["cpu"].items():
        g = outs[gpu][fid]
        assert np.abs(f["depth"] - g["depth"]).max() <= 1e-5
        assert np.array_equal(f["labels"], g["labels"])
