"""Training and prediction for the multi-view refiners.

Loss: SiLog summed over the views of a group, on the target mask within the depth range (a batch of
``batch_size`` groups: the mean over its groups). Adam or AdamW (``optimizer``, ``weight_decay``) with a
linear warm-up (``warmup_steps`` optimizer steps, or ``warmup_epochs`` epochs) and gradient clipping. The
architecture is ``arch``'s (:func:`build`); the trainable and frozen parameter counts are logged when a run
starts and recorded in ``run_config.json`` (``parameters``) and the summary.

The loop, the checkpoints, ``--resume`` (only ``epochs``, ``patience`` and ``checkpoint_every`` may change)
and the run folder are the skeleton's (:mod:`orchardgen.learn`); what is the refiner's own: the model, the
batches (view groups through the shuffle buffer: on resume the consumed groups of the epoch are left out
without decoding the shards whose groups were all among them, :meth:`GroupPlan.stream`), the loss and the
validation. The history (``epochs.jsonl``, and in the summary) has one row an epoch with the training loss,
the validation loss, RMSE and AbsRel over the target mask **per view then averaged** (``*_per_view``, the
headline) and **pixel-pooled** (``*_pooled``), ``invalid_pixels`` and ``invalid_fraction`` (refined depths ≤ 0
or non-finite are scored at :data:`orchardgen.depth.metrics.FLOOR_M` and counted), ``score_at``, the selected
value and the best epoch so far. Every validation view is scored once, as its group's target, on every masked
pixel with positive finite ground truth: at the working size against nearest-resized ground truth
(``score_at = "working"``, the seed's protocol) or at the frame's resolution with the refined map upsampled by
nearest neighbour (``"full"``). ``best/model.safetensors`` holds the weights of the epoch with the lowest
``select`` value (default ``rmse``: the validation RMSE per view).

A directory that already holds a run is refused unless resumed (:func:`clear_run` empties it for
``--overwrite``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from orchardgen.errors import InputError
from orchardgen.learn import loop as fit, run as runs
from orchardgen.learn.loop import Learner
from orchardgen.refine.config import RESUMABLE_CHANGES, SELECT, RefineConfig, from_run
from orchardgen.refine.data import MASK_NAMES, GroupPlan, RefineInput, open_input, view_groups
from orchardgen.refine.models import (DinoRGBDRefiner, PaperDinoRefiner, PaperStereoUNet, StereoUNet,
                                      parameter_counts, tiny_dino)
from orchardgen.train.losses import silog

log = logging.getLogger("orchardgen.refine")
STAGE = "refine"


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


def _tensors(g, device="cpu"):
    rgb = torch.from_numpy(g["rgb"][None]).float().to(device)
    d = torch.from_numpy(g["depth_in"][None]).float().to(device)
    gt = torch.from_numpy(g["gt"][None]).float().to(device)
    return rgb, d, gt


def _batch(groups: list[dict], device="cpu"):
    """A batch of view groups (same views and size): rgb, depth, gt tensors (B, V, ...) on ``device`` and masks
    (B, V, 4, H, W)."""
    if len(groups) == 1:  # one group: its (V, 4, H, W) masks, the loss as it always was
        return (*_tensors(groups[0], device), groups[0]["masks"])
    stack = [np.stack([g[k] for g in groups]) for k in ("rgb", "depth_in", "gt")]
    return (*(torch.from_numpy(a).float().to(device) for a in stack), np.stack([g["masks"] for g in groups]))


def group_loss(out, gt, masks, cfg: RefineConfig):
    """SiLog summed over the views of a group; ``masks`` (V, 4, H, W) for one group, or (B, V, 4, H, W) for a
    batch (then the mean over its groups)."""
    t = MASK_NAMES.index(cfg.target)
    if masks.ndim == 5:
        return sum(group_loss(out[b:b + 1], gt[b:b + 1], masks[b], cfg) for b in range(len(masks))) / len(masks)
    m = torch.from_numpy(masks[None, :, t]).to(gt.device) & (gt >= cfg.depth_range[0]) & (gt <= cfg.depth_range[1])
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


def validate(model, data, cfg: RefineConfig, entries=None) -> dict:
    """Validation loss and metrics (see the module notes); ``data``: the opened :class:`~orchardgen.refine.data.RefineInput`
    (or a dataset folder: opened here, with the configuration's calibration); ``entries``: the validation shards
    (default: the split's)."""
    from orchardgen.depth.metrics import FLOOR_M, MetricAccumulator

    model.eval()
    losses = []
    acc = MetricAccumulator(FLOOR_M)
    with torch.no_grad():
        for g in view_groups(data, cfg.val_split, cfg.pred, cfg.pairs, (cfg.width, cfg.height),
                             data.calib if isinstance(data, RefineInput) else cfg.calibration(), entries=entries,
                             full=cfg.score_at == "full"):
            rgb, d, gt = _tensors(g, _device_of(model))
            out = model(rgb, d)
            losses.append(float(group_loss(out, gt, g["masks"], cfg)))
            score_target(acc, out[0, 0].cpu().numpy(), g, cfg.target, cfg.score_at)
    model.train()
    return {"val_loss": float(np.mean(losses)) if losses else float("nan"),
            **score_doc(acc, cfg.score_at, cfg.target, "val_")}


def holds_run(run: Path) -> bool:
    return runs.holds_run(Path(run))


def clear_run(run_dir) -> None:
    """Remove what a run directory holds (:data:`orchardgen.learn.run.RUN_FILES`), for ``--overwrite``."""
    runs.clear(Path(run_dir))


def split_of_run(run_dir) -> dict | None:
    """The split draw a run was trained on (``run_config.json``'s ``split_draw``)."""
    d = runs.read_config(Path(run_dir), STAGE).record.get("split_draw")
    return d if isinstance(d, dict) else None


def _draw_options(record: dict | None) -> dict:
    """The ``split_draw`` options that re-draw a recorded split and its frame selection (none for the manifest's
    split of every frame)."""
    if not record:
        return {}
    sel = record.get("selection") if isinstance(record.get("selection"), dict) else {}
    out = {k: sel.get(k) or None for k in ("camera_sets", "materials", "views") if sel.get(k)}
    if record.get("split_seed") is not None:
        out.update({k: record.get(k) for k in ("split_seed", "split_trees", "val_fraction")})
    return out


class RefineLearner(Learner):
    """The refiner's part of the training loop: view groups through a shuffle buffer, SiLog, warm-up, clipping."""

    stage = STAGE
    log = log
    resumable = RESUMABLE_CHANGES

    def __init__(self, model, opt, cfg: RefineConfig, params, plan, source, val_entries, device="cpu"):
        super().__init__(model, opt, cfg)
        self.device = device
        self.select_key = SELECT[cfg.select]
        self.params, self.plan, self.source, self.val_entries = params, plan, source, val_entries
        self.n_groups = len(plan)
        self.spe = -(-self.n_groups // cfg.batch_size)  # the last batch of an epoch may be smaller

    def steps_in_epoch(self, epoch: int) -> int:
        return self.spe

    def batches(self, epoch: int, skip: int):
        rng = np.random.default_rng(np.random.SeedSequence(self.cfg.seed, spawn_key=(epoch,)))
        batch = []
        for g in self.plan.stream(rng, skip=min(skip * self.cfg.batch_size, self.n_groups)):  # consumed: left out
            batch.append(g)
            if len(batch) == self.cfg.batch_size:
                yield batch
                batch = []
        if batch:
            yield batch

    def train_step(self, groups, state) -> float:
        cfg = self.cfg
        for group in self.opt.param_groups:  # linear warm-up
            group["lr"] = lr_at(cfg, state.step, self.spe)
        rgb, d, gt, masks = _batch(groups, self.device)
        loss = group_loss(self.model(rgb, d), gt, masks, cfg)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, cfg.clip)
        self.opt.step()
        return float(loss.detach())

    def validate(self, epoch: int) -> dict:
        return validate(self.model, self.source, self.cfg, self.val_entries)

    def describe(self, row: dict) -> str:
        return (f"train loss {row['train_loss']:.4f}, val loss {row['val_loss']:.4f}, val RMSE per view"
                f" {row['val_rmse_per_view']:.4f} m (pooled {row['val_rmse_pooled']:.4f} m, {self.cfg.score_at}"
                f" size), invalid {row['invalid_pixels']}/{row['val_pixels']}")


def train(data_dir, cfg: RefineConfig, run_dir, resume: bool = False, max_steps: int | None = None,
          split_draw: dict | None = None, device: str = "cpu") -> dict:
    """Train; returns the summary (also RUN/summary.json). ``max_steps``: stop after that many optimizer
    steps of this call (with a latest checkpoint). SIGTERM stops the run at the end of the current step after
    saving ``latest/``: the summary says ``stopped = "sigterm"``. ``split_draw``: the trees re-drawn at read
    time (``split_seed``, ``split_trees``, ``val_fraction``: :func:`orchardgen.dataset.select.split_entries`),
    recorded in ``run_config.json`` and the summary (``split_draw``); a resumed run keeps its draw. ``device``:
    the torch device the model trains on (a resolved ``--device``: cpu, cuda, cuda:N, mps)."""
    from orchardgen.dataset.select import split_entries

    cfg.check()
    calibration = cfg.calibration()  # read and checked once: a bad calib.json is one line before any work
    run = Path(run_dir)
    if run.exists() and not run.is_dir():
        raise InputError(f"--out: {run} exists and is not a directory")
    if not resume and holds_run(run):
        raise InputError(f"--out: {run} already holds a refinement run; use --resume to continue it or --overwrite"
                         " to replace it")
    was = None
    if resume:
        was = runs.check_resume(run, STAGE, asdict(cfg), RESUMABLE_CHANGES).record.get("split_draw")  # before work
        if was is not None and not any(v is not None for v in (split_draw or {}).values()):
            split_draw = _draw_options(was)  # resumed on its own draw
    by_split, draw = split_entries(data_dir, (cfg.train_split, cfg.val_split), split_draw)
    if was is not None and was != draw:
        how = "the manifest's split" if was.get("split_seed") is None else f"--split-seed {was['split_seed']}"
        raise InputError(f"--resume: {run} was trained on {how} (trees {was.get('trees')}), these options give"
                         f" {draw['trees']}; resume with the run's"
                         " --split-seed options or use --overwrite")
    torch.manual_seed(cfg.seed)
    model = build(cfg).to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    counts = parameter_counts(model)
    log.info(f"refiner {cfg.arch} {cfg.model} ({cfg.inputs}, {2 * cfg.pairs} views, fusion"
             f" {'on' if cfg.fusion else 'off'}): {counts['trainable']:,} trainable parameters,"
             f" {counts['frozen']:,} frozen")
    source = open_input(data_dir, cfg.pred, calibration)  # opened once: the plan and every validation read it
    plan = GroupPlan(source, cfg.train_split, cfg.pred, cfg.pairs, (cfg.width, cfg.height), calibration,
                     entries=by_split[cfg.train_split])
    if len(plan) == 0:
        raise InputError(f"{data_dir}: no stereo groups of {cfg.pairs} pair(s) with predictions {cfg.pred!r}"
                         f" in split {cfg.train_split!r}")
    learner = RefineLearner(model, make_optimizer(cfg, params), cfg, params, plan, source, by_split[cfg.val_split],
                            device)
    fit.start(run, learner, asdict(cfg), data_dir, {"split_draw": draw, "parameters": counts}, resume)
    model.train()
    state, reason = fit.fit(learner, run, resume=resume, max_steps=max_steps)
    s = fit.summary(learner, state, reason, counts["trainable"], counts["trainable"] + counts["frozen"],
                    {"score_at": cfg.score_at, "arch": cfg.arch, "frozen_parameters": counts["frozen"],
                     "split_draw": draw})
    s.write(run / runs.SUMMARY)
    return s.to_json()


def run_config(run_dir) -> RefineConfig:
    """The configuration a run was trained with (its ``run_config.json``)."""
    doc = runs.read_config(Path(run_dir), STAGE)
    return from_run(dict(doc.config), f"--run: {Path(run_dir) / runs.CONFIG}")


def load_run(run_dir, device: str = "cpu"):
    from safetensors.torch import load_file

    run = Path(run_dir)
    cfg = run_config(run)
    model = build(cfg)
    model.load_state_dict(load_file(str(runs.weights(run))))
    return model.to(device).eval(), cfg


def _device_of(model) -> torch.device:
    """Where ``model``'s parameters are (the CPU for a model without any)."""
    p = next(model.parameters(), None)
    return p.device if p is not None else torch.device("cpu")


def predict(run_dir, data_dir, name: str, split: str | None = None, score_at: str | None = None,
            split_draw: dict | None = None, device: str = "cpu") -> dict:
    """Refined depth of every target view that has a group, as a metric prediction set at the frames' size
    (the refined map upsampled by nearest neighbour). The returned manifest's ``refine_score`` holds each
    split's score on the run's target mask at ``score_at`` (default: the run's). The splits are the run's
    (its trees re-drawn with its ``--split-seed``, or the manifest's), or ``split_draw``'s; the draw is in
    the set's source (``split_draw``)."""
    import cv2

    from orchardgen.depth.metrics import FLOOR_M, MetricAccumulator
    from orchardgen.learn.predict import write_set
    from orchardgen.refine.config import SCORE_AT

    model, cfg = load_run(run_dir, device)
    score_at = score_at or cfg.score_at
    if score_at not in SCORE_AT:
        raise InputError(f"--score-at: must be one of {', '.join(SCORE_AT)}, got {score_at!r}")
    from orchardgen.dataset.select import split_entries

    inp = open_input(data_dir, cfg.pred, cfg.calibration())  # opened once for every split and shard
    ds = inp.ds
    if not any(v is not None for v in (split_draw or {}).values()):
        split_draw = _draw_options(split_of_run(run_dir))
    if split_draw:
        splits = [split] if split else ["train", "val"]
    else:
        splits = [split] if split else sorted(ds.splits)
    by_split, draw = split_entries(data_dir, splits, split_draw)
    scores = {}
    source = {"model": cfg.model, "pairs": cfg.pairs, "fusion": cfg.fusion, "inputs": cfg.inputs,
              "input_predictions": cfg.pred, "working_size": [cfg.width, cfg.height], "upsampling": "nearest",
              "split_draw": draw}

    def tasks():
        for sp in splits:
            acc = MetricAccumulator(FLOOR_M)
            for e in by_split[sp]:
                out = {}
                sizes = {}
                for row in ds.rows(e, columns=["frame_id", "width", "height"], decode=False):
                    sizes[row["frame_id"]] = (row["width"], row["height"])
                for g in view_groups(inp, sp, cfg.pred, cfg.pairs, (cfg.width, cfg.height), inp.calib,
                                     entries=[e], full=score_at == "full"):
                    if g["frame_ids"][0] in out:
                        continue
                    rgb, d, _ = _tensors(g, device)
                    with torch.no_grad():
                        pred = model(rgb, d)[0, 0].cpu().numpy()
                    score_target(acc, pred, g, cfg.target, score_at)
                    W, H = sizes[g["frame_ids"][0]]
                    out[g["frame_ids"][0]] = cv2.resize(pred, (W, H), interpolation=cv2.INTER_NEAREST)
                yield e["task_id"], [(fid, out[fid]) for fid in sizes if fid in out]
            scores[sp] = {k: None if isinstance(v, float) and not math.isfinite(v) else v  # strict JSON
                          for k, v in score_doc(acc, score_at, cfg.target).items()}

    return write_set(run_dir, STAGE, data_dir, name, source, tasks(), lambda: {"refine_score": scores})
