"""Training configuration (``orchardgen.train/1`` TOML); see ``configs/train_default.toml``.

:class:`TrainConfig` is flat; each field names the TOML section it is read from (``[model]``, ``[data]``,
``[loss]``, ``[optim]``, ``[train]``, ``[curriculum]``, ``[lora]``) and, where it differs, its key there.
Defaults, bounds and choices live on the fields; :func:`load` reads a file with the generic reader.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from orchardgen.config import Table, check_schema, fill, opt
from orchardgen.vocab import TARGETS

SCHEMA = "orchardgen.train/1"
OPTIMIZERS = ("adamw", "adam")
"""``[optim] optimizer``: AdamW (decoupled weight decay, DA2's recipe) | Adam (paper 002; weight decay, if any,
as an L2 term in the gradient)."""
SCHEDULES = ("poly", "multistep")
"""``[optim] schedule``: poly (lr · (1 − step/total)^poly_power, DA2's) | multistep (lr · gamma^k after the
k-th of ``milestones``, paper 002)."""
LORA_TARGETS = ("qv", "qkv", "qkvo")
"""``[lora] targets``: which attention projections of every encoder block get adapters (q, k, v, o = output)."""


def _heads():
    from orchardgen.train.heads import names  # the registry: a registered head is a valid [model] head

    return names()


def _box_modes():
    from orchardgen.train.losses import BOX_MODES  # torch: only when a config is read

    return BOX_MODES


@dataclass
class TrainConfig:
    init: str = opt("tiny", section="model", doc="tiny (random, not pretrained) or a Hugging Face DA2 directory")
    max_depth: int = opt(20, lo=1, hi=1000, section="model", doc="metric head output: sigmoid * max_depth (m)")
    head: str = opt("dpt", choices=_heads, section="model", doc="dpt | lite_fpn | bins | scaleformer (with"
                    " adapter = \"daa\") | a head registered in orchardgen.train.heads")
    lite_fpn_width: int = opt(64, lo=8, hi=1024, section="model")
    lite_fpn_smoothing: str = opt("finest", choices=("finest", "each"), section="model",
                                  doc="lite_fpn: one dw-separable block with norms on the finest level (paper 000)"
                                      " | after each addition, without norms (models saved before the option)")
    lite_fpn_head_at: str = opt("grid", choices=("grid", "image"), section="model",
                                doc="lite_fpn: the output head on 4x the patch grid, the depth upsampled after it"
                                    " | on p1 upsampled to the input size first (paper 000's order; 8x the"
                                    " decoder's FLOPs)")
    bins: int = opt(128, lo=2, hi=4096, section="model", doc="bins head: number of depth bins")
    bins_spacing: str = opt("uniform", choices=("uniform", "log"), section="model", doc="bins head: bin centres")
    bins_range: tuple[float, float] | None = opt(None, lo=0, section="model",
                                                 doc="bins head: [d_min, d_max] (absent: data.depth_range)")
    bins_relative_epochs: int = opt(0, lo=0, section="model",
                                    doc="bins head, two-stage: first N epochs relative branch only, then joint")
    adapter: str = opt("none", choices=("none", "daa"), section="model",
                       doc="daa: distortion-aware adapters beside the frozen encoder's blocks (paper 002)")
    sh_order: int = opt(3, lo=0, hi=8, section="model", doc="daa: camera embedding, real SH up to order L")
    daa_rank: int = opt(32, lo=1, hi=1024, section="model", doc="daa: rank r of the adapters' queries A_i B_i")
    scaleformer_layers: int = opt(1, lo=1, hi=2, section="model", doc="scaleformer head: decoder layers")
    daa_tune_dpt: bool = opt(False, section="model", doc="daa: also train the DPT neck and head")
    size: int = opt(266, lo=14, hi=4096, section="data", doc="training crop, a multiple of 14")
    target: str = opt("trunk", choices=(*TARGETS, "all"), section="data",
                      doc="supervised mask (all: every pixel with a surface)")
    depth_range: tuple[float, float] = opt((0.05, 20.0), lo=0, section="data")
    batch_size: int = opt(4, lo=1, section="data")
    workers: int = opt(0, lo=0, hi=64, section="data", doc="DataLoader worker processes")
    shuffle_buffer: int = opt(16, lo=0, section="data")
    train_split: str = opt("train", section="data")
    val_split: str = opt("val", section="data")
    camera_sets: list[str] = opt([], section="data", doc="[] = every camera set; cam[0:4]: positions 0-3 of cam")
    split_seed: int | None = opt(None, lo=0, hi=2**31 - 1, section="data",
                                 doc="re-draw the train/val trees with this seed (absent: the manifest's split)")
    split_trees: int | None = opt(None, lo=2, section="data", doc="with split_seed: trees drawn (absent: all)")
    val_fraction: float = opt(0.2, lo=0, hi=1, lo_open=True, section="data", doc="with split_seed: validation share")
    materials: list[str] = opt([], section="data", doc="[] = every bark material (the paper's ablations: bark_brown_02)")
    views: str = opt("all", choices=("all", "one-per-rig"), section="data",
                     doc="one-per-rig: one view of each stereo rig, seeded per tree, set and shot")
    rig_views: list[str] = opt([], section="data", doc="[] = every view of a rig; [\"l\", \"r\"]: only those "
                               "(one-per-rig then draws among them; the paper: l or r, no centre)")
    silog_lambda: float = opt(0.5, lo=0, hi=1, section="loss")
    box_mode: str = opt("none", choices=_box_modes, section="loss")
    box_lambda: float = opt(0.2, lo=0, section="loss", doc="λ of the anchor mode's L1 box term")
    ssim_weight: float = opt(0.0, lo=0, section="loss", doc="weight of the SSIM term added to the SiLog (0 = off)")
    silog_weight: float = opt(1.0, lo=0, section="loss", doc="weight of the SiLog term")
    l1_weight: float = opt(0.0, lo=0, section="loss", doc="weight of an L1 term on the supervised pixels (0 = off)")
    lr: float = opt(1e-4, lo=0, lo_open=True, section="optim", doc="encoder learning rate")
    head_lr_mult: float = opt(10.0, lo=0, section="optim")
    weight_decay: float = opt(0.01, lo=0, section="optim")
    poly_power: float = opt(0.9, lo=0, section="optim")
    optimizer: str = opt("adamw", choices=OPTIMIZERS, section="optim", doc="adamw | adam (paper 002)")
    schedule: str = opt("poly", choices=SCHEDULES, section="optim", doc="poly | multistep (paper 002)")
    milestones: list[float] = opt([0.6, 0.8], lo=0, hi=1, section="optim",
                                  doc="multistep: fractions of the run's steps where lr is multiplied by gamma")
    gamma: float = opt(0.1, lo=0, hi=1, lo_open=True, section="optim", doc="multistep: the factor at each milestone")
    epochs: int = opt(3, lo=1, section="train")
    iterations: int = opt(0, lo=0, section="train",
                          doc="0 = `epochs` epochs; N = N optimizer steps in all, epochs repeating the data (paper 002: 50,000)")
    patience: int = opt(2, lo=1, section="train")
    seed: int = opt(0, lo=0, section="train")
    amp: bool = opt(True, section="train", doc="bfloat16 autocast on CUDA")
    max_steps_per_epoch: int = opt(0, lo=0, section="train", doc="0 = every batch")
    select: str = opt("rmse", choices=("rmse", "silog", "abs_rel"), section="train",
                      doc="picks best/ and drives early stopping")
    checkpoint_every: int = opt(0, lo=0, section="train", doc="also save latest/ every N steps (0 = off)")
    curriculum_epochs: int = opt(0, lo=0, section="curriculum", key="epochs")
    curriculum_camera_sets: list[str] = opt([], section="curriculum", key="camera_sets")
    lora: bool = opt(False, section="lora", key="enabled")
    lora_rank: int = opt(4, lo=1, section="lora", key="rank")
    lora_alpha: int | None = opt(None, lo=1, section="lora", key="alpha",
                                 doc="LoRA scale s = alpha / rank (absent: alpha = rank, s = 1; paper 000)")
    lora_targets: str = opt("qkv", choices=LORA_TARGETS, section="lora", key="targets",
                            doc="attention projections adapted: qv | qkv (paper 000's choice) | qkvo (+ output)")

    @property
    def lora_alpha_effective(self) -> int:
        """``[lora] alpha``, or the rank where the file gives none (paper 000: alpha = rank)."""
        return self.lora_rank if self.lora_alpha is None else self.lora_alpha

    def to_dict(self) -> dict:
        """The resolved configuration (``run_config.json``'s ``config``): ``lora_alpha`` is the effective alpha."""
        return {**asdict(self), "lora_alpha": self.lora_alpha_effective}

    def config_check(self, t: Table) -> None:
        if self.size % 14:
            t.fail("data.size", f"must be a multiple of 14 (the DINOv2 patch), got {self.size}")
        if self.depth_range[0] >= self.depth_range[1]:
            t.fail("data.depth_range", f"must be [min, max] with min < max, got {list(self.depth_range)}")
        lo, hi = self.bins_range or self.depth_range
        if lo >= hi or (self.bins_spacing == "log" and lo <= 0):
            t.fail("model.bins_range", f"must be [min, max] with {'0 < ' if self.bins_spacing == 'log' else ''}"
                   f"min < max, got {[lo, hi]}")
        if self.bins_relative_epochs and self.head != "bins":
            t.fail("model.bins_relative_epochs", f"only for head = \"bins\", not {self.head!r}")
        if self.head == "scaleformer" and self.adapter != "daa":
            t.fail("model.head", "scaleformer reads the adapters' query: it needs adapter = \"daa\"")
        if self.adapter == "daa" and self.head not in ("dpt", "scaleformer"):
            t.fail("model.adapter", f"daa goes with head = \"scaleformer\" or \"dpt\", not {self.head!r}")
        if self.adapter == "daa" and self.lora:
            t.fail("lora.enabled", "LoRA and the daa adapters both adapt the frozen encoder: choose one")
        if self.split_seed is None and self.split_trees is not None:
            t.fail("data.split_trees", "only with data.split_seed")
        if self.val_fraction >= 1:
            t.fail("data.val_fraction", f"must be < 1 (some trees must train), got {self.val_fraction:g}")
        if self.split_seed is not None and (self.train_split, self.val_split) != ("train", "val"):
            t.fail("data.split_seed", "re-drawn splits are train and val: leave data.train_split and data.val_split")
        if not (self.silog_weight or self.ssim_weight or self.l1_weight):
            t.fail("loss.silog_weight", "every loss weight (silog, ssim, l1) is 0: nothing to train on")
        if list(self.milestones) != sorted(set(self.milestones)):
            t.fail("optim.milestones", f"must be increasing, got {list(self.milestones)}")
        if self.curriculum_epochs and not self.curriculum_camera_sets:
            t.fail("curriculum.camera_sets", "the curriculum needs the camera sets of its first epochs")


def with_split(cfg: TrainConfig, split_seed=None, split_trees=None, val_fraction=None) -> TrainConfig:
    """``cfg`` with ``--split-seed``, ``--split-trees`` and ``--val-fraction`` (None: not given) in place of its
    [data] keys, checked like the file (one-line errors naming the option)."""
    from orchardgen.config import override
    from orchardgen.errors import InputError

    out = override(cfg, {"split_seed": ("--split-seed", split_seed), "split_trees": ("--split-trees", split_trees),
                         "val_fraction": ("--val-fraction", val_fraction)})
    if out.split_seed is None and out.split_trees is not None:
        raise InputError("--split-trees: only with --split-seed (or data.split_seed)")
    if out.val_fraction >= 1:
        raise InputError(f"--val-fraction: must be < 1 (some trees must train), got {out.val_fraction:g}")
    if out.split_seed is not None and split_seed is not None and (out.train_split, out.val_split) != ("train", "val"):
        raise InputError("--split-seed: re-drawn splits are train and val; the configuration names"
                         f" {out.train_split!r} and {out.val_split!r}")
    return out


def load(path) -> TrainConfig:
    t = Table.load(path)
    check_schema(t, SCHEMA)
    cfg = fill(TrainConfig, t)
    t.done()
    return cfg
