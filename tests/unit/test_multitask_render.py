"""Several tasks in one render process (``dataset build --tasks-per-process``, the worker's ``--serve``):
the shards are byte for byte those of one process per task, also after a SIGKILL during the second task
and a rerun; the process protocol's answers; option errors.

Here: the tests of it that start no process and render nothing; the rest is in tests/e2e/test_multitask_render.py.
"""


import pytest

from orchardgen.scene import protocol


def test_protocol_round_trip():
    assert protocol.parse_argv([protocol.SERVE]) == ("serve", None)
    assert protocol.serve_argv("py")[-1] == protocol.SERVE
    line = protocol.format_job_done("/x/.job.json", "input-error", "bad\nthing")
    assert protocol.parse_job_done(line) == {"job": "/x/.job.json", "status": "input-error", "message": "bad thing"}
    assert protocol.parse_job_done("PROGRESS 1 2 a 0.1") is None
    with pytest.raises(ValueError):
        protocol.format_job_done("/x", "maybe")


def test_auto_amortises_small_tasks_only():
    from orchardgen.dataset.build import AUTO_TASKS_PER_PROCESS, resolve_tasks_per_process
    from orchardgen.errors import InputError

    def plan(gt_only, samples, resolution, frames):
        return {"render": {"gt_only": gt_only, "samples": samples, "resolution": resolution},
                "tasks": [{"frames": frames}]}

    assert resolve_tasks_per_process("auto", plan(True, 1, [1920, 1080], 60)) == AUTO_TASKS_PER_PROCESS
    assert resolve_tasks_per_process("auto", plan(False, 2, [160, 120], 2)) == AUTO_TASKS_PER_PROCESS
    assert resolve_tasks_per_process("auto", plan(False, 16, None, 60)) == 1  # about an hour per task
    assert resolve_tasks_per_process("4", plan(False, 16, None, 60)) == 4
    assert resolve_tasks_per_process(1, plan(True, 1, None, 1)) == 1
    for bad in ("0", "x", "2.5", -1):
        with pytest.raises(InputError, match="--tasks-per-process"):
            resolve_tasks_per_process(bad, plan(True, 1, None, 1))
