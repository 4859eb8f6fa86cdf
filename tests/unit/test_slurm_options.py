"""The resource options of every command that submits to SLURM, checked without a scheduler (fast)."""

import pytest

from orchardgen.cluster.resources import Resources, format_time, parse_time
from orchardgen.errors import InputError


def test_time_limits_in_slurms_forms():
    assert [parse_time(t) for t in ("90", "5:30", "1:00:00", "2-3", "2-03:04", "1-00:00:05")] == \
        [5400, 330, 3600, 2 * 86400 + 3 * 3600, 2 * 86400 + 3 * 3600 + 240, 86405]
    assert format_time(330) == "00:05:30" and format_time(86405) == "1-00:00:05"
    for bad in ("0", "0:00", "1h", "-5", "1:2:3:4", ""):
        with pytest.raises(InputError, match="--time"):
            parse_time(bad)


def test_resources_become_the_same_sbatch_options_for_both_routes():
    r = Resources.of(partition="gpu,cpu", time="30", cpus_per_task=4, mem="16", gpus=1, gres="tmpdisk:10",
                     account="lab", qos="high")
    opts = ["--partition=gpu,cpu", "--time=00:30:00", "--cpus-per-task=4", "--mem=16G", "--gres=gpu:1,tmpdisk:10",
            "--account=lab", "--qos=high"]
    assert r.sbatch_options() == opts
    p = r.submitit_parameters()
    assert p["timeout_min"] == 30 and [f"--{k}={v}" for k, v in p["slurm_additional_parameters"].items()] == opts
    assert Resources.of(mem="500m").mem == "500M" and Resources.of(gres="gpu:a100:2").gres_request == "gpu:a100:2"
    assert Resources.of().sbatch_options() == []


@pytest.mark.parametrize("kw, option", [
    ({"partition": "a b"}, "--partition"), ({"partition": "x\ny"}, "--partition"), ({"account": "a;b"}, "--account"),
    ({"qos": "$(x)"}, "--qos"), ({"mem": "0"}, "--mem"), ({"mem": "12X"}, "--mem"), ({"cpus_per_task": 0}, "--cpus"),
    ({"gpus": -1}, "--gpus"), ({"gres": "gpu 1"}, "--gres"), ({"gres": "gpu:1", "gpus": 2}, "--gres"),
    ({"time": "soon"}, "--time")])
def test_bad_resources_name_their_option(kw, option):
    with pytest.raises(InputError, match=f"^{option}"):
        Resources.of(**kw)


def test_array_specs_and_scripts_name_only_open_indices(tmp_path):
    from orchardgen.dataset import submit
    from tests.helpers import DATA

    assert submit.array_spec([0, 1, 2, 3, 7, 9, 10]) == "0-3,7,9-10" and submit.array_spec([5]) == "5"
    text = submit.sbatch_script(DATA / "tiny_dataset.toml", tmp_path / "d", num_tasks=12, indices=[1, 2, 5],
                                res=Resources.of(time="10"), signal_before=60, parallelism=2)
    assert "#SBATCH --array=1-2,5%2" in text and "#SBATCH --signal=TERM@60" in text and "#SBATCH --requeue" in text
    assert "--num-tasks 12" in text and "--dependency=afterok:${SLURM_ARRAY_JOB_ID}" in text
    assert "#SBATCH --signal" not in submit.sbatch_script(DATA / "tiny_dataset.toml", tmp_path / "d", num_tasks=1,
                                                          signal_before=0)
