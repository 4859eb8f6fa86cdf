"""The one way a learner's run becomes a prediction set: through :class:`orchardgen.depth.predictions.Writer`,
its source naming the run and its stage, task by task, complete or absent.

A stage gives the tasks' rows (``(task_id, [(frame_id, depth), ...])``, metric depth at the frames' size) and,
once they are all written, what its manifest adds (a refiner's scores, self-supervised pose errors). DA2 runs
predict through the general predictor path (``orchardgen da2 predict --run RUN``), which writes through the same
writer.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path


def write_set(run, stage: str, data_dir, name: str, source: dict, tasks: Iterable, extra: Callable[[], dict]) -> dict:
    """Write the prediction set ``name`` of ``data_dir`` from ``tasks``; returns its manifest. ``extra()`` is
    called after the last task (it may read what producing the tasks gathered)."""
    from orchardgen.depth.predictions import Writer

    with Writer(data_dir, name, "metric", {"run": str(Path(run).resolve()), "stage": stage, **source}) as w:
        for task_id, rows in tasks:
            rows = list(rows)
            if rows:
                w.write_task(task_id, iter(rows))
        return w.finish([], [], extra())
