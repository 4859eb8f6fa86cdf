"""Training configuration (``orchardgen.train/1`` TOML); see ``configs/train_default.toml``."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from orchardgen.config import Table

SCHEMA = "orchardgen.train/1"


@dataclass
class TrainConfig:
    init: str = "tiny"
    max_depth: int = 20
    head: str = "dpt"
    lite_fpn_width: int = 64
    size: int = 266
    target: str = "trunk"
    depth_range: tuple = (0.05, 20.0)
    batch_size: int = 4
    workers: int = 0
    shuffle_buffer: int = 16
    train_split: str = "train"
    val_split: str = "val"
    camera_sets: list = field(default_factory=list)
    silog_lambda: float = 0.5
    box_mode: str = "none"
    box_lambda: float = 0.2
    lr: float = 1e-4
    head_lr_mult: float = 10.0
    weight_decay: float = 0.01
    poly_power: float = 0.9
    epochs: int = 3
    patience: int = 2
    seed: int = 0
    amp: bool = True
    max_steps_per_epoch: int = 0
    curriculum_epochs: int = 0
    curriculum_camera_sets: list = field(default_factory=list)
    lora: bool = False
    lora_rank: int = 4
    lora_alpha: int = 8

    def to_dict(self) -> dict:
        return asdict(self)


def load(path) -> TrainConfig:
    from orchardgen.train.losses import BOX_MODES

    t = Table.load(path)
    if t.str("schema") != SCHEMA:
        t.fail("schema", f"expected {SCHEMA!r}")
    d = TrainConfig()
    m, da, lo, op, tr, cu, la = (t.sub(k) for k in ("model", "data", "loss", "optim", "train", "curriculum", "lora"))
    size = da.int("size", d.size, lo=14, hi=4096)
    if size % 14:
        da.fail("size", f"must be a multiple of 14 (the DINOv2 patch), got {size}")
    cfg = TrainConfig(
        init=m.str("init", d.init), max_depth=m.int("max_depth", d.max_depth, lo=1, hi=1000),
        head=m.str("head", d.head, choices=("dpt", "lite_fpn")),
        lite_fpn_width=m.int("lite_fpn_width", d.lite_fpn_width, lo=8, hi=1024),
        size=size, target=da.str("target", d.target, choices=("trunk", "tree", "spur")),
        depth_range=tuple(da.floats("depth_range", list(d.depth_range), n=2, lo=0)),
        batch_size=da.int("batch_size", d.batch_size, lo=1), workers=da.int("workers", d.workers, lo=0, hi=64),
        shuffle_buffer=da.int("shuffle_buffer", d.shuffle_buffer, lo=0),
        train_split=da.str("train_split", d.train_split), val_split=da.str("val_split", d.val_split),
        camera_sets=da.strs("camera_sets", []),
        silog_lambda=lo.float("silog_lambda", d.silog_lambda, lo=0, hi=1),
        box_mode=lo.str("box_mode", d.box_mode, choices=BOX_MODES),
        box_lambda=lo.float("box_lambda", d.box_lambda, lo=0),
        lr=op.float("lr", d.lr, lo=0, lo_open=True), head_lr_mult=op.float("head_lr_mult", d.head_lr_mult, lo=0),
        weight_decay=op.float("weight_decay", d.weight_decay, lo=0), poly_power=op.float("poly_power", d.poly_power, lo=0),
        epochs=tr.int("epochs", d.epochs, lo=1), patience=tr.int("patience", d.patience, lo=1),
        seed=tr.int("seed", d.seed, lo=0), amp=tr.bool("amp", d.amp),
        max_steps_per_epoch=tr.int("max_steps_per_epoch", d.max_steps_per_epoch, lo=0),
        curriculum_epochs=cu.int("epochs", 0, lo=0), curriculum_camera_sets=cu.strs("camera_sets", []),
        lora=la.bool("enabled", False), lora_rank=la.int("rank", d.lora_rank, lo=1), lora_alpha=la.int("alpha", d.lora_alpha, lo=1),
    )
    if cfg.depth_range[0] >= cfg.depth_range[1]:
        da.fail("depth_range", f"must be [min, max] with min < max, got {list(cfg.depth_range)}")
    if cfg.curriculum_epochs and not cfg.curriculum_camera_sets:
        cu.fail("camera_sets", "the curriculum needs the camera sets of its first epochs")
    t.done()
    return cfg
