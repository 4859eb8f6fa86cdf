"""Run render jobs, each in a fresh Blender worker process (``subprocess``: the CLI never imports bpy,
and nothing forks after ``import bpy``)."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

from orchardgen import atomic
from orchardgen.errors import InputError

log = logging.getLogger("orchardgen.render")


class RenderFailed(RuntimeError):
    """The Blender worker exited with an error."""


def run_job(job: dict, job_path, on_frame: Callable[[int, int, str, float], None] | None = None,
            env: dict | None = None) -> dict:
    """Write the job file, render it in a worker process, and return its timings.

    Returns ``{"scene": {...}, "frames": [{frame_id, render_s, exr_read_s, encode_s, frame_s}, ...],
    "process_s": wall seconds of the worker process}``.
    """
    import time

    atomic.write_text(job_path, json.dumps(job))
    env = {**os.environ, **(env or {})}
    env.setdefault("PYTHONUNBUFFERED", "1")
    cmd = [sys.executable, "-m", "orchardgen.render.worker", str(job_path)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    out: dict = {"frames": [], "scene": {}}
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith("PROGRESS "):
            _, done, total, fid, secs = line.split()
            if on_frame:
                on_frame(int(done), int(total), fid, float(secs))
        elif line.startswith("TIMING "):
            out["frames"].append(json.loads(line[7:]))
        elif line.startswith("SCENE "):
            out["scene"] = json.loads(line[6:])
        else:
            log.debug("blender: %s", line.rstrip())
    stderr = proc.stderr.read() if proc.stderr else ""
    rc = proc.wait()
    out["process_s"] = time.perf_counter() - t0
    marker = "ORCHARDGEN-INPUT-ERROR: "
    for line in stderr.splitlines():
        if line.startswith(marker):
            Path(job_path).unlink(missing_ok=True)
            raise InputError(line[len(marker):])
    if rc != 0:
        tail = "\n".join(stderr.strip().splitlines()[-15:])
        raise RenderFailed(f"render worker for {job_path} exited with status {rc}:\n{tail}")
    Path(job_path).unlink(missing_ok=True)
    return out
