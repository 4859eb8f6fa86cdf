"""Self-supervised training: depth and pose networks by view synthesis, scored against the rendered truth.

Per sample (a target and its source frames, :mod:`orchardgen.selfsup.data`) and per scale s ∈ {0, 1, 2}: the
inverse depth is upsampled to the working size, turned into depth, and every source is warped into the
target with T = the pose network's output (``poses = "predicted"``, the paper) or the rendered relative pose
(``poses = "gt"``: metric scale for free, which no real dataset allows). The loss is the mean over scales of
the per-pixel-minimum photometric error (auto-masked) plus λ·edge-aware smoothness of that scale's inverse
depth against the image at that scale. AdamW, cosine learning-rate schedule over the whole run.

Validation (every epoch, and once before training: ``initial``) scores the depth of every validation frame at
the working size against the nearest-resized ground truth on ``score_mask``: AbsRel, RMSE and the rest,
unscaled and median-scaled (each frame × median(GT)/median(pred)); the photometric loss of the validation
samples; and, with predicted poses, ATE/RPE of the validation sequences (:mod:`orchardgen.selfsup.poses`).
``best/`` follows ``select``: ``headline`` = median-scaled AbsRel (unscaled AbsRel with gt poses), or
``photometric`` (the only label-free choice); early stopping after ``patience`` epochs without a better value.
The loop, checkpoints (``latest/`` every epoch and every ``checkpoint_every`` steps, SIGTERM → exit 75),
``--resume`` (mid-epoch too: the consumed samples are never decoded; only ``patience`` and
``checkpoint_every`` may change) and the run folder are the skeleton's (:mod:`orchardgen.learn`).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from orchardgen.depth import metrics
from orchardgen.errors import InputError
from orchardgen.learn import loop as fit, run as runs
from orchardgen.learn.loop import Learner
from orchardgen.selfsup import data, losses, poses
from orchardgen.selfsup.config import SelfsupConfig
from orchardgen.selfsup.models import SelfsupModel, disp_to_depth
from orchardgen.selfsup.warp import synthesize

log = logging.getLogger("orchardgen.selfsup")
STAGE = "selfsup"


def device_of(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("--device: cuda is not available here")
    return torch.device(name)


def tensors(batch: dict, device) -> dict:
    out = {k: torch.from_numpy(np.ascontiguousarray(batch[k])).to(device) for k in data.ARRAYS}
    for k in ("target", "sources", "target_in", "sources_in", "K", "T_gt"):
        out[k] = out[k].float()
    return out


def relative_poses(model, b: dict, cfg: SelfsupConfig) -> list[torch.Tensor]:
    """T (target camera → source camera) for each source of the batch. The pose network always sees the
    earlier frame first and gives the motion from it to the later one (inverted for an earlier source), so
    the sources before and after the target are explained by opposite motions: a network that ignored
    its input could otherwise match one side per pixel under the per-pixel minimum with one fixed motion."""
    S = b["sources"].shape[1]
    if cfg.poses == "gt":
        return [b["T_gt"][:, j] for j in range(S)]
    out = []
    for j, o in enumerate(cfg.offsets):
        if o > 0:
            out.append(model.pose(b["target_in"], b["sources_in"][:, j]))
        else:
            out.append(torch.linalg.inv(model.pose(b["sources_in"][:, j], b["target_in"])))
    return out


def loss_of(model, b: dict, cfg: SelfsupConfig) -> tuple[torch.Tensor, dict]:
    """The training loss of a batch (tensors) and its parts."""
    H, W = b["target"].shape[-2:]
    disps = model.depth(b["target_in"])
    Ts = relative_poses(model, b, cfg)
    sources = [b["sources"][:, j] for j in range(b["sources"].shape[1])]
    total = 0.0
    photo = smooth = 0.0
    masked = 0.0
    for s, disp in enumerate(disps):
        d = disp if s == 0 else F.interpolate(disp, size=(H, W), mode="bilinear", align_corners=False)
        depth = disp_to_depth(d, cfg.min_depth, cfg.max_depth)
        warped = [synthesize(src, depth, b["K"], T)[0] for src, T in zip(sources, Ts)]
        err, mask = losses.reprojection(warped, sources, b["target"], cfg.ssim_weight, cfg.automask)
        img = b["target"] if s == 0 else F.avg_pool2d(b["target"], 2 ** s)
        sm = losses.smoothness(disp, img)
        total = total + err.mean() + cfg.smoothness * sm
        photo += float(err.mean().detach())
        smooth += float(sm.detach())
        masked += float(mask.float().mean())
    n = len(disps)
    return total / n, {"photometric": photo / n, "smoothness": smooth / n, "automask": masked / n}


def predict_depth(model, rgb: torch.Tensor, cfg: SelfsupConfig) -> torch.Tensor:
    """(B, 3, H, W) in [0, 1] → (B, H, W) depth at the working size."""
    return disp_to_depth(model.depth(rgb)[0], cfg.min_depth, cfg.max_depth)[:, 0]


# ------------------------------------------------------------------ validation


def _sequence_steps(model, frames: list[dict], seq: list[int], device) -> tuple[list, list]:
    pred, gt = [], []
    for a, b in zip(seq[:-1], seq[1:]):
        ta = torch.from_numpy(frames[a]["rgb"][None]).to(device)
        tb = torch.from_numpy(frames[b]["rgb"][None]).to(device)
        pred.append(model.pose(ta, tb)[0].double().cpu().numpy())
        gt.append(np.linalg.inv(frames[b]["cam2world"]) @ frames[a]["cam2world"])
    return pred, gt


def evaluate(model, ds, shard_entries, cfg: SelfsupConfig, device, batch: int = 8) -> dict:
    """Depth metrics (unscaled and median-scaled), photometric loss and (predicted poses) pose error."""
    model.eval()
    acc = metrics.MetricAccumulator()
    photo, n_photo = 0.0, 0
    per_seq = []
    with torch.no_grad():
        for e in shard_entries:
            frames = data.shard_frames(ds, e, (cfg.width, cfg.height))
            for i in range(0, len(frames), batch):
                chunk = frames[i:i + batch]
                rgb = torch.from_numpy(np.stack([f["rgb"] for f in chunk])).to(device)
                depth = predict_depth(model, rgb, cfg).cpu().numpy()
                for f, d in zip(chunk, depth):
                    m = data.score_mask(f["labels"], f["gt"], cfg.score_mask, cfg.depth_range)
                    if m.any():
                        acc.add_frame(d[m].astype(np.float64), f["gt"][m].astype(np.float64), f["frame_id"])
            for b in data.batches(({**s, "target_in": s["target"], "sources_in": s["sources"]}
                                   for s in data.shard_samples(frames, cfg.offsets)), batch):
                t = tensors(b, device)
                loss, _ = loss_of(model, t, cfg)
                photo += float(loss) * len(b["frame_ids"])
                n_photo += len(b["frame_ids"])
            if cfg.poses == "predicted":
                for seq in data.frame_sequences(frames):
                    if len(seq) > 1:
                        per_seq.append(poses.sequence_errors(*_sequence_steps(model, frames, seq, device)))
    model.train()
    r = acc.result()
    out = {"frames": r["frames"], "pixels": r["pixels"],
           "abs_rel": r["pooled"]["abs_rel"], "rmse": r["pooled"]["rmse"], "delta1": r["pooled"]["delta1"],
           "abs_rel_per_image": r["per_image"]["abs_rel"],
           "abs_rel_median": r["median_scaled"]["pooled"]["abs_rel"],
           "rmse_median": r["median_scaled"]["pooled"]["rmse"],
           "delta1_median": r["median_scaled"]["pooled"]["delta1"],
           "photometric": photo / n_photo if n_photo else float("nan")}
    out["headline"] = out["abs_rel"] if cfg.poses == "gt" else out["abs_rel_median"]
    if per_seq:
        out["pose"] = poses.summary(per_seq)
    return out


# ------------------------------------------------------------------ training


def build(cfg: SelfsupConfig) -> SelfsupModel:
    return SelfsupModel(cfg)


def _lr(cfg: SelfsupConfig, step: int, total: int) -> float:
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(step, total) / max(total, 1)))


class SelfsupLearner(Learner):
    """Self-supervised training's part of the loop: shuffled samples, the view-synthesis loss, cosine lr."""

    stage = STAGE
    log = log
    resumable = ("patience", "checkpoint_every")  # epochs set the cosine schedule's length

    def __init__(self, model, opt, cfg: SelfsupConfig, ds, train_entries, val_entries, n_samples, device):
        super().__init__(model, opt, cfg)
        self.ds, self.train_entries, self.val_entries, self.device = ds, train_entries, val_entries, device
        self.spe = math.ceil(n_samples / cfg.batch)
        self.total = cfg.epochs * self.spe

    def steps_in_epoch(self, epoch: int) -> int:
        return self.spe

    def batches(self, epoch: int, skip: int):
        rng = np.random.default_rng(np.random.SeedSequence(self.cfg.seed, spawn_key=(epoch,)))
        return data.batches(data.samples(self.ds, self.train_entries, self.cfg, rng, skip=skip * self.cfg.batch),
                            self.cfg.batch)

    def train_step(self, b, state) -> float:
        for g in self.opt.param_groups:
            g["lr"] = _lr(self.cfg, state.step, self.total)
        loss, _ = loss_of(self.model, tensors(b, self.device), self.cfg)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return float(loss.detach())

    def validate(self, epoch: int) -> dict:
        return evaluate(self.model, self.ds, self.val_entries, self.cfg, self.device) if self.val_entries else {}

    def describe(self, row: dict) -> str:
        return f"train {row['train_loss']:.4f}; {_brief(row if 'abs_rel' in row else {})}"


def train(data_dir, cfg: SelfsupConfig, run_dir, resume: bool = False, max_steps: int | None = None,
          device: str = "cpu") -> dict:
    """Train; returns the summary (also RUN/summary.json). ``max_steps``: stop after that many optimizer steps
    of this call (with a latest checkpoint); SIGTERM: the summary says ``stopped = "sigterm"``."""
    from orchardgen import dataset

    cfg.check()
    dev = device_of(device)
    ds = dataset.open(data_dir)
    train_entries = data.entries(ds, cfg.train_split, cfg.camera_sets)
    val_entries = data.entries(ds, cfg.val_split, cfg.camera_sets)
    n_samples = data.count_samples(ds, train_entries, cfg.offsets)
    if n_samples == 0:
        sets = ", ".join(cfg.camera_sets) or "any camera set"
        raise InputError(f"{data_dir}: no sequences of two or more frames in split {cfg.train_split!r} ({sets})")
    run = Path(run_dir)
    torch.manual_seed(cfg.seed)
    model = build(cfg).to(dev)
    params = [p for p in model.parameters() if p.requires_grad]
    if cfg.poses == "gt":  # the pose network takes no part
        params = [p for p in model.depth.parameters()]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    learner = SelfsupLearner(model, opt, cfg, ds, train_entries, val_entries, n_samples, dev)
    counts = {"depth": sum(p.numel() for p in model.depth.parameters()),
              "pose": sum(p.numel() for p in model.pose.parameters()) if cfg.poses == "predicted" else 0}
    initial = None
    if resume:
        initial = runs.check_resume(run, STAGE, cfg.to_dict(), learner.resumable).record.get("initial")
    elif val_entries:
        initial = evaluate(model, ds, val_entries, cfg, dev)
        log.info(f"initial: {_brief(initial)}")
    fit.start(run, learner, cfg.to_dict(), data_dir, {"initial": initial, "train_samples": n_samples,
                                                      "parameters": counts}, resume)
    model.train()
    state, reason = fit.fit(learner, run, resume=resume, max_steps=max_steps)
    final = None
    if reason != "sigterm" and val_entries:
        final = state.history[-1] if reason in ("epochs", "early_stopping") and state.history else evaluate(
            model, ds, val_entries, cfg, dev)
    s = fit.summary(learner, state, reason, sum(p.numel() for p in params), counts["depth"] + counts["pose"],
                    {"poses": cfg.poses, "initial": initial, "final": final, "train_samples": n_samples,
                     "parameters": counts})
    s.write(run / runs.SUMMARY)
    return s.to_json()


def _brief(v: dict) -> str:
    if not v:
        return "no validation split"
    s = (f"AbsRel {v['abs_rel']:.3f} (median-scaled {v['abs_rel_median']:.3f}), RMSE {v['rmse']:.3f} m,"
         f" photometric {v['photometric']:.4f}")
    if "pose" in v:
        p = v["pose"]
        s += f"; ATE {p['ate_m']:.3f} m, RPE {p['rpe_trans_m']:.3f} m / {p['rpe_rot_deg']:.2f}°"
    return s


def load_run(run_dir, device: str = "cpu"):
    from safetensors.torch import load_file

    from orchardgen.selfsup.config import from_run

    run = Path(run_dir)
    doc = runs.read_config(run, STAGE)
    cfg = from_run(doc.config, f"--run: {run / runs.CONFIG}")
    model = build(cfg)
    model.load_state_dict(load_file(str(runs.weights(run))))
    return model.to(device_of(device)).eval(), cfg
