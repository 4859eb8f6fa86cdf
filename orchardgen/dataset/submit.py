"""Scale-out: submit a plan as a SLURM job array through submitit, or write a plain sbatch script.

Array task ``i`` of ``N`` runs ``orchardgen dataset build RECIPE --out DATA --task-index i --num-tasks N``,
that is the planned tasks i, i+N, i+2N, … so any array size covers any plan.
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

from orchardgen import atomic
from orchardgen.errors import InputError


def run_array_task(recipe_path: str, data_dir: str, task_index: int, num_tasks: int) -> dict:
    """What one array job runs (importable, so submitit can pickle a reference to it)."""
    from orchardgen.dataset.build import build

    return build(recipe_path, data_dir, task_index=task_index, num_tasks=num_tasks)


def submit(recipe_path, data_dir, *, executor: str, array_size: int, partition=None, cpus=None, gpus=None,
           time_min=None, mem_gb=None, parallelism=None):
    """Submit ``array_size`` array tasks; returns the submitit jobs."""
    import submitit

    folder = Path(data_dir) / "logs" / "submitit" / "%j"
    if executor == "slurm":
        ex = submitit.AutoExecutor(folder=str(folder), cluster="slurm")
        params = {"slurm_array_parallelism": parallelism or array_size}
        if partition:
            params["slurm_partition"] = partition
        if cpus:
            params["cpus_per_task"] = cpus
        if gpus:
            params["gpus_per_node"] = gpus
        if time_min:
            params["timeout_min"] = time_min
        if mem_gb:
            params["mem_gb"] = mem_gb
        ex.update_parameters(name="orchardgen-dataset", **params)
    elif executor == "local":
        ex = submitit.LocalExecutor(folder=str(folder))
        ex.update_parameters(timeout_min=time_min or 600)
    else:
        raise InputError(f"--executor: must be slurm or local, got {executor!r}")
    n = array_size
    return ex.map_array(run_array_task, [str(recipe_path)] * n, [str(data_dir)] * n, list(range(n)), [n] * n)


def sbatch_script(recipe_path, data_dir, *, array_size: int, partition=None, cpus=None, gpus=None, time_min=None,
                  mem_gb=None, parallelism=None) -> str:
    exe = shlex.quote(str(Path(sys.executable).resolve()))
    logs = Path(data_dir).resolve() / "logs" / "slurm"
    lines = ["#!/bin/bash", "#SBATCH --job-name=orchardgen-dataset",
             f"#SBATCH --array=0-{array_size - 1}" + (f"%{parallelism}" if parallelism else ""),
             f"#SBATCH --output={logs}/%A_%a.out"]
    if partition:
        lines.append(f"#SBATCH --partition={partition}")
    if cpus:
        lines.append(f"#SBATCH --cpus-per-task={cpus}")
    if gpus:
        lines.append(f"#SBATCH --gres=gpu:{gpus}")
    if time_min:
        lines.append(f"#SBATCH --time={int(time_min)}")
    if mem_gb:
        lines.append(f"#SBATCH --mem={int(mem_gb)}G")
    lines += [
        "set -euo pipefail",
        f"mkdir -p {shlex.quote(str(logs))}",
        f"# Task $SLURM_ARRAY_TASK_ID of {array_size} runs planned tasks i, i+{array_size}, ...; a rerun resumes.",
        f"{exe} -m orchardgen.cli dataset build {shlex.quote(str(Path(recipe_path).resolve()))}"
        f" --out {shlex.quote(str(Path(data_dir).resolve()))} --num-tasks {array_size}",
        "",
    ]
    return "\n".join(lines)


def write_sbatch(path, text: str) -> None:
    atomic.write_text(path, text)
    Path(path).chmod(0o755)
