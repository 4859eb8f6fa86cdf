"""Run render jobs in Blender worker processes (``subprocess``: the CLI never imports bpy, and nothing forks
after ``import bpy``): each job in a fresh process (:func:`run_job`), or several jobs in sequence in one
process that resets Blender between them (:class:`RenderProcess`, the worker's ``--serve`` mode), which
saves the process start, Python imports and ``import bpy`` of every job but the first."""

from __future__ import annotations

import collections
import logging
import os
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

from orchardgen import atomic
from orchardgen.errors import InputError
from orchardgen.scene import protocol
from orchardgen.scene.objects import RenderJob

log = logging.getLogger("orchardgen.render")


class RenderFailed(RuntimeError):
    """The Blender worker exited with an error."""


class Stopped(RuntimeError):
    """A job stopped on request (``stop`` set) after a frame: the frames rendered so far are complete on disk, so
    the job resumes from there."""


def _end(proc: subprocess.Popen) -> None:
    """End a worker now (it ignores SIGTERM: its parent stops it between frames)."""
    proc.kill()
    proc.wait()


def _read_line(line: str, out: dict, on_frame) -> dict | None:
    """Take one stdout line of a worker into ``out``; returns a ``JOB-DONE`` record when the line is one."""
    line = protocol.unmix(line)
    try:
        p, t, sc, d = (protocol.parse_progress(line), protocol.parse_timing(line), protocol.parse_scene(line),
                       protocol.parse_job_done(line))
    except ValueError:  # chatter that merely contains a marker
        p = t = sc = d = None
    if p is not None:
        if on_frame:
            on_frame(p.done, p.total, p.frame_id, p.seconds)
    elif t is not None:
        out["frames"].append(t)
    elif sc is not None:
        out["scene"] = sc
    elif d is not None:
        return d
    else:
        log.debug("blender: %s", line.rstrip())
    return None


def run_job(job: RenderJob, job_path, on_frame: Callable[[int, int, str, float], None] | None = None,
            env: dict | None = None, renderer: "RenderProcess | None" = None, stop: threading.Event | None = None) -> dict:
    """Write the job file, render it in a worker process, and return its timings: a fresh process, or
    ``renderer``'s long-lived one (several jobs in sequence; its own environment).

    Returns ``{"scene": {...}, "frames": [{frame_id, render_s, exr_read_s, encode_s, frame_s}, ...],
    "process_s": wall seconds of the worker process}``. When ``stop`` is set, the worker is ended after the frame
    it is rendering (its files written) and :class:`Stopped` is raised.
    """
    if renderer is not None:
        return renderer.run(job, job_path, on_frame, stop)
    atomic.write_text(job_path, job.to_json())
    env = {**os.environ, **(env or {})}
    env.setdefault("PYTHONUNBUFFERED", "1")
    t0 = time.perf_counter()
    proc = subprocess.Popen(protocol.job_argv(job_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)
    out: dict = {"frames": [], "scene": {}}
    assert proc.stdout is not None
    for line in proc.stdout:
        _read_line(line, out, on_frame)
        if stop is not None and stop.is_set() and protocol.unmix(line).startswith(protocol.PROGRESS):
            _end(proc)
            raise Stopped(f"{job_path}: stopped after frame {len(out['frames'])} on request")
    stderr = proc.stderr.read() if proc.stderr else ""
    rc = proc.wait()
    out["process_s"] = time.perf_counter() - t0
    message = protocol.parse_input_error(stderr)
    if message is not None:
        Path(job_path).unlink(missing_ok=True)
        raise InputError(message)
    if rc != 0:
        tail = "\n".join(stderr.strip().splitlines()[-15:])
        raise RenderFailed(f"render worker for {job_path} exited with status {rc}:\n{tail}")
    Path(job_path).unlink(missing_ok=True)
    return out


class RenderProcess:
    """One worker process (``--serve``) that renders jobs in sequence: :meth:`run` has the same contract as
    :func:`run_job` (files written by the worker, timings returned, :class:`InputError` for bad input,
    :class:`RenderFailed` otherwise). The process starts with the first job and is replaced by a fresh one
    after ``max_jobs`` jobs (None: never), after a failed job, or when it died; :meth:`close` (or leaving the
    ``with`` block) ends it. Not for use from several threads at once: give each its own.

    ``process_s`` of a job is the wall time from handing it over to its answer, plus the process start when
    this job started the process; ``started`` says whether it did."""

    def __init__(self, env: dict | None = None, max_jobs: int | None = None):
        self.env = {**os.environ, **(env or {}), "PYTHONUNBUFFERED": "1"}
        self.max_jobs = max_jobs
        self.proc: subprocess.Popen | None = None
        self.jobs_in_process = 0
        self.processes_started = 0
        self._stderr: collections.deque = collections.deque(maxlen=40)
        self._drain: threading.Thread | None = None

    def __enter__(self) -> RenderProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _start(self) -> None:
        self._stderr = collections.deque(maxlen=40)
        self.proc = subprocess.Popen(protocol.serve_argv(), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=self.env, bufsize=1)
        tail, stream = self._stderr, self.proc.stderr

        def drain():  # stderr read all the time, so a chatty worker never blocks on a full pipe
            for line in stream:
                tail.append(line.rstrip("\n"))

        self._drain = threading.Thread(target=drain, daemon=True)
        self._drain.start()
        self.jobs_in_process = 0
        self.processes_started += 1

    def _stderr_tail(self) -> str:
        if self._drain is not None:
            self._drain.join(timeout=5)
        return "\n".join(list(self._stderr)[-15:])

    def run(self, job: RenderJob, job_path, on_frame: Callable[[int, int, str, float], None] | None = None,
            stop: threading.Event | None = None) -> dict:
        atomic.write_text(job_path, job.to_json())
        t0 = time.perf_counter()
        started = self.proc is None or self.proc.poll() is not None
        if started:
            self.close()
            self._start()
        proc = self.proc
        assert proc is not None and proc.stdin is not None and proc.stdout is not None
        out: dict = {"frames": [], "scene": {}, "started": started}
        done = None
        try:
            proc.stdin.write(f"{job_path}\n")
            proc.stdin.flush()
            while done is None:
                line = proc.stdout.readline()
                if not line:
                    break  # the process ended
                done = _read_line(line, out, on_frame)
                if done is None and stop is not None and stop.is_set() and \
                        protocol.unmix(line).startswith(protocol.PROGRESS):
                    self.proc = None
                    _end(proc)
                    raise Stopped(f"{job_path}: stopped after a frame on request")
        except (BrokenPipeError, OSError):
            done = None
        out["process_s"] = time.perf_counter() - t0
        if done is None:
            rc = proc.wait()
            self.proc = None
            raise RenderFailed(f"render worker for {job_path} exited with status {rc}:\n{self._stderr_tail()}")
        if done.get("job") != str(job_path):
            self.close()
            raise RenderFailed(f"render worker answered for {done.get('job')!r}, not for {job_path}")
        if done["status"] == "input-error":
            Path(job_path).unlink(missing_ok=True)
            raise InputError(done.get("message", "bad render job"))
        if done["status"] != "ok":
            self.close()  # a fresh process for the next job
            raise RenderFailed(f"render worker for {job_path} failed: {done.get('message', '?')}")
        Path(job_path).unlink(missing_ok=True)
        self.jobs_in_process += 1
        if self.max_jobs is not None and self.jobs_in_process >= self.max_jobs:
            self.close()
        return out

    def close(self) -> None:
        """End the worker process (end of stdin: it exits after its current job; killed if it does not)."""
        proc, self.proc = self.proc, None
        if proc is None:
            return
        try:
            if proc.stdin is not None:
                proc.stdin.close()
        except OSError:
            pass
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()


def list_devices(env: dict | None = None) -> dict[str, list[str]]:
    """The render devices Cycles reports, from a fresh worker process: device type → names."""
    res = subprocess.run(protocol.list_devices_argv(), capture_output=True, text=True,
                         env={**os.environ, **(env or {})})
    if res.returncode != 0:
        raise RuntimeError(f"listing devices failed: {res.stderr.strip().splitlines()[-1:]}")
    return protocol.parse_devices(res.stdout)
