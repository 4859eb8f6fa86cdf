"""Fine-tuning Depth Anything V2 (metric head) on the shards.

AdamW with two parameter groups (encoder at ``lr``, neck and head at ``lr × head_lr_mult``), poly decay
over all steps, epochs with validation, early stopping with patience. A run directory holds:

* ``latest/``: ``model.safetensors`` (the training model's weights), ``config.json``, ``train_state.safetensors``
  (optimizer tensors, torch RNG state) and ``train_state.json`` (epoch, step, scheduler, history, …), so
  ``--resume`` continues exactly where the run stopped, mid-epoch included;
* ``best/``: the best model by validation SiLog, as ``save_pretrained`` (safetensors; LoRA merged), with
  ``orchardgen.json`` describing it (source, pretrained or not, epoch, metrics);
* ``metrics.csv``, ``metrics.json``, ``metrics.png``, ``run_config.json`` (the resolved configuration) and
  ``summary.json``.

Checkpoint directories are written beside their target and swapped in by rename. DDP: launched with
``torchrun``, each rank streams its share of the frames (same number of steps per rank); rank 0 validates
and writes. AMP (bfloat16 autocast) is used on CUDA when ``amp`` is on.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import shutil
import time
from pathlib import Path

import torch

from orchardgen import atomic
from orchardgen.train import checkpoint, losses
from orchardgen.train.config import TrainConfig
from orchardgen.train.da2 import build_model
from orchardgen.train.data import ShardFrames, steps_per_epoch

log = logging.getLogger("orchardgen.train")
TARGET_INDEX = {"trunk": 0, "tree": 1, "spur": 2}


def dist_info() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def apply_lora(model, rank: int, alpha: int):
    from peft import LoraConfig, get_peft_model

    names = {n.rsplit(".", 1)[-1] for n, _ in model.named_modules()}
    targets = [t for t in ("q_proj", "k_proj", "v_proj") if t in names] or [t for t in ("query", "key", "value")
                                                                           if t in names]
    keep = [m for m in ("neck", "head") if hasattr(model, m)]
    cfg = LoraConfig(r=rank, lora_alpha=alpha, target_modules=targets, lora_dropout=0.0, bias="none",
                     modules_to_save=keep)
    return get_peft_model(model, cfg)


def trainable_parameters(model) -> tuple[int, int]:
    total = sum(p.numel() for p in model.parameters())
    train = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return train, total


def make_model(cfg: TrainConfig, weights: str | None):
    model, info = build_model(weights or cfg.init, seed=cfg.seed, max_depth=cfg.max_depth)
    if getattr(model.config, "depth_estimation_type", "metric") != "metric":
        model.config.depth_estimation_type = "metric"
    if cfg.head == "lite_fpn" and info.get("head") != "lite_fpn":
        from orchardgen.train.litefpn import LiteFPNDepth

        model = LiteFPNDepth(model, cfg.lite_fpn_width)
        info = {**info, "head": "lite_fpn", "lite_fpn_width": cfg.lite_fpn_width}
    if cfg.lora:
        model = apply_lora(model, cfg.lora_rank, cfg.lora_alpha)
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


def save_latest(run: Path, model, opt, sched, state: dict) -> None:
    tmp = checkpoint.fresh_dir(run / ".tmp-latest")
    base = model.get_base_model() if hasattr(model, "get_base_model") else model
    base.config.save_pretrained(str(tmp))
    checkpoint.save_state(tmp, model, opt, {**state, "scheduler": sched.state_dict()})
    checkpoint.swap_dir(tmp, run / "latest")


def load_latest(run: Path, model, opt, sched) -> dict:
    doc = checkpoint.load_state(checkpoint.latest_dir(run), model, opt)
    sched.load_state_dict(doc["scheduler"])
    return doc


def save_best(run: Path, model, info: dict, cfg: TrainConfig, epoch: int, metrics: dict) -> None:
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()
    tmp = run / ".tmp-best"
    shutil.rmtree(tmp, ignore_errors=True)
    m = plain_model(model)
    from orchardgen.train.litefpn import LiteFPNDepth, save as save_lite

    if isinstance(m, LiteFPNDepth):
        tmp.mkdir(parents=True)
        save_lite(m, tmp)
    else:
        m.save_pretrained(str(tmp), safe_serialization=True)
    model_info = {**info, "fine_tuned": True, "epoch": epoch, "lora": cfg.lora, "target": cfg.target,
                  "box_mode": cfg.box_mode, "head": cfg.head,
                  **({"lite_fpn_width": cfg.lite_fpn_width} if cfg.head == "lite_fpn" else {})}
    (tmp / "orchardgen.json").write_text(json.dumps({"model_info": model_info, "val": metrics}, indent=1))
    checkpoint.swap_dir(tmp, run / "best")


@torch.no_grad()
def validate(model, ds: ShardFrames, cfg: TrainConfig, device) -> dict:
    model.eval()
    n = 0
    sq = 0.0
    losses_ = []
    t = TARGET_INDEX[cfg.target]
    for s in torch.utils.data.DataLoader(ds, batch_size=1):
        pred = model(pixel_values=s["image"].to(device)).predicted_depth.float().cpu()
        mask = s["masks"][:, t]
        if mask.any():
            losses_.append(float(losses.silog(pred, s["depth"], mask, cfg.silog_lambda)))
            e = pred[mask] - s["depth"][mask]
            sq += float((e * e).sum())
            n += int(mask.sum())
    model.train()
    return {"val_silog": sum(losses_) / len(losses_) if losses_ else float("nan"),
            "val_rmse": math.sqrt(sq / n) if n else float("nan"), "val_pixels": n}


def _write_metrics(run: Path, history: list[dict]) -> None:
    if not history:
        return
    keys = list(history[0])
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    w.writeheader()
    w.writerows(history)
    atomic.write_text(run / "metrics.csv", buf.getvalue())
    atomic.write_text(run / "metrics.json", json.dumps(history, indent=1, default=float) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=110)
    ep = [h["epoch"] for h in history]
    ax.plot(ep, [h["train_loss"] for h in history], marker="o", label="train loss (SiLog)")
    ax.plot(ep, [h["val_silog"] for h in history], marker="o", label="validation SiLog")
    ax.set_xlabel("epoch")
    ax.legend(fontsize=7)
    ax2 = ax.twinx()
    ax2.plot(ep, [h["val_rmse"] for h in history], color="tab:red", marker="s", label="validation RMSE (m)")
    ax2.set_ylabel("RMSE (m)", color="tab:red")
    with atomic.atomic_path(run / "metrics.png") as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)


def train(data_dir, cfg: TrainConfig, run_dir, *, weights: str | None = None, resume: bool = False,
          max_steps: int | None = None, device: str | None = None, progress: bool = True) -> dict:
    """Train; returns the summary (also written to RUN/summary.json). ``max_steps`` stops (with a latest
    checkpoint) after that many optimizer steps in all, for tests and time-boxed jobs."""
    run = Path(run_dir)
    rank, world = dist_info()
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and world > 1:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
    torch.manual_seed(cfg.seed)
    model, info = make_model(cfg, weights)
    model.to(device).train()
    n_train, n_total = trainable_parameters(model)
    groups = param_groups(model, cfg)
    opt = torch.optim.AdamW(groups, weight_decay=cfg.weight_decay)

    def datasets(epoch):
        sets = cfg.curriculum_camera_sets if epoch < cfg.curriculum_epochs else (cfg.camera_sets or None)
        tr = ShardFrames(data_dir, cfg.train_split, cfg.size, cfg.seed, True, sets, cfg.shuffle_buffer,
                         cfg.depth_range, rank, world)
        tr.set_epoch(epoch)
        return tr

    spe = [steps_per_epoch(datasets(e), cfg.batch_size) for e in range(cfg.epochs)]
    if cfg.max_steps_per_epoch:
        spe = [min(s, cfg.max_steps_per_epoch) for s in spe]
    total_steps = sum(spe)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda step: max(0.0, 1.0 - step / max(total_steps, 1)) ** cfg.poly_power)
    state = {"epoch": 0, "step_in_epoch": 0, "global_step": 0, "best": None, "bad_epochs": 0, "history": [],
             "epoch_loss_sum": 0.0}
    if resume:
        state.update(load_latest(run, model, opt, sched))
    if world > 1:
        # Some DINOv2 parameters (the mask token) take no part in a depth forward pass.
        model = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
    core = model.module if world > 1 else model
    val_ds = ShardFrames(data_dir, cfg.val_split, cfg.size, cfg.seed, False, cfg.camera_sets or None, 0,
                         cfg.depth_range) if rank == 0 else None
    if rank == 0:
        run.mkdir(parents=True, exist_ok=True)
        atomic.write_text(run / "run_config.json", json.dumps({"config": cfg.to_dict(), "data": str(Path(data_dir).resolve()),
                                                           "model_info": info, "world_size": world}, indent=1))
        log.info(f"model {info['source']} ({'pretrained' if info.get('pretrained') else 'NOT pretrained'}):"
                 f" {n_train:,} of {n_total:,} parameters trainable; {total_steps} steps over {cfg.epochs} epochs")
    use_amp = cfg.amp and device == "cuda"
    t_idx = TARGET_INDEX[cfg.target]
    stopped = "epochs"
    t0 = time.perf_counter()
    steps_now = 0
    bar = None
    if progress and rank == 0:
        from tqdm import tqdm

        bar = tqdm(total=total_steps, initial=state["global_step"], unit="step", dynamic_ncols=True,
                   disable=not os.isatty(2))
    while state["epoch"] < cfg.epochs:
        epoch = state["epoch"]
        ds = datasets(epoch)
        loader = torch.utils.data.DataLoader(ds, batch_size=cfg.batch_size, num_workers=cfg.workers, drop_last=True)
        for i, batch in enumerate(loader):
            if i >= spe[epoch]:
                break
            if i < state["step_in_epoch"]:
                continue  # consumed before the resume
            with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=use_amp):
                pred = model(pixel_values=batch["image"].to(device)).predicted_depth
            pred = pred.float()
            m = batch["masks"].to(device)
            loss = losses.box_loss(pred, batch["depth"].to(device), m[:, t_idx], m[:, 3],
                                   batch["box_present"].to(device), cfg.box_mode, cfg.silog_lambda, cfg.box_lambda)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            state["step_in_epoch"] = i + 1
            state["global_step"] += 1
            state["epoch_loss_sum"] += float(loss.detach())
            steps_now += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(epoch=epoch, loss=f"{float(loss.detach()):.4f}")
            if max_steps is not None and steps_now >= max_steps:
                stopped = "max_steps"
                break
        if stopped == "max_steps" and state["step_in_epoch"] < spe[epoch]:
            break
        # End of an epoch: validate, record, checkpoint, early stopping.
        if rank == 0:
            v = validate(core, val_ds, cfg, device)
            row = {"epoch": epoch, "steps": state["global_step"],
                   "train_loss": state["epoch_loss_sum"] / max(state["step_in_epoch"], 1),
                   "lr_encoder": opt.param_groups[0]["lr"], **v, "seconds": time.perf_counter() - t0}
            state["history"].append(row)
            improved = state["best"] is None or (math.isfinite(v["val_silog"]) and v["val_silog"] < state["best"])
            if improved:
                state["best"] = v["val_silog"]
                state["bad_epochs"] = 0
                save_best(run, core, info, cfg, epoch, v)
            else:
                state["bad_epochs"] += 1
            log.info(f"epoch {epoch}: train loss {row['train_loss']:.4f}, val SiLog {v['val_silog']:.4f},"
                     f" val RMSE {v['val_rmse']:.4f} m" + (" (best)" if improved else ""))
            _write_metrics(run, state["history"])
        state["epoch"] += 1
        state["step_in_epoch"] = 0
        state["epoch_loss_sum"] = 0.0
        stop = torch.tensor([1 if (rank == 0 and state["bad_epochs"] >= cfg.patience) else 0])
        if world > 1:
            torch.distributed.broadcast(stop, 0)  # every rank stops together
        if int(stop):
            stopped = "early_stopping"
            break
        if stopped == "max_steps":
            break
    if bar is not None:
        bar.close()
    summary = {"stopped": stopped, "global_step": state["global_step"], "epoch": state["epoch"],
               "best_val_silog": state["best"], "trainable_parameters": n_train, "parameters": n_total,
               "model_info": info, "history": state["history"]}
    if rank == 0:
        save_latest(run, core, opt, sched, {k: v for k, v in state.items()})
        atomic.write_text(run / "summary.json", json.dumps(summary, indent=1, default=float) + "\n")
    return summary
