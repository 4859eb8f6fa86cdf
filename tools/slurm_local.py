#!/usr/bin/env python3
"""A one-node SLURM cluster in a folder, for tests and for trying jobs by hand (needs Debian's ``slurm-wlm`` and
``munge``; run as root, or as a user who may run the daemons).

    python3 tools/slurm_local.py up DIR     # writes DIR/slurm.conf, starts munged, slurmctld, slurmd; prints
                                            # `export SLURM_CONF=DIR/slurm.conf`
    python3 tools/slurm_local.py down DIR   # stops the daemons it started (by the pids in DIR/cluster.json)

Everything lives under DIR: the configuration (this host as the only node, its CPU count and memory,
``proctrack/linuxproc``, ``task/none``, ``select/cons_tres``, two fake GPUs as a generic resource so that GPU
requests can be read back), a munge key and socket of its own, state, spool and log folders, and a job
completion log (``jobcomp/filetxt``) instead of accounting. Nothing in /etc is changed. The test suite's
``slurm_cluster`` fixture (tests/e2e/conftest.py) uses the same functions. Independent of orchardgen.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

#: binary -> the Debian package that has it
BINARIES = {"munged": "munge", "slurmctld": "slurmctld", "slurmd": "slurmd", "sbatch": "slurm-client",
            "squeue": "slurm-client", "scontrol": "slurm-client", "scancel": "slurm-client", "sinfo": "slurm-client"}
PACKAGES = ("slurm-wlm", "munge")  # slurm-wlm pulls slurmctld, slurmd and slurm-client
PARTITION = "debug"
FAKE_GPU_FILES = ("/dev/null", "/dev/zero")
FAKE_GPUS = len(FAKE_GPU_FILES)
MIN_JOB_AGE = 30  # seconds a finished job stays visible in squeue/scontrol (there is no accounting)


def missing() -> list[str]:
    """The binaries this needs that are not installed (empty when all are)."""
    return [b for b in BINARIES if shutil.which(b) is None and not Path("/usr/sbin", b).exists()]


def _exe(name: str) -> str:
    return shutil.which(name) or str(Path("/usr/sbin", name))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _memory_mb() -> int:
    with open("/proc/meminfo") as f:
        total_kb = next(int(line.split()[1]) for line in f if line.startswith("MemTotal:"))
    return max(256, int(total_kb / 1024 * 0.9))  # slurmd refuses a node that claims more than it has


def write_conf(d: Path) -> Path:
    """Write DIR/slurm.conf (and gres.conf) for this host as the only node; returns the slurm.conf path."""
    d = Path(d).resolve()
    for sub in ("state", "spool", "log", "munge"):
        (d / sub).mkdir(parents=True, exist_ok=True)
    host = socket.gethostname().split(".")[0]
    cpus = os.cpu_count() or 1
    conf = f"""# written by tools/slurm_local.py: a one-node cluster under {d}
ClusterName=orchardgen-local
SlurmctldHost={host}
SlurmctldPort={_free_port()}
SlurmdPort={_free_port()}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={d}/munge/munge.socket,cred_expire=10
StateSaveLocation={d}/state
SlurmdSpoolDir={d}/spool
SlurmctldPidFile={d}/slurmctld.pid
SlurmdPidFile={d}/slurmd.pid
SlurmctldLogFile={d}/log/slurmctld.log
SlurmdLogFile={d}/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU_Memory
SchedulerType=sched/backfill
SchedulerParameters=bf_interval=1,sched_min_interval=0
MpiDefault=none
ReturnToService=2
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/filetxt
JobCompLoc={d}/log/jobcomp.log
MinJobAge={MIN_JOB_AGE}
KillWait=10
InactiveLimit=0
MessageTimeout=30
MaxArraySize=1001
GresTypes=gpu
NodeName={host} CPUs={cpus} RealMemory={_memory_mb()} Gres=gpu:{FAKE_GPUS} State=UNKNOWN
PartitionName={PARTITION} Nodes={host} Default=YES MaxTime=INFINITE State=UP
"""
    # Fake GPUs (device files that exist everywhere): jobs asking for GPUs are accepted and scheduled.
    (d / "gres.conf").write_text("AutoDetect=off\n" + "".join(f"NodeName={host} Name=gpu File={f}\n"
                                                              for f in FAKE_GPU_FILES))
    path = d / "slurm.conf"
    path.write_text(conf)
    return path


def env(d: Path) -> dict:
    """The environment for clients of the cluster in DIR."""
    return {**os.environ, "SLURM_CONF": str(Path(d).resolve() / "slurm.conf")}


def _spawn(argv: list[str], log: Path, environ: dict) -> subprocess.Popen:
    with open(log, "ab") as out:
        return subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=environ,
                                start_new_session=True)  # survives `make slurm-up` returning


def _wait(what: str, check, timeout: float, logs: list[Path]) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if check():
            return
        time.sleep(0.3)
    tails = "\n".join(f"--- {p}:\n" + "\n".join(p.read_text(errors="replace").splitlines()[-15:])
                      for p in logs if p.exists())
    raise RuntimeError(f"slurm_local: {what} not ready after {timeout:.0f} s\n{tails}")


def node_state(d: Path) -> str:
    res = subprocess.run(["sinfo", "-h", "-N", "-o", "%T"], capture_output=True, text=True, env=env(d))
    return res.stdout.strip() if res.returncode == 0 else ""


def start(d: Path, timeout: float = 90.0) -> dict:
    """Write the configuration, start munged, slurmctld and slurmd, wait until the node is idle. Returns the
    record written to DIR/cluster.json (``pids``: daemon -> pid, ``conf``)."""
    d = Path(d).resolve()
    if missing():
        raise RuntimeError(f"slurm_local: missing {', '.join(missing())} (apt-get install {' '.join(PACKAGES)})")
    if (d / "cluster.json").exists():
        raise RuntimeError(f"slurm_local: {d} already holds a cluster (run `down` first)")
    conf = write_conf(d)
    environ = env(d)
    key = d / "munge" / "munge.key"
    key.write_bytes(os.urandom(1024))
    key.chmod(0o400)
    (d / "munge").chmod(0o755)  # munged wants its socket folder searchable by all
    record: dict = {"conf": str(conf), "pids": {}}
    procs: dict[str, subprocess.Popen] = {}

    def save():
        (d / "cluster.json").write_text(json.dumps(record, indent=1) + "\n")

    try:
        sock = d / "munge" / "munge.socket"
        procs["munged"] = _spawn([_exe("munged"), "-F", "-f", f"--socket={sock}", f"--key-file={key}",
                                  f"--pid-file={d / 'munge' / 'munged.pid'}", f"--log-file={d / 'log' / 'munged.log'}",
                                  f"--seed-file={d / 'munge' / 'munged.seed'}"], d / "log" / "munged.out", environ)
        record["pids"]["munged"] = procs["munged"].pid
        save()
        _wait("munged", sock.exists, 20, [d / "log" / "munged.log", d / "log" / "munged.out"])
        procs["slurmctld"] = _spawn([_exe("slurmctld"), "-D", "-c", "-f", str(conf)], d / "log" / "slurmctld.out",
                                    environ)
        record["pids"]["slurmctld"] = procs["slurmctld"].pid
        save()
        procs["slurmd"] = _spawn([_exe("slurmd"), "-D", "-f", str(conf)], d / "log" / "slurmd.out", environ)
        record["pids"]["slurmd"] = procs["slurmd"].pid
        save()

        def idle():
            for name, p in procs.items():
                if p.poll() is not None:
                    raise RuntimeError(f"slurm_local: {name} exited with status {p.returncode}; see {d / 'log'}")
            return node_state(d) == "idle"

        _wait("the node", idle, timeout, [d / "log" / n for n in ("slurmctld.log", "slurmd.log", "slurmd.out",
                                                                  "slurmctld.out")])
    except BaseException:
        stop(d)
        raise
    return record


def _ours(pid: int, name: str) -> bool:
    """Whether ``pid`` still runs the daemon we started (a pid may have been reused since)."""
    try:
        argv0 = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode()
    except OSError:
        return False
    return Path(argv0).name == name


def stop(d: Path, timeout: float = 20.0) -> None:
    """Stop the daemons recorded in DIR/cluster.json (slurmd, slurmctld, then munged), by pid; remove the
    record."""
    d = Path(d).resolve()
    rec_path = d / "cluster.json"
    try:
        pids = json.loads(rec_path.read_text())["pids"]
    except (OSError, ValueError, KeyError):
        return
    if pids.get("slurmctld") and _ours(pids["slurmctld"], "slurmctld"):  # jobs end first: no job outlives it
        subprocess.run(["scancel", "--full", "--state=RUNNING"], env=env(d), capture_output=True)
        subprocess.run(["scancel", "--state=PENDING"], env=env(d), capture_output=True)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            q = subprocess.run(["squeue", "-h", "-o", "%i"], env=env(d), capture_output=True, text=True)
            if q.returncode != 0 or not q.stdout.strip():
                break
            time.sleep(0.5)
    for name in ("slurmd", "slurmctld", "munged"):
        pid = pids.get(name)
        if pid is None or not _ours(pid, name):
            continue
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            continue
        end = time.monotonic() + timeout
        while time.monotonic() < end and _ours(pid, name):
            try:
                if os.waitpid(pid, os.WNOHANG)[0] == pid:  # our child (the fixture): reap it
                    break
            except ChildProcessError:
                pass
            time.sleep(0.1)
        if _ours(pid, name):
            try:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
            except (ProcessLookupError, ChildProcessError):
                pass
    rec_path.unlink(missing_ok=True)


def main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] not in ("up", "down"):
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        print("usage: slurm_local.py up|down DIR", file=sys.stderr)
        return 2
    d = Path(argv[1])
    if argv[0] == "up":
        try:
            start(d)
        except RuntimeError as exc:
            print(exc, file=sys.stderr)
            return 1
        print(f"one-node cluster up ({node_state(d)}); use it with:\nexport SLURM_CONF={d.resolve() / 'slurm.conf'}")
        return 0
    stop(d)
    print(f"stopped the cluster in {d}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
