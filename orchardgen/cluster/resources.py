"""What a job asks the scheduler for: ``--partition``, ``--time``, ``--cpus-per-task``, ``--mem``, ``--gpus``,
``--gres``, ``--account``, ``--qos``. Every value is checked here (syntax) and, when a scheduler is at hand, by
``sbatch --test-only`` (:func:`orchardgen.cluster.scheduler.check`) before anything is written or submitted; a
refusal is one :class:`InputError` naming the option."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from orchardgen.errors import InputError

_NAME = re.compile(r"^[A-Za-z0-9_.+-]+(,[A-Za-z0-9_.+-]+)*$")  # partitions may be a comma list
_GRES = re.compile(r"^[a-z][a-z0-9_]*(:[A-Za-z0-9_.-]+)?(:\d+)?$")
_MEM = re.compile(r"^(\d+)([KMGT]?)$", re.I)
_TIME = re.compile(r"^(?:(\d+)-)?(\d+)(?::(\d+))?(?::(\d+))?$")


def parse_time(text: str) -> int:
    """A SLURM time limit (``MM``, ``MM:SS``, ``HH:MM:SS``, ``D-HH``, ``D-HH:MM``, ``D-HH:MM:SS``) in seconds."""
    m = _TIME.match(str(text).strip())
    if not m:
        raise InputError(f"--time: must be a SLURM time limit (minutes, MM:SS, HH:MM:SS or D-HH:MM:SS), got {text!r}")
    days, a, b, c = m.groups()
    if days is not None:  # D-HH[:MM[:SS]]
        secs = int(days) * 86400 + int(a) * 3600 + int(b or 0) * 60 + int(c or 0)
    elif c is not None:  # HH:MM:SS
        secs = int(a) * 3600 + int(b) * 60 + int(c)
    elif b is not None:  # MM:SS
        secs = int(a) * 60 + int(b)
    else:  # MM
        secs = int(a) * 60
    if secs <= 0:
        raise InputError(f"--time: must be more than zero, got {text!r}")
    return secs


def format_time(seconds: int) -> str:
    d, rest = divmod(int(seconds), 86400)
    h, rest = divmod(rest, 3600)
    m, s = divmod(rest, 60)
    return f"{d}-{h:02d}:{m:02d}:{s:02d}" if d else f"{h:02d}:{m:02d}:{s:02d}"


def _name(option: str, value):
    if value is None:
        return None
    text = str(value)
    if not _NAME.match(text):
        raise InputError(f"--{option}: must be a name (letters, digits, _ . + -), got {text!r}"[:200])
    return text


@dataclass(frozen=True)
class Resources:
    """One job's request; build it with :meth:`of` (which checks every value)."""

    partition: str | None = None
    time_s: int | None = None
    cpus_per_task: int | None = None
    mem: str | None = None  # SLURM's form: 8G, 500M
    gpus: int | None = None
    gres: str | None = None  # other generic resources, or GPUs by type (gpu:a100:2)
    account: str | None = None
    qos: str | None = None

    @classmethod
    def of(cls, *, partition=None, time=None, cpus_per_task=None, mem=None, gpus=None, gres=None, account=None,
           qos=None) -> "Resources":
        """Check and normalise the options as given on the command line. ``mem``: a number of GB, or a number
        with a unit K, M, G or T; ``time``: a SLURM time limit (:func:`parse_time`)."""
        if cpus_per_task is not None and (isinstance(cpus_per_task, bool) or int(cpus_per_task) < 1):
            raise InputError(f"--cpus-per-task: must be at least 1, got {cpus_per_task!r}")
        if gpus is not None and (isinstance(gpus, bool) or int(gpus) < 0):
            raise InputError(f"--gpus: must be 0 or more, got {gpus!r}")
        memory = None
        if mem is not None:
            m = _MEM.match(str(mem).strip())
            if not m or int(m.group(1)) <= 0:
                raise InputError(f"--mem: must be a positive amount such as 16 (GB), 16G or 500M, got {mem!r}"[:200])
            memory = f"{int(m.group(1))}{(m.group(2) or 'G').upper()}"
        if gres is not None:
            items = str(gres).split(",")
            bad = next((g for g in items if not _GRES.match(g)), None)
            if bad is not None:
                raise InputError(f"--gres: must be NAME[:TYPE][:COUNT], comma-separated, got {gres!r}"[:200])
            if gpus and any(g.split(":")[0] == "gpu" for g in items):
                raise InputError(f"--gres: asks for GPUs and so does --gpus {gpus}; give GPUs once")
        return cls(partition=_name("partition", partition), time_s=None if time is None else parse_time(time),
                   cpus_per_task=None if cpus_per_task is None else int(cpus_per_task), mem=memory,
                   gpus=None if gpus is None else int(gpus), gres=None if gres is None else str(gres),
                   account=_name("account", account), qos=_name("qos", qos))

    @property
    def gres_request(self) -> str | None:
        """``--gres``: the GPUs (``gpu:N``) and the other generic resources, as one value."""
        parts = ([f"gpu:{self.gpus}"] if self.gpus else []) + ([self.gres] if self.gres else [])
        return ",".join(parts) or None

    def sbatch_options(self) -> list[str]:
        """The request as sbatch options (``--name=value``), in a stable order."""
        out = []
        for key, value in (("partition", self.partition), ("time", self.time_s and format_time(self.time_s)),
                           ("cpus-per-task", self.cpus_per_task), ("mem", self.mem), ("gres", self.gres_request),
                           ("account", self.account), ("qos", self.qos)):
            if value:
                out.append(f"--{key}={value}")
        return out

    def submitit_parameters(self) -> dict:
        """The request as submitit ``AutoExecutor`` parameters (the same sbatch options through
        ``slurm_additional_parameters``, so both routes ask for exactly the same)."""
        extra = {o[2:].split("=", 1)[0]: o.split("=", 1)[1] for o in self.sbatch_options()}
        params = {"slurm_additional_parameters": extra}
        if self.time_s:
            params["timeout_min"] = max(1, math.ceil(self.time_s / 60))  # submitit's own bookkeeping
        return params
