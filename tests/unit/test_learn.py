"""The training skeleton on a toy learner (no dataset, no subprocess): exact resume from any step, selection
and early stopping, SIGTERM, the run folder's documents and logs, the resume policy."""

import json
import os
import signal
from types import SimpleNamespace

import pytest

torch = pytest.importorskip("torch")

from orchardgen.errors import InputError  # noqa: E402
from orchardgen.learn import logs, loop, run as runs  # noqa: E402


class Toy(loop.Learner):
    """Fits y = 2x + 1 from 8 fixed batches an epoch in a seeded order; validation: scripted or the loss."""

    stage = "toy"

    def __init__(self, epochs=3, patience=5, checkpoint_every=0, scores=None, kill_at=None, seen=None):
        torch.manual_seed(0)
        model = torch.nn.Linear(1, 1)
        cfg = SimpleNamespace(epochs=epochs, patience=patience, checkpoint_every=checkpoint_every, select="mse")
        super().__init__(model, torch.optim.SGD(model.parameters(), lr=0.05), cfg)
        self.scores, self.kill_at, self.seen = scores, kill_at, seen if seen is not None else []
        g = torch.Generator().manual_seed(1)
        self.data = [torch.randn(4, 1, generator=g) for _ in range(8)]

    def steps_in_epoch(self, epoch):
        return len(self.data)

    def batches(self, epoch, skip):
        order = torch.randperm(len(self.data), generator=torch.Generator().manual_seed(epoch)).tolist()
        for i in order[skip:]:
            self.seen.append((epoch, i))  # what was "decoded"
            yield self.data[i]

    def train_step(self, x, state):
        noise = 0.01 * torch.randn(x.shape)  # the torch RNG takes part: it must be restored on resume
        loss = ((self.model(x) - (2 * x + 1 + noise)) ** 2).mean()
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        if self.kill_at is not None and state.step + 1 == self.kill_at:
            os.kill(os.getpid(), signal.SIGTERM)
        return float(loss.detach())

    def validate(self, epoch):
        if self.scores is not None:
            return {"mse": self.scores[epoch]}
        with torch.no_grad():
            x = torch.linspace(-1, 1, 5)[:, None]
            return {"mse": float(((self.model(x) - (2 * x + 1)) ** 2).mean())}


def weights(run, sub):
    from safetensors.torch import load_file

    return load_file(str(run / sub / "model.safetensors"))


def same_weights(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def steps(run):
    return [{k: v for k, v in json.loads(x).items() if k != "seconds"} for x in (run / runs.STEPS).read_text().splitlines()]


@pytest.mark.parametrize("cut", [1, 5, 8, 13, 23])
def test_stopped_at_any_step_then_resumed_equals_one_run(tmp_path, cut):
    whole, reason = loop.fit(Toy(), tmp_path / "a", progress=False)
    assert reason == "epochs" and whole.step == 24 and len(whole.history) == 3
    seen = []
    part, reason = loop.fit(Toy(seen=seen), tmp_path / "b", max_steps=cut, progress=False)
    assert reason == "max_steps" and part.step == cut
    later = []
    rest, reason = loop.fit(Toy(seen=later), tmp_path / "b", resume=True, progress=False)
    assert reason == "epochs" and rest.step == 24 and rest.history == whole.history
    assert len(seen) + len(later) == 24  # no batch of the cut epoch is produced twice (skip before decode)
    for sub in ("latest", "best"):
        assert same_weights(weights(tmp_path / "a", sub), weights(tmp_path / "b", sub)), sub
    assert steps(tmp_path / "a") == steps(tmp_path / "b") and len(steps(tmp_path / "a")) == 24
    assert logs.read_epochs(tmp_path / "a") == logs.read_epochs(tmp_path / "b") == whole.history


def test_selection_and_early_stopping_on_the_configured_metric(tmp_path):
    toy = Toy(epochs=10, patience=2, scores=[3.0, 2.0, float("nan"), 2.5, 1.0, 0.5, 0.1, 0.1, 0.1, 0.1])
    state, reason = loop.fit(toy, tmp_path, progress=False)
    assert reason == "early_stopping" and state.epoch == 4 and state.best == 2.0 and state.best_epoch == 1
    assert [h["best_epoch"] for h in state.history] == [0, 1, 1, 1]
    s = loop.summary(toy, state, reason, 2, 2)
    s.write(tmp_path / runs.SUMMARY)
    back = runs.RunSummary.read(tmp_path / runs.SUMMARY)
    assert back.best_val["val_selected"] == 2.0 and back.history[2]["mse"] is None  # NaN: null in strict JSON


def test_sigterm_checkpoints_and_resumes_exactly(tmp_path):
    whole, _ = loop.fit(Toy(), tmp_path / "a", progress=False)
    state, reason = loop.fit(Toy(kill_at=11), tmp_path / "b", progress=False)
    assert reason == "sigterm" and state.step == 11
    assert json.loads((tmp_path / "b" / "latest" / "train_state.json").read_text())["step"] == 11
    rest, reason = loop.fit(Toy(), tmp_path / "b", resume=True, progress=False)
    assert reason == "epochs" and rest.history == whole.history
    assert same_weights(weights(tmp_path / "a", "best"), weights(tmp_path / "b", "best"))


def test_a_kill_after_steps_were_logged_leaves_no_step_twice(tmp_path):
    loop.fit(Toy(checkpoint_every=3), tmp_path / "b", max_steps=7, progress=False)
    with (tmp_path / "b" / runs.STEPS).open("a") as f:  # steps 8 and 9 logged, then killed before a checkpoint
        f.write('{"epoch": 0, "step": 8, "loss": 1.0}\n{"epoch": 1, "step": 9, "loss": 1.0}\n{"ste')
    loop.fit(Toy(checkpoint_every=3), tmp_path / "b", resume=True, progress=False)
    loop.fit(Toy(), tmp_path / "a", progress=False)
    assert steps(tmp_path / "a") == steps(tmp_path / "b")


def test_run_config_document_and_the_resume_policy(tmp_path):
    toy = Toy()
    loop.start(tmp_path, toy, {"lr": 0.05, "epochs": 3, "size": (1, 2)}, tmp_path, {"note": "x"}, resume=False)
    doc = runs.read_config(tmp_path, "toy")
    assert doc.config == {"lr": 0.05, "epochs": 3, "size": [1, 2]} and doc.record == {"note": "x"}
    runs.check_resume(tmp_path, "toy", {"lr": 0.05, "epochs": 9, "size": (1, 2)}, ("epochs",))
    with pytest.raises(InputError, match=r"was started with lr = 0.05, the configuration gives 0.1;.* only epochs"):
        runs.check_resume(tmp_path, "toy", {"lr": 0.1, "epochs": 3, "size": (1, 2)}, ("epochs",))
    with pytest.raises(InputError, match="a toy run, not a refine run"):
        runs.read_config(tmp_path, "refine")
    raw = json.loads((tmp_path / runs.CONFIG).read_text())
    raw["schema"] = "orchardgen.run-config/1"
    (tmp_path / runs.CONFIG).write_text(json.dumps(raw))
    with pytest.raises(InputError, match="older release") as e:
        runs.read_config(tmp_path, "toy", "--resume")
    assert "\n" not in str(e.value)
    (tmp_path / runs.CONFIG).unlink()
    (tmp_path / "latest").mkdir()
    with pytest.raises(InputError, match="older release"):
        runs.read_config(tmp_path, "toy")


def test_tensorboard_event_files_hold_the_scalars(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    loop.fit(Toy(epochs=2), tmp_path, progress=False)
    acc = EventAccumulator(str(tmp_path / runs.TENSORBOARD))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    assert {"train/loss", "train/lr_0", "epoch/mse", "epoch/train_loss"} <= set(tags)
    assert [e.step for e in acc.Scalars("train/loss")] == list(range(1, 17))
