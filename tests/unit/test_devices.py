"""Render devices: the auto order, the absent-device error, what is recorded, CPU against GPU.

Here: the tests of it that start no process and render nothing; the rest is in tests/e2e/test_devices.py.
"""


import pytest

from orchardgen.render.devices import DeviceMissing, pick


def test_auto_order_and_missing_devices():
    everything = {"OPTIX": ["A"], "CUDA": ["A"], "HIP": ["B"], "CPU": ["cpu"]}
    assert pick("auto", everything) == "OPTIX"
    assert pick("auto", {"CUDA": ["A"], "HIP": ["B"], "CPU": ["cpu"]}) == "CUDA"
    assert pick("auto", {"HIP": ["B"], "CPU": ["cpu"]}) == "HIP"
    assert pick("auto", {"CPU": ["cpu"]}) == "CPU"
    assert pick("cpu", everything) == "CPU" and pick("hip", everything) == "HIP"
    with pytest.raises(DeviceMissing, match="--render-device optix: Cycles reports no OPTIX device here"):
        pick("optix", {"CUDA": ["A"], "CPU": ["cpu"]})


pytestmark = pytest.mark.blender


