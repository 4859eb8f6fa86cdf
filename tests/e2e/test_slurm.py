"""``dataset submit`` on a real scheduler (the one-node cluster of tests/e2e/conftest.py): both routes build
datasets byte-identical to a local build (one CPU per task on both sides: the thread count is in every frame),
resources are read back from the scheduler, bad requests submit nothing, a cancelled task and a timed-out task
are resubmitted, and a task preempted with SIGTERM ends its frame, exits 75, is requeued and resumes."""

import json
from pathlib import Path

import pytest

from tests.helpers import DATA, run_process
from tests.helpers.slurm import LONG, RECIPE, fields, live, sh, wait_until

pytestmark = [pytest.mark.slurm, pytest.mark.blender]
TIMEOUT = DATA / "slurm_timeout.toml"  # 1 task of 4,000 frames


def _shards(d) -> dict:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted((Path(d) / "shards").rglob("*.parquet"))}


def assert_same_shards(a, b):
    sa, sb = _shards(a), _shards(b)
    assert sa and sorted(sa) == sorted(sb)
    assert [k for k in sa if sa[k] != sb[k]] == []


def status(out) -> dict:
    res = run_process("dataset", "status", out, "--json")
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def frames_in_work(out) -> int:
    return sum(1 for p in (Path(out) / ".work").rglob("*.json") if not p.name.startswith("."))


def test_submitit_route_builds_what_a_local_build_does(slurm_cluster, slurm_ref, tmp_path):
    out = tmp_path / "data"
    res = run_process("dataset", "submit", RECIPE, "--out", out, "--cpus-per-task", "1", "--array-size", "2", "--wait",
                      timeout=600)
    assert res.returncode == 0, res.stderr + res.stdout
    assert "2 of 2 array tasks" in res.stdout and "finalize job" in res.stdout
    assert (out / "dataset.json").is_file()
    assert_same_shards(out, slurm_ref)
    assert run_process("dataset", "validate", out).returncode == 0
    st = status(out)
    names = {j["name"] for j in st["jobs"]}
    assert names == {"orchardgen-dataset", "orchardgen-finalize"}, st["jobs"]
    # (squeue keeps finished jobs for MinJobAge only, and there is no accounting: some may have gone)
    assert st["scheduler"]["failed"] == 0 and st["scheduler"]["done"] >= 1, st["jobs"]
    assert [j["state"] for j in st["jobs"] if j["name"] == "orchardgen-finalize"] == ["COMPLETED"]
    # Everything done: a second submit submits nothing.
    res = run_process("dataset", "submit", RECIPE, "--out", out, "--cpus-per-task", "1", "--array-size", "2")
    assert res.returncode == 0 and "nothing to submit" in res.stdout


def test_sbatch_script_route_with_its_finalize_job(slurm_cluster, slurm_ref, tmp_path):
    out, script = tmp_path / "data", tmp_path / "job.sbatch"
    res = run_process("dataset", "submit", RECIPE, "--out", out, "--emit-sbatch", script, "--cpus-per-task", "1",
                      "--array-size", "2")
    assert res.returncode == 0, res.stderr
    sh("sbatch", "--wait", script)  # the array; its first task submitted the finalize job (afterok)
    wait_until("the finalize job", lambda: (out / "dataset.json").is_file() and not live(out), timeout=120)
    assert_same_shards(out, slurm_ref)
    st = status(out)
    assert [j["state"] for j in st["jobs"] if j["name"] == "orchardgen-finalize"] == ["COMPLETED"], st["jobs"]
    assert st["scheduler"]["failed"] == 0


def test_resources_reach_the_scheduler_and_bad_ones_submit_nothing(slurm_cluster, tmp_path):
    from tools import slurm_local

    want = {"Partition": slurm_local.PARTITION, "TimeLimit": "00:07:00", "MinMemoryNode": "300M",
            "TresPerNode": "gres:gpu:1", "Account": "lab"}
    opts = ["--partition", slurm_local.PARTITION, "--time", "7", "--cpus-per-task", "2", "--mem", "300M", "--gpus", "1",
            "--account", "lab", "--qos", "normal"]
    out = tmp_path / "a"
    res = run_process("dataset", "submit", RECIPE, "--out", out, "--array-size", "2", *opts)
    assert res.returncode == 0, res.stderr
    array = res.stdout.split("submitted array ")[1].split()[0]
    script = tmp_path / "job.sbatch"
    assert run_process("dataset", "submit", RECIPE, "--out", tmp_path / "b", "--emit-sbatch", script,
                       "--array-size", "2", *opts).returncode == 0
    scripted = sh("sbatch", "--parsable", "--hold", script).stdout.strip()
    try:
        for job in (f"{array}_0", f"{array}_1", f"{scripted}_0"):
            f = fields(job)
            assert {k: f.get(k) for k in want} == want, f
            assert f["CPUs/Task"] == "2" and f["Requeue"] == "1"
            # without accounting the scheduler drops the QOS: the job's own script must still ask for it
            assert "--qos=normal" in sh("scontrol", "write", "batch_script", job, "-").stdout
    finally:
        sh("scancel", array, scripted, check=False)
    # Bad requests: one line naming the option, exit 2, nothing written, nothing submitted.
    before = sh("squeue", "-h", "-t", "all", "-o", "%i").stdout
    for extra, named in ((["--partition", "nope"], "--partition"), (["--gpus", "5"], "--gpus/--gres"),
                         (["--cpus-per-task", "64"], "--cpus-per-task"), (["--mem", "12X"], "--mem"),
                         (["--time", "0"], "--time"), (["--time", "1", "--signal-before", "60"], "--signal-before"),
                         (["--gres", "gpu:1", "--gpus", "1"], "--gres"), (["--account", "a b"], "--account")):
        bad = tmp_path / "bad"
        res = run_process("dataset", "submit", RECIPE, "--out", bad, *extra)
        assert res.returncode == 2, (extra, res.stderr)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"orchardgen: error: {named}"), (extra, lines)
        assert not bad.exists()
    assert sorted(sh("squeue", "-h", "-t", "all", "-o", "%i").stdout.split()) == sorted(before.split())


def test_a_cancelled_task_is_resubmitted_and_nothing_is_lost(slurm_cluster, slurm_ref, tmp_path):
    out = tmp_path / "data"
    res = run_process("dataset", "submit", RECIPE, "--out", out, "--cpus-per-task", "1")
    assert res.returncode == 0, res.stderr
    array = res.stdout.split("submitted array ")[1].split()[0]
    running = wait_until("a running array task", lambda: next(
        (j["id"] for j in live(out) if j["state"] == "RUNNING" and j["id"].startswith(array + "_")), None), poll=0.1)
    sh("scancel", running)
    # dataset status reports it (squeue keeps a finished job for MinJobAge only: look now)
    wait_until("the cancel in dataset status", lambda: {j["id"]: j["state"] for j in status(out)["jobs"]}.get(
        running) == "CANCELLED", timeout=30)
    wait_until("the array's end", lambda: not [j for j in live(out) if j["id"].startswith(array + "_")])
    st = status(out)
    assert st["missing"] and not (out / "dataset.json").exists()
    res = run_process("dataset", "submit", RECIPE, "--out", out, "--cpus-per-task", "1", "--wait", timeout=600)
    assert res.returncode == 0, res.stderr + res.stdout
    assert f"{len(st['missing'])} of 4 array tasks" in res.stdout  # only what is open
    assert_same_shards(out, slurm_ref)
    sidecars = [json.loads(p.read_text()) for p in (out / "sidecars").rglob("*.json")]
    assert len(sidecars) == 4 and len({s["slurm_job"] for s in sidecars}) == 2  # first and second submission
    assert run_process("dataset", "validate", out).returncode == 0


def test_a_preempted_task_ends_its_frame_is_requeued_and_resumes(slurm_cluster, long_ref, tmp_path):
    """The sbatch script's own route: a SIGTERM to the batch shell (what --signal=B:TERM@N sends) reaches the
    build, which ends its frame, exits 75 and requeues the job; the requeued job resumes."""
    out, script = tmp_path / "data", tmp_path / "job.sbatch"
    assert run_process("dataset", "submit", LONG, "--out", out, "--emit-sbatch", script,
                       "--cpus-per-task", "1").returncode == 0
    job = sh("sbatch", "--parsable", script).stdout.strip() + "_0"
    wait_until("three rendered frames", lambda: frames_in_work(out) >= 3)
    sh("scancel", "--batch", "--signal=TERM", job)
    wait_until("the requeue", lambda: (lambda f: f.get("Restarts") == "1" and f.get("JobState") == "PENDING")(
        fields(job)), timeout=90)
    log = next((out / "logs" / "slurm").glob("*_0.out")).read_text()
    assert "stopped by SIGTERM" in log and "requeued" in log, log[-2000:]
    kept = frames_in_work(out)
    assert 3 <= kept < 80
    wait_until("the node to release the stopped run", lambda: sh("sinfo", "-h", "-o", "%T").stdout.strip() == "idle")
    # it starts again by itself once its old credential expires (cred_expire = 10 s): starting it by hand
    # sooner makes slurmd refuse it ("Job credential revoked")
    wait_until("the finalize job", lambda: (out / "dataset.json").is_file() and not live(out), timeout=300)
    side = json.loads(next((out / "sidecars").rglob("*.json")).read_text())
    assert side["frames_rendered_now"] <= 80 - kept + 1  # resumed: the kept frames were not rendered again
    assert_same_shards(out, long_ref)


def test_a_task_past_its_time_limit_fails_and_is_resubmitted(slurm_cluster, tmp_path):
    """With no warning signal (--signal-before 0) the limit ends the job: TIMEOUT, reported failed, not requeued;
    a second submit resubmits it and the new job goes on from the frames the first one left."""
    out, script = tmp_path / "data", tmp_path / "job.sbatch"
    assert run_process("dataset", "submit", TIMEOUT, "--out", out, "--emit-sbatch", script, "--cpus-per-task", "1",
                       "--time", "1", "--signal-before", "0").returncode == 0
    job = sh("sbatch", "--parsable", script).stdout.strip() + "_0"
    wait_until("the time limit", lambda: fields(job).get("JobState") == "TIMEOUT", timeout=300, poll=1)
    assert fields(job).get("Restarts") == "0"
    st = status(out)
    assert (st["missing"] or st["failed"]) and not st["done"] and st["scheduler"]["failed"] >= 1, st  # not done
    assert {j["id"]: j["state"] for j in st["jobs"]}[job] == "TIMEOUT"
    res = run_process("dataset", "status", out)
    assert "TIMEOUT" in res.stdout and "1 missing" in res.stdout, res.stdout
    kept = frames_in_work(out)
    assert 0 < kept < 4000
    res = run_process("dataset", "submit", TIMEOUT, "--out", out, "--cpus-per-task", "1")
    assert res.returncode == 0 and "1 of 1 array tasks" in res.stdout, res.stderr + res.stdout
    array = res.stdout.split("submitted array ")[1].split()[0]
    done = out / "dataset.json"
    wait_until("the resubmitted job's own frames", lambda: frames_in_work(out) > kept + 2 or done.is_file(),
               timeout=120)
    sh("scancel", array)  # the rest may take minutes: it is enough that it goes on where the first stopped
    if done.is_file():  # a quiet machine renders the rest first: then it rendered only what the first job left
        side = json.loads(next((out / "sidecars").rglob("*.json")).read_text())
        assert side["frames_rendered_now"] <= 4000 - kept + 1, side
