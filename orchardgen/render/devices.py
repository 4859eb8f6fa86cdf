"""Cycles render devices: what Cycles reports in this process, and the choice for a job.

``auto`` picks OptiX, then CUDA, then HIP, then the CPU. Asking for a device type that Cycles does not
report is an error, never a silent CPU run (:class:`DeviceMissing`, which the worker reports with the
protocol's input-error marker). The worker's ``--list-devices`` is :func:`list_devices_main`; its line
format is :mod:`orchardgen.scene.protocol`.
"""

from __future__ import annotations

import shutil
import subprocess

from orchardgen.scene import protocol
from orchardgen.vocab import CYCLES_GPU_TYPES


class DeviceMissing(Exception):
    pass


def enumerate_devices(bpy) -> dict[str, list[str]]:
    """{'OPTIX': [names], 'CUDA': [...], 'HIP': [...], 'CPU': [...]} as Cycles reports them."""
    prefs = bpy.context.preferences.addons["cycles"].preferences
    out: dict[str, list[str]] = {}
    for t in CYCLES_GPU_TYPES:
        try:
            prefs.compute_device_type = t
        except TypeError:  # not compiled into this build
            continue
        prefs.refresh_devices()
        names = [d.name for d in prefs.devices if d.type == t]
        if names:
            out[t] = names
    prefs.compute_device_type = "NONE"
    prefs.refresh_devices()
    out["CPU"] = [d.name for d in prefs.devices if d.type == "CPU"] or ["CPU"]
    return out


def list_devices_main() -> int:
    """``python -m orchardgen.render.worker --list-devices``: print what Cycles reports (the parent reads
    it with :func:`orchardgen.scene.protocol.parse_devices`)."""
    import bpy

    print(protocol.format_devices(enumerate_devices(bpy)), flush=True)
    return 0


def pick(wanted: str, available: dict[str, list[str]]) -> str:
    """The Cycles device type to use for ``wanted`` (one of :data:`orchardgen.vocab.RENDER_DEVICES`)."""
    if wanted == "auto":
        return next((t for t in CYCLES_GPU_TYPES if t in available), "CPU")
    t = wanted.upper()
    if t == "CPU":
        return "CPU"
    if t not in available:
        seen = ", ".join(f"{k} ({len(v)})" for k, v in available.items() if k != "CPU") or "no GPU"
        raise DeviceMissing(f"--render-device {wanted}: Cycles reports no {t} device here (it reports: {seen})")
    return t


def driver_version() -> str | None:
    exe = shutil.which("nvidia-smi")
    if not exe:
        return None
    try:
        out = subprocess.run([exe, "--query-gpu=driver_version", "--format=csv,noheader"], capture_output=True,
                             text=True, timeout=10)
        return out.stdout.strip().splitlines()[0] if out.returncode == 0 and out.stdout.strip() else None
    except (OSError, subprocess.SubprocessError):
        return None


def configure(bpy, scene, wanted: str) -> dict:
    """Set the scene to render on the chosen device; return what was chosen (for the frame metadata)."""
    available = enumerate_devices(bpy)
    t = pick(wanted, available)
    prefs = bpy.context.preferences.addons["cycles"].preferences
    if t == "CPU":
        prefs.compute_device_type = "NONE"
        scene.cycles.device = "CPU"
        names = available["CPU"]
    else:
        prefs.compute_device_type = t
        prefs.refresh_devices()
        for d in prefs.devices:
            d.use = d.type == t
        scene.cycles.device = "GPU"
        names = available[t]
    return {"requested": wanted, "device": t.lower(), "names": names,
            "driver": driver_version() if t in ("OPTIX", "CUDA") else None,
            "available": {k: len(v) for k, v in available.items()}}
