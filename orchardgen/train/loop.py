"""Fine-tuning Depth Anything V2 (metric head) on the shards.

AdamW (or Adam: ``[optim] optimizer``, :mod:`orchardgen.train.schedule`) with two parameter groups (encoder at
``lr``, neck and head at ``lr × head_lr_mult``), poly decay (or ``multistep``)
over all steps, epochs with validation, early stopping with patience. The loop, the checkpoints, ``--resume``
(only ``patience`` and ``checkpoint_every`` may change: ``epochs`` set the schedule's length) and the run folder
are the skeleton's (:mod:`orchardgen.learn`); ``latest/`` also holds the model's ``config.json`` and the
scheduler's state, and ``--resume`` skips the consumed batches of the epoch without decoding them. ``best/``
is the best model by the validation metric ``select`` (default ``rmse``: RMSE over the target mask, per image
then averaged) as its head saves it (:mod:`orchardgen.train.heads`; LoRA merged), with ``orchardgen.json``
describing it (source, pretrained or not, head, epoch, metrics).

Validation scores every masked pixel with positive finite ground truth: a prediction ≤ 0 or non-finite is
clamped to :data:`orchardgen.depth.metrics.FLOOR_M`, scored there and counted (``invalid_pixels``,
``invalid_fraction``). It reports RMSE and AbsRel per image then averaged (``*_per_image``) and
pixel-pooled (``*_pooled``), and SiLog (λ = ``silog_lambda``, per image then averaged).

DDP: launched with
``torchrun``, each rank streams its share of the frames (same number of steps per rank); rank 0 validates
and writes. AMP (bfloat16 autocast) is used on CUDA when ``amp`` is on.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
from pathlib import Path

import numpy as np
import torch

from orchardgen.errors import InputError
from orchardgen.learn import checkpoint, loop as fit, run as runs
from orchardgen.learn.loop import Learner
from orchardgen.train import losses, schedule
from orchardgen.train.config import TrainConfig
from orchardgen.train.data import ShardFrames, model_inputs, frame_options, split_record, steps_per_epoch

log = logging.getLogger("orchardgen.train")
STAGE = "da2"
TARGET_INDEX = {"trunk": 0, "tree": 1, "spur": 2, "all": 4}  # into data.MASK_NAMES (+ ALL_MASK)
SELECT = {"rmse": "val_rmse_per_image", "silog": "val_silog", "abs_rel": "val_abs_rel_per_image"}
"""``[train] select`` → the validation value that picks ``best/`` and drives early stopping (lower is better)."""


def dist_info() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


LORA_PROJECTIONS = {"q": ("q_proj", "attention.query"), "k": ("k_proj", "attention.key"),
                    "v": ("v_proj", "attention.value"), "o": ("o_proj", "output.dense")}
"""``[lora] targets`` letters → the attention projection's module name inside an encoder block's ``attention``
(transformers 5 DINOv2: q_proj … o_proj; older releases: attention.query … and output.dense). Only modules
under ``backbone.encoder.layer.N.attention.`` are matched, so the MLP (fc1/fc2, or a ViT's
``intermediate.dense``/``output.dense``) and the DPT neck and head never get adapters."""
_ATTENTION = re.compile(r"(?:.*\.)?backbone\.encoder\.layer\.\d+\.attention\.(.+)")


def lora_target_names(model, targets: str = "qkv") -> list[str]:
    """Full names of the linear layers ``targets`` (qv | qkv | qkvo) adapts, in model order."""
    from orchardgen.train.config import LORA_TARGETS

    if targets not in LORA_TARGETS:
        raise InputError(f"[lora] targets: must be one of {', '.join(LORA_TARGETS)}, got {targets!r}")
    wanted = {name for letter in targets for name in LORA_PROJECTIONS[letter]}
    out = []
    for n, mod in model.named_modules():
        m = _ATTENTION.fullmatch(n)
        if m and m.group(1) in wanted and isinstance(mod, torch.nn.Linear):
            out.append(n)
    found = {letter for letter in targets for n in out if n.endswith(LORA_PROJECTIONS[letter])}
    if found != set(targets):
        raise InputError(f"[lora] targets: {targets!r}: the encoder has no attention projection for"
                         f" {', '.join(sorted(set(targets) - found))}")
    return out


def apply_lora(model, rank: int, alpha: int | None = None, targets: str = "qkv"):
    """peft LoRA (rank ``rank``, scale alpha / rank; alpha None: the rank) on the ``targets`` projections of
    every encoder block; the encoder is frozen, the neck and head (``modules_to_save``) train in full. Each
    adapted d_in × d_out projection adds r (d_in + d_out) parameters (2 r d for DINOv2's d × d ones)."""
    from peft import LoraConfig, get_peft_model

    keep = [m for m in ("neck", "head") if hasattr(model, m)]
    cfg = LoraConfig(r=rank, lora_alpha=rank if alpha is None else alpha,
                     target_modules=lora_target_names(model, targets), lora_dropout=0.0, bias="none",
                     modules_to_save=keep)
    return get_peft_model(model, cfg)


def trainable_parameters(model) -> tuple[int, int]:
    total = sum(p.numel() for p in model.parameters())
    train = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return train, total


def make_model(cfg: TrainConfig, weights: str | None):
    """(model, info): the head the configuration names, built through the registry (:mod:`orchardgen.train.heads`),
    with LoRA on the encoder when ``[lora] enabled``."""
    from orchardgen.train import heads

    model, info = heads.for_config(cfg).make(cfg, weights)
    if cfg.lora:
        model = apply_lora(model, cfg.lora_rank, cfg.lora_alpha_effective, cfg.lora_targets)
    return model, info


def param_groups(model, cfg: TrainConfig):
    enc, head = [], []
    for n, p in model.named_parameters():
        if p.requires_grad:
            (enc if "backbone" in n else head).append(p)
    groups = []
    if enc:
        groups.append({"params": enc, "lr": cfg.lr, "name": "encoder"})
    if head:
        groups.append({"params": head, "lr": cfg.lr * cfg.head_lr_mult, "name": "head"})
    return groups


def plain_model(model):
    """A plain DepthAnythingForDepthEstimation copy for export (LoRA merged)."""
    import copy

    m = copy.deepcopy(model)
    if hasattr(m, "merge_and_unload"):
        m = m.merge_and_unload()
    return m


def save_best(directory: Path, model, info: dict, cfg: TrainConfig, epoch: int, metrics: dict) -> None:
    """``best/``: the plain model (LoRA merged) as its head saves it, and ``orchardgen.json`` describing it
    (what the head's loader reads back, the epoch and the validation metrics)."""
    from transformers.utils import logging as hf_logging

    from orchardgen.train import heads

    hf_logging.disable_progress_bar()
    head = heads.for_config(cfg)
    m = plain_model(model)
    head.save(m, directory)
    model_info = {**info, "fine_tuned": True, "epoch": epoch, "lora": cfg.lora, "target": cfg.target,
                  "box_mode": cfg.box_mode, "head": cfg.head,
                  **({"lora_rank": cfg.lora_rank, "lora_alpha": cfg.lora_alpha_effective,
                      "lora_targets": cfg.lora_targets} if cfg.lora else {}), **head.info(m)}
    (directory / "orchardgen.json").write_text(json.dumps({"model_info": model_info, "val": runs.finite(metrics)},
                                                          indent=1))


@torch.no_grad()
def validate(model, ds: ShardFrames, cfg: TrainConfig, device) -> dict:
    """Validation metrics over the target mask (see the module notes): every masked pixel scored."""
    from orchardgen.depth.metrics import FLOOR_M, MetricAccumulator, clamp_scored

    model.eval()
    acc = MetricAccumulator(FLOOR_M)
    silogs = []
    t = TARGET_INDEX[cfg.target]
    for s in torch.utils.data.DataLoader(ds, batch_size=1, generator=torch.Generator().manual_seed(0)):
        pred = model(**model_inputs(s, device)).predicted_depth.float().cpu().numpy()[0]
        gt = s["depth"].numpy()[0]
        mask = s["masks"].numpy()[0, t] & np.isfinite(gt) & (gt > 0)
        if not mask.any():
            continue
        p, g = pred[mask], gt[mask]
        acc.add_frame(p, g, s["frame_id"][0])
        d = np.log(g.astype(np.float64)) - np.log(clamp_scored(p, FLOOR_M)[0])
        silogs.append(math.sqrt(max(float(np.mean(d * d)) - cfg.silog_lambda * float(np.mean(d)) ** 2, 0.0)))
    model.train()
    r = acc.result()
    return {"val_rmse_per_image": r["per_image"]["rmse"], "val_rmse_pooled": r["pooled"]["rmse"],
            "val_abs_rel_per_image": r["per_image"]["abs_rel"], "val_abs_rel_pooled": r["pooled"]["abs_rel"],
            "val_silog": sum(silogs) / len(silogs) if silogs else float("nan"), "val_frames": r["frames"],
            "val_pixels": r["pixels"], "invalid_pixels": r["invalid_pixels"],
            "invalid_fraction": r["invalid_fraction"]}


class DA2Learner(Learner):
    """DA2 fine-tuning's part of the loop: shard frames (DDP: each rank its share), the masked SiLog (+ box, L1,
    SSIM terms), AdamW with poly decay, validation over the target mask."""

    stage = STAGE
    log = log
    resumable = ("patience", "checkpoint_every")  # epochs set the poly schedule's length

    def __init__(self, core, net, opt, cfg: TrainConfig, data_dir, info, head, rank, world, device):
        super().__init__(core, opt, cfg)  # latest/ holds the unwrapped model; the steps go through ``net`` (DDP)
        self.select_key = SELECT[cfg.select]
        self.core, self.net, self.data_dir, self.info, self.head = core, net, data_dir, info, head
        self.rank, self.world, self.device = rank, world, device
        self.camera_order = cfg.sh_order if cfg.adapter == "daa" else None  # the adapters' camera embedding
        # [train] iterations (paper 002) may set the run's length in steps: its epochs repeat the data.
        self.spe = schedule.epoch_steps(cfg, lambda e: steps_per_epoch(self.frames(e), cfg.batch_size))
        self.epochs = len(self.spe)
        total = sum(self.spe)
        self.sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: schedule.lr_factor(cfg, step, total))
        self.val_ds = ShardFrames(data_dir, cfg.val_split, cfg.size, cfg.seed, False, cfg.camera_sets or None, 0,
                                  cfg.depth_range, camera_order=self.camera_order,
                                  **frame_options(cfg)) if rank == 0 else None
        self.use_amp = cfg.amp and device == "cuda"
        self.t_idx = TARGET_INDEX[cfg.target]

    def frames(self, epoch: int) -> ShardFrames:
        cfg = self.cfg
        sets = cfg.curriculum_camera_sets if epoch < cfg.curriculum_epochs else (cfg.camera_sets or None)
        ds = ShardFrames(self.data_dir, cfg.train_split, cfg.size, cfg.seed, True, sets, cfg.shuffle_buffer,
                         cfg.depth_range, self.rank, self.world, camera_order=self.camera_order, **frame_options(cfg))
        ds.set_epoch(epoch)
        return ds

    def steps_in_epoch(self, epoch: int) -> int:
        return self.spe[epoch]

    def begin_epoch(self, epoch: int) -> None:
        self.head.begin_epoch(self.model, self.cfg, epoch)

    def batches(self, epoch: int, skip: int):
        cfg = self.cfg
        ds = self.frames(epoch)
        ds.skip_batches(skip, cfg.batch_size)  # consumed before a resume: never decoded
        return torch.utils.data.DataLoader(
            ds, batch_size=cfg.batch_size, num_workers=cfg.workers, drop_last=True,
            generator=torch.Generator().manual_seed(cfg.seed),  # leaves the global RNG alone
            worker_init_fn=checkpoint.ignore_sigterm_in_worker if cfg.workers else None)

    def train_step(self, batch, state) -> float:
        cfg, device, t = self.cfg, self.device, self.t_idx
        with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=self.use_amp):
            pred = self.net(**model_inputs(batch, device)).predicted_depth
        pred = pred.float()
        m = batch["masks"].to(device)
        gt, present = batch["depth"].to(device), batch["box_present"].to(device)
        loss = cfg.silog_weight * losses.box_loss(pred, gt, m[:, t], m[:, 3], present, cfg.box_mode,
                                                  cfg.silog_lambda, cfg.box_lambda)
        if cfg.l1_weight or cfg.ssim_weight:
            supervised = losses.supervised_mask(m[:, t], m[:, 3], present, cfg.box_mode)
            if cfg.l1_weight:  # paper 002: 10·SiLog + L1, on each frame's own depth kind
                loss = loss + cfg.l1_weight * losses.masked_l1(pred, gt, supervised)
            if cfg.ssim_weight:
                loss = loss + cfg.ssim_weight * losses.ssim_loss(pred, gt, supervised,
                                                                 cfg.depth_range[1] - cfg.depth_range[0])
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.sched.step()
        return float(loss.detach())

    def validate(self, epoch: int) -> dict:
        return validate(self.core, self.val_ds, self.cfg, self.device)

    def save_best(self, directory: Path, epoch: int, metrics: dict) -> None:
        save_best(directory, self.core, self.info, self.cfg, epoch, metrics)

    def save_latest(self, directory: Path) -> None:
        base = self.core.get_base_model() if hasattr(self.core, "get_base_model") else self.core
        base.config.save_pretrained(str(directory))

    def state_dict(self) -> dict:
        return {"scheduler": self.sched.state_dict()}

    def load_state_dict(self, doc: dict) -> None:
        self.sched.load_state_dict(doc["scheduler"])

    def epoch_scalars(self) -> dict:
        return {"lr_encoder": self.opt.param_groups[0]["lr"]}

    def describe(self, row: dict) -> str:
        return (f"train loss {row['train_loss']:.4f}, val RMSE per image {row['val_rmse_per_image']:.4f} m (pooled"
                f" {row['val_rmse_pooled']:.4f} m), val SiLog {row['val_silog']:.4f}, invalid"
                f" {row['invalid_pixels']}/{row['val_pixels']}")


def train(data_dir, cfg: TrainConfig, run_dir, *, weights: str | None = None, resume: bool = False,
          max_steps: int | None = None, device: str | None = None, progress: bool = True) -> dict:
    """Train; returns the summary (also written to RUN/summary.json). ``max_steps`` stops (with a latest
    checkpoint) after that many optimizer steps in all, for tests and time-boxed jobs. SIGTERM stops the
    run at the end of the current step, after saving ``latest/``: the summary says ``stopped = "sigterm"``."""
    from orchardgen.train import heads

    run = Path(run_dir)
    if cfg.select not in SELECT:
        raise InputError(f"[train] select: must be one of {', '.join(SELECT)}, got {cfg.select!r}")
    rank, world = dist_info()
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and world > 1:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
    if resume:  # before the model is built (a real encoder takes a while)
        runs.check_resume(run, STAGE, cfg.to_dict(), DA2Learner.resumable)
    head = heads.for_config(cfg)
    torch.manual_seed(cfg.seed)
    model, info = make_model(cfg, weights)
    model.to(device).train()
    n_train, n_total = trainable_parameters(model)
    opt = schedule.make_optimizer(param_groups(model, cfg), cfg)
    core = model
    if world > 1:
        # Some DINOv2 parameters (the mask token) take no part in a depth forward pass.
        model = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
    learner = DA2Learner(core, model, opt, cfg, data_dir, info, head, rank, world, device)
    fit.start(run, learner, cfg.to_dict(), data_dir, {"model_info": info, "world_size": world,
                                                      "split": split_record(data_dir, cfg)}, resume)
    if rank == 0:
        log.info(f"model {info['source']} ({'pretrained' if info.get('pretrained') else 'NOT pretrained'}):"
                 f" {n_train:,} of {n_total:,} parameters trainable; {sum(learner.spe)} steps over {learner.epochs}"
                 " epochs")
        line = head.describe(core, cfg)
        if line:
            log.info(line)
    state, reason = fit.fit(learner, run, resume=resume, max_steps=max_steps, progress=progress)
    s = fit.summary(learner, state, reason, n_train, n_total, {"model_info": info})
    if rank == 0:
        s.write(run / runs.SUMMARY)
    return s.to_json()
