"""Training and prediction for the multi-view refiners.

Loss: SiLog summed over the views of a group, on the target mask within the depth range (a batch of
``batch_size`` groups: the mean over its groups). Adam or AdamW (``optimizer``, ``weight_decay``) with a
linear warm-up (``warmup_steps`` optimizer steps, or ``warmup_epochs`` epochs) and gradient clipping. The
architecture is ``arch``'s (:func:`build`); the trainable and frozen parameter counts are logged when a run
starts and recorded in ``config.json`` (``parameters``) and the summary. A run directory holds:

* ``config.json`` (the :class:`RefineConfig`), ``summary.json`` and the history, ``metrics.json`` and
  ``metrics.csv``: one row an epoch with the training loss, the validation loss, RMSE and AbsRel over the
  target mask **per view then averaged** (``*_per_view``, the headline) and **pixel-pooled**
  (``*_pooled``), ``invalid_pixels`` and ``invalid_fraction`` (refined depths ≤ 0 or non-finite are scored
  at :data:`orchardgen.depth.metrics.FLOOR_M` and counted), ``score_at``, the selected value and the best
  epoch so far. Every validation view is scored once, as its group's target, on every masked pixel with
  positive finite ground truth: at the working size against nearest-resized ground truth (``score_at =
  "working"``, the seed's protocol) or at the frame's resolution with the refined map upsampled by nearest
  neighbour (``"full"``);
* ``best.safetensors``: the weights of the epoch with the lowest ``select`` value (default ``rmse``: the
  validation RMSE per view); early stopping counts epochs without a better value;
* ``latest/`` (:mod:`orchardgen.train.checkpoint`: weights, optimizer, RNG, counters), saved at the end of
  every epoch, every ``checkpoint_every`` steps (0 = off), at the end of the run and on SIGTERM at the next
  step's end (the run then stops with ``stopped = "sigterm"``; the command exits with
  :data:`checkpoint.EXIT_RESUMABLE`), written beside it and swapped in by renames. ``--resume`` continues
  exactly where it stopped, mid-epoch included: the consumed groups of the epoch are left out without
  decoding the shards whose groups were all among them (:meth:`GroupPlan.stream`).

A directory that already holds a run is refused unless resumed (:func:`clear_run` empties it for
``--overwrite``).
"""

from __future__ import annotations

import json
import logging
import math
import shutil
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from orchardgen import atomic
from orchardgen.errors import InputError
from orchardgen.refine.config import RESUMABLE_CHANGES, SELECT, RefineConfig, from_run
from orchardgen.refine.data import MASK_NAMES, GroupPlan, view_groups
from orchardgen.refine.models import (DinoRGBDRefiner, PaperDinoRefiner, PaperStereoUNet, StereoUNet,
                                      parameter_counts, tiny_dino)
from orchardgen.train import checkpoint
from orchardgen.train.losses import silog

log = logging.getLogger("orchardgen.refine")
#: What a run directory holds (``--overwrite`` removes these and nothing else).
RUN_FILES = ("config.json", "best.safetensors", "latest", ".old-latest", ".tmp-latest", "summary.json",
             "metrics.json", "metrics.csv")


def build(cfg: RefineConfig):
    """The refiner ``cfg`` names (``arch``: compact or paper; ``model``: cnn or dino)."""
    views = 2 * cfg.pairs
    residual = cfg.residual or None
    paper = cfg.arch == "paper"
    if cfg.model == "cnn":
        unet = PaperStereoUNet if paper else StereoUNet
        return unet(views, cfg.inputs, cfg.base, cfg.levels, cfg.fusion, residual)
    if cfg.dino == "tiny":
        if cfg.inputs != "depth":
            log.warning("DINOv2 'tiny' is a small random encoder, NOT PRETRAINED: the numbers test the pipeline,"
                        " not the method (--dino DIR for real weights)")
        dino = tiny_dino()
    else:
        from transformers import Dinov2Model

        if not Path(cfg.dino).is_dir():
            raise InputError(f"--dino: {cfg.dino}: no such model directory")
        dino = Dinov2Model.from_pretrained(cfg.dino, local_files_only=True)
    refiner = PaperDinoRefiner if paper else DinoRGBDRefiner
    return refiner(dino, views, cfg.inputs, cfg.base, cfg.levels, cfg.fusion, residual)


def make_optimizer(cfg: RefineConfig, params):
    """Adam (weight decay as an L2 term) or AdamW (decoupled), at ``cfg.lr`` before the warm-up."""
    kind = torch.optim.AdamW if cfg.optimizer == "adamw" else torch.optim.Adam
    return kind(params, lr=cfg.lr, weight_decay=cfg.weight_decay)


def lr_at(cfg: RefineConfig, step: int, steps_per_epoch: int) -> float:
    """The learning rate of optimizer step ``step`` (0-based): a linear warm-up over
    :meth:`RefineConfig.warmup_length` steps, then ``cfg.lr``."""
    return cfg.lr * min(1.0, (step + 1) / max(cfg.warmup_length(steps_per_epoch), 1))


def _tensors(g):
    rgb = torch.from_numpy(g["rgb"][None]).float()
    d = torch.from_numpy(g["depth_in"][None]).float()
    gt = torch.from_numpy(g["gt"][None]).float()
    return rgb, d, gt


def _batch(groups: list[dict]):
    """A batch of view groups (same views and size): rgb, depth, gt tensors (B, V, ...) and masks (B, V, 4, H, W)."""
    if len(groups) == 1:  # one group: its (V, 4, H, W) masks, the loss as it always was
        return (*_tensors(groups[0]), groups[0]["masks"])
    stack = [np.stack([g[k] for g in groups]) for k in ("rgb", "depth_in", "gt")]
    return (*(torch.from_numpy(a).float() for a in stack), np.stack([g["masks"] for g in groups]))


def group_loss(out, gt, masks, cfg: RefineConfig):
    """SiLog summed over the views of a group; ``masks`` (V, 4, H, W) for one group, or (B, V, 4, H, W) for a
    batch (then the mean over its groups)."""
    t = MASK_NAMES.index(cfg.target)
    if masks.ndim == 5:
        return sum(group_loss(out[b:b + 1], gt[b:b + 1], masks[b], cfg) for b in range(len(masks))) / len(masks)
    m = torch.from_numpy(masks[None, :, t]) & (gt >= cfg.depth_range[0]) & (gt <= cfg.depth_range[1])
    return sum(silog(out[:, v], gt[:, v], m[:, v]) for v in range(out.shape[1]))


def score_target(acc, refined: np.ndarray, g: dict, target: str, score_at: str) -> np.ndarray:
    """Add the group's target view to ``acc`` (a :class:`MetricAccumulator`) on the ``target`` mask, at the
    working size (``refined`` as it is, against the group's nearest-resized GT) or at full resolution (the
    nearest upsampling of ``refined``, against ``gt_full``); returns the map as scored."""
    import cv2

    t = MASK_NAMES.index(target)
    if score_at == "full":
        gt, mask = g["gt_full"], g["masks_full"][t]
        refined = cv2.resize(refined, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_NEAREST)
    else:
        gt, mask = g["gt"][0], g["masks"][0, t]
    mask = mask & np.isfinite(gt) & (gt > 0)
    if mask.any():
        acc.add_frame(refined[mask], gt[mask], g["frame_ids"][0])
    return refined


def score_doc(acc, score_at: str, target: str, prefix: str = "") -> dict:
    """RMSE and AbsRel per view then averaged and pooled, pixels, invalid pixels: one flat record."""
    r = acc.result()
    return {f"{prefix}rmse_per_view": r["per_image"]["rmse"], f"{prefix}rmse_pooled": r["pooled"]["rmse"],
            f"{prefix}abs_rel_per_view": r["per_image"]["abs_rel"], f"{prefix}abs_rel_pooled": r["pooled"]["abs_rel"],
            f"{prefix}frames": r["frames"], f"{prefix}pixels": r["pixels"], "invalid_pixels": r["invalid_pixels"],
            "invalid_fraction": r["invalid_fraction"], "floor_m": r["floor_m"], "score_at": score_at,
            "mask": target}


def validate(model, data_dir, cfg: RefineConfig, entries=None) -> dict:
    """Validation loss and metrics (see the module notes); ``entries``: the validation shards (default: the
    split's)."""
    from orchardgen.depth.metrics import FLOOR_M, MetricAccumulator

    model.eval()
    losses = []
    acc = MetricAccumulator(FLOOR_M)
    with torch.no_grad():
        for g in view_groups(data_dir, cfg.val_split, cfg.pred, cfg.pairs, (cfg.width, cfg.height),
                             cfg.calibration(), entries=entries, full=cfg.score_at == "full"):
            rgb, d, gt = _tensors(g)
            out = model(rgb, d)
            losses.append(float(group_loss(out, gt, g["masks"], cfg)))
            score_target(acc, out[0, 0].numpy(), g, cfg.target, cfg.score_at)
    model.train()
    return {"val_loss": float(np.mean(losses)) if losses else float("nan"),
            **score_doc(acc, cfg.score_at, cfg.target, "val_")}


def holds_run(run: Path) -> bool:
    return any((run / name).exists() for name in ("config.json", "best.safetensors", "latest", ".old-latest"))


def clear_run(run_dir) -> None:
    """Remove what a run directory holds (:data:`RUN_FILES`), for ``--overwrite``; other files stay."""
    run = Path(run_dir)
    for name in RUN_FILES:
        p = run / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()


def _check_resumable(run: Path, cfg: RefineConfig) -> None:
    try:
        was = json.loads((run / "config.json").read_text())
    except (OSError, json.JSONDecodeError):
        return  # latest/ alone decides (its absence is the error)
    if not isinstance(was, dict):
        return
    now = asdict(cfg)
    for key, value in now.items():
        if key in RESUMABLE_CHANGES or key not in was:
            continue
        old = list(was[key]) if isinstance(was[key], (list, tuple)) else was[key]
        new = list(value) if isinstance(value, (list, tuple)) else value
        if old != new:
            raise InputError(f"--resume: {run} was started with {key} = {old!r}, the configuration gives {new!r};"
                             " resume with the run's settings (only epochs, patience and checkpoint_every may"
                             " change) or use --overwrite")


def _save_latest(run: Path, model, opt, state: dict) -> None:
    tmp = checkpoint.fresh_dir(run / ".tmp-latest")
    checkpoint.save_state(tmp, model, opt, state)
    checkpoint.swap_dir(tmp, run / "latest")


def _save_best(run: Path, model) -> None:
    from safetensors.torch import save_file

    with atomic.atomic_path(run / "best.safetensors") as tmp:
        save_file({k: t.detach().contiguous() for k, t in model.state_dict().items()}, str(tmp))




def split_of_run(run_dir) -> dict | None:
    """The split draw a run was trained on (``config.json``'s ``split_draw``; None: a run from before it)."""
    try:
        doc = json.loads((Path(run_dir) / "config.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        return None
    d = doc.get("split_draw") if isinstance(doc, dict) else None
    return d if isinstance(d, dict) else None


def _draw_options(record: dict | None) -> dict:
    """The ``split_draw`` options that re-draw a recorded split (none for the manifest's split)."""
    if not record or record.get("split_seed") is None:
        return {}
    return {k: record.get(k) for k in ("split_seed", "split_trees", "val_fraction")}


def train(data_dir, cfg: RefineConfig, run_dir, resume: bool = False, max_steps: int | None = None,
          split_draw: dict | None = None) -> dict:
    """Train; returns the summary (also RUN/summary.json). ``max_steps``: stop after that many optimizer
    steps of this call (with a latest checkpoint). SIGTERM stops the run at the end of the current step after
    saving ``latest/``: the summary says ``stopped = "sigterm"``. ``split_draw``: the trees re-drawn at read
    time (``split_seed``, ``split_trees``, ``val_fraction``: :func:`orchardgen.calib.fit.split_entries`),
    recorded in ``config.json`` and the summary (``split_draw``); a resumed run keeps its draw."""
    from orchardgen.dataset.select import split_entries

    cfg.check()
    cfg.calibration()  # a bad calib.json is a one-line error before any work
    run = Path(run_dir)
    if run.exists() and not run.is_dir():
        raise InputError(f"--out: {run} exists and is not a directory")
    if not resume and holds_run(run):
        raise InputError(f"--out: {run} already holds a refinement run; use --resume to continue it or --overwrite"
                         " to replace it")
    if resume:
        _check_resumable(run, cfg)
        was = split_of_run(run)
        if was is not None and not any(v is not None for v in (split_draw or {}).values()):
            split_draw = _draw_options(was)  # resumed on its own draw
    by_split, draw = split_entries(data_dir, (cfg.train_split, cfg.val_split), split_draw)
    if resume and was is not None and was != draw:
        how = "the manifest's split" if was.get("split_seed") is None else f"--split-seed {was['split_seed']}"
        raise InputError(f"--resume: {run} was trained on {how} (trees {was.get('trees')}), these options give"
                         f" {draw['trees']}; resume with the run's"
                         " --split-seed options or use --overwrite")
    torch.manual_seed(cfg.seed)
    model = build(cfg)
    params = [p for p in model.parameters() if p.requires_grad]
    counts = parameter_counts(model)
    log.info(f"refiner {cfg.arch} {cfg.model} ({cfg.inputs}, {2 * cfg.pairs} views, fusion"
             f" {'on' if cfg.fusion else 'off'}): {counts['trainable']:,} trainable parameters,"
             f" {counts['frozen']:,} frozen")
    opt = make_optimizer(cfg, params)
    state = {"epoch": 0, "step_in_epoch": 0, "groups_in_epoch": 0, "step": 0, "select": cfg.select, "best": None,
             "best_epoch": None, "bad": 0, "history": [], "epoch_loss_sum": 0.0, "stopped": None}
    if resume:
        doc = checkpoint.load_state(checkpoint.latest_dir(run), model, opt)
        doc.pop("optimizer", None)
        was = doc.get("select", "silog")  # runs from before the key selected on the validation loss
        if was != cfg.select:
            raise InputError(f"--resume: {run} selects best on {was}, the configuration on {cfg.select};"
                             f" set select = \"{was}\" to resume it")
        state.update(doc)
        if "groups_in_epoch" not in doc:  # a run from before batches: one group a step
            state["groups_in_epoch"] = state["step_in_epoch"]
        if state["best"] is not None and state["best_epoch"] is None and state["history"]:  # an older run
            state["best_epoch"] = min(state["history"], key=lambda h: h.get("val_loss", math.inf))["epoch"]
    plan = GroupPlan(data_dir, cfg.train_split, cfg.pred, cfg.pairs, (cfg.width, cfg.height), cfg.calibration(),
                     entries=by_split[cfg.train_split])
    n_groups = len(plan)
    if n_groups == 0:
        raise InputError(f"{data_dir}: no stereo groups of {cfg.pairs} pair(s) with predictions {cfg.pred!r}"
                         f" in split {cfg.train_split!r}")
    steps_per_epoch = -(-n_groups // cfg.batch_size)  # the last batch of an epoch may be smaller
    run.mkdir(parents=True, exist_ok=True)
    atomic.write_text(run / "config.json", json.dumps({**asdict(cfg), "split_draw": draw, "parameters": counts},
                                                      indent=1))
    select_key = SELECT[cfg.select]
    steps_now = 0
    stopped = None
    saved_at = None  # the (epoch, step in epoch, step) latest/ holds, so nothing is saved twice

    def checkpoint_now():
        nonlocal saved_at
        here = (state["epoch"], state["step_in_epoch"], state["step"])
        if saved_at != here:
            _save_latest(run, model, opt, dict(state))
        saved_at = here

    def batches(stream):
        batch = []
        for g in stream:
            batch.append(g)
            if len(batch) == cfg.batch_size:
                yield batch
                batch = []
        if batch:
            yield batch

    model.train()
    with checkpoint.StopOnSignal() as signals:
        while state["epoch"] < cfg.epochs and state["stopped"] is None and stopped is None:
            epoch = state["epoch"]
            rng = np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(epoch,)))
            for groups in batches(plan.stream(rng, skip=state["groups_in_epoch"])):  # consumed groups left out
                for group in opt.param_groups:  # linear warm-up
                    group["lr"] = lr_at(cfg, state["step"], steps_per_epoch)
                rgb, d, gt, masks = _batch(groups)
                loss = group_loss(model(rgb, d), gt, masks, cfg)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, cfg.clip)
                opt.step()
                state["step"] += 1
                state["step_in_epoch"] += 1
                state["groups_in_epoch"] += len(groups)
                state["epoch_loss_sum"] += float(loss.detach())
                steps_now += 1
                if cfg.checkpoint_every and state["step"] % cfg.checkpoint_every == 0:
                    checkpoint_now()
                if signals.requested is not None:
                    stopped = "sigterm"
                    break
                if max_steps is not None and steps_now >= max_steps:
                    stopped = "max_steps"
                    break
            if stopped == "sigterm" or (stopped is not None and state["groups_in_epoch"] < n_groups):
                break  # a SIGTERM leaves the epoch's validation to the resumed run
            # End of an epoch: validate, record, select, early stopping, checkpoint.
            v = validate(model, data_dir, cfg, by_split[cfg.val_split])
            value = v[select_key]
            improved = state["best_epoch"] is None or (
                math.isfinite(value) and not (state["best"] is not None and math.isfinite(state["best"])
                                              and value >= state["best"]))
            if improved:
                state["best"], state["best_epoch"], state["bad"] = value, epoch, 0
                _save_best(run, model)
            else:
                state["bad"] += 1
            row = {"epoch": epoch, "steps": state["step"],
                   "train_loss": state["epoch_loss_sum"] / max(state["step_in_epoch"], 1), **v,
                   "select": cfg.select, "val_selected": value, "best_epoch": state["best_epoch"]}
            state["history"].append(row)
            checkpoint.write_history(run, state["history"])
            log.info(f"epoch {epoch}: train loss {row['train_loss']:.4f}, val loss {v['val_loss']:.4f}, val RMSE"
                     f" per view {v['val_rmse_per_view']:.4f} m (pooled {v['val_rmse_pooled']:.4f} m, {cfg.score_at}"
                     f" size), invalid {v['invalid_pixels']}/{v['val_pixels']}" + (" (best)" if improved else ""))
            state["epoch"] += 1
            state["step_in_epoch"] = 0
            state["groups_in_epoch"] = 0
            state["epoch_loss_sum"] = 0.0
            if state["bad"] >= cfg.patience:
                state["stopped"] = "early_stopping"
            checkpoint_now()
            if stopped is None and signals.requested is not None:
                stopped = "sigterm"
    stopped = stopped or state["stopped"] or "epochs"
    checkpoint_now()
    best_row = next((h for h in state["history"] if h["epoch"] == state["best_epoch"]), None)
    summary = {"stopped": stopped, "step": state["step"], "epoch": state["epoch"], "select": cfg.select,
               "score_at": cfg.score_at, "best_epoch": state["best_epoch"], "best_value": state["best"],
               "best_val": best_row, "history": state["history"],
               "trainable_parameters": counts["trainable"], "frozen_parameters": counts["frozen"],
               "arch": cfg.arch, "split_draw": draw}
    atomic.write_text(run / "summary.json", json.dumps(summary, indent=1, default=float))
    if stopped == "sigterm":
        log.warning(f"SIGTERM: saved {run / 'latest'} at step {state['step']}; continue with --resume")
    return summary


def run_config(run_dir) -> RefineConfig:
    """The configuration a run was trained with (its ``config.json``)."""
    from orchardgen.errors import read_json

    p = Path(run_dir) / "config.json"
    if not p.is_file():
        raise InputError(f"--run: {run_dir}: not a refinement run (no config.json)")
    doc = read_json(p, "a refinement run's config.json")
    if not isinstance(doc, dict):
        raise InputError(f"--run: {p}: must be a JSON object")
    doc.pop("split_draw", None)  # the run's split: split_of_run
    doc.pop("parameters", None)  # the parameter counts, recorded when the run started
    return from_run(doc, f"--run: {p}")


def load_run(run_dir):
    from safetensors.torch import load_file

    run = Path(run_dir)
    cfg = run_config(run)
    model = build(cfg)
    weights = checkpoint.run_weights(run, f"--run: {run_dir}")
    model.load_state_dict(load_file(str(weights)))
    return model.eval(), cfg


def predict(run_dir, data_dir, name: str, split: str | None = None, score_at: str | None = None,
            split_draw: dict | None = None) -> dict:
    """Refined depth of every target view that has a group, as a metric prediction set at the frames' size
    (the refined map upsampled by nearest neighbour). The returned manifest's ``refine_score`` holds each
    split's score on the run's target mask at ``score_at`` (default: the run's). The splits are the run's
    (its trees re-drawn with its ``--split-seed``, or the manifest's), or ``split_draw``'s; the draw is in
    the set's source (``split_draw``)."""
    import cv2

    from orchardgen import dataset
    from orchardgen.depth.metrics import FLOOR_M, MetricAccumulator
    from orchardgen.depth.predictions import Writer
    from orchardgen.refine.config import SCORE_AT

    model, cfg = load_run(run_dir)
    score_at = score_at or cfg.score_at
    if score_at not in SCORE_AT:
        raise InputError(f"--score-at: must be one of {', '.join(SCORE_AT)}, got {score_at!r}")
    from orchardgen.dataset.select import split_entries

    ds = dataset.open(data_dir)
    if not any(v is not None for v in (split_draw or {}).values()):
        split_draw = _draw_options(split_of_run(run_dir))
    if split_draw:
        splits = [split] if split else ["train", "val"]
    else:
        splits = [split] if split else sorted(ds.splits)
    by_split, draw = split_entries(data_dir, splits, split_draw)
    scores = {}
    source = {"refine_run": str(Path(run_dir).resolve()), "model": cfg.model, "pairs": cfg.pairs,
              "fusion": cfg.fusion, "inputs": cfg.inputs, "input_predictions": cfg.pred,
              "working_size": [cfg.width, cfg.height], "upsampling": "nearest", "split_draw": draw}
    with Writer(data_dir, name, "metric", source) as w:
        for sp in splits:
            acc = MetricAccumulator(FLOOR_M)
            for e in by_split[sp]:
                out = {}
                sizes = {}
                for row in ds.rows(e, columns=["frame_id", "width", "height"], decode=False):
                    sizes[row["frame_id"]] = (row["width"], row["height"])
                for g in view_groups(data_dir, sp, cfg.pred, cfg.pairs, (cfg.width, cfg.height), cfg.calibration(),
                                     entries=[e], full=score_at == "full"):
                    if g["frame_ids"][0] in out:
                        continue
                    rgb, d, _ = _tensors(g)
                    with torch.no_grad():
                        pred = model(rgb, d)[0, 0].numpy()
                    score_target(acc, pred, g, cfg.target, score_at)
                    W, H = sizes[g["frame_ids"][0]]
                    out[g["frame_ids"][0]] = cv2.resize(pred, (W, H), interpolation=cv2.INTER_NEAREST)
                ordered = [(fid, out[fid]) for fid in sizes if fid in out]
                if ordered:
                    w.write_task(e["task_id"], iter(ordered))
            scores[sp] = {k: None if isinstance(v, float) and not math.isfinite(v) else v  # strict JSON
                          for k, v in score_doc(acc, score_at, cfg.target).items()}
        return w.finish([], [], {"refine_score": scores})
