"""Self-supervised depth configuration (``orchardgen.selfsup/1`` TOML, flat); see ``configs/selfsup_default.toml``.

The defaults, bounds and choices of every setting live on :class:`SelfsupConfig`'s fields; ``selfsup train``
reads the file (``--config``) and its options override it. A run's ``run_config.json`` holds this dataclass as a
dict. No torch here (the CLI imports it).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from orchardgen.config import Table, check_schema, fill, opt
from orchardgen.errors import InputError
from orchardgen.vocab import TARGETS

SCHEMA = "orchardgen.selfsup/1"
POSES = ("predicted", "gt")
SCORE_MASKS = (*TARGETS, "all")
SELECT = ("headline", "photometric")
DEPTH_NETS = ("small", "mogadepth")
POSE_NETS = ("small", "resnet18")


@dataclass(frozen=True)
class SelfsupConfig:
    # the model: the small networks (default) or paper 003's published ones (configs/selfsup_mogadepth.toml)
    depth_net: str = opt("small", choices=DEPTH_NETS,
                         doc="small (base, cmoga, blocks) | mogadepth (paper 003 at 3.4 M: moga_* keys)")
    pose_net: str = opt("small", choices=POSE_NETS, doc="small (pose_base) | resnet18 (paper 003: ResNet-18 on the pair)")
    moga_widths: tuple[int, int, int, int] = opt((48, 48, 88, 136), lo=3, hi=1024,
                                                 doc="mogadepth: channels at 1/2, 1/4, 1/8, 1/16")
    moga_n: int = opt(2, lo=0, hi=16, doc="mogadepth: n of the dilation schedule 3 x [(1,2,3) x n + (1,2,5)]")
    mambasync_stages: tuple[int, ...] = opt((3, 4), lo=2, hi=4, doc="mogadepth: stages (2-4) ending in MambaSync")
    state_dim: int = opt(64, lo=1, hi=1024, doc="mogadepth: HSMSSD hidden states N")
    drop_path: float = opt(0.2, lo=0, hi=0.9, doc="mogadepth: largest drop-path rate (rising per block)")
    base: int = opt(12, lo=3, hi=256, doc="channels of the depth encoder's first stage (stages: 1, 2, 3, 4 × base)")
    cmoga: bool = opt(True, doc="CMOGA blocks in encoder stages 3 and 4 (false: plain residual blocks)")
    blocks: int = opt(1, lo=1, hi=16, doc="blocks per stage 3 and 4")
    pose_base: int = opt(16, lo=4, hi=256, doc="channels of the pose network's first layer")
    min_depth: float = opt(0.1, lo=0, lo_open=True, doc="metres: sigmoid inverse depth spans [1/max, 1/min]")
    max_depth: float = opt(20.0, lo=0, lo_open=True)
    init_depth: float = opt(2.0, lo=0, lo_open=True, doc="metres: what the untrained depth network predicts")
    # the data
    width: int = opt(192, lo=16, hi=4096, doc="working size: multiples of 16")
    height: int = opt(112, lo=16, hi=4096)
    camera_sets: tuple[str, ...] = opt((), doc="camera sets that form sequences (empty: every set)")
    offsets: tuple[int, ...] = opt((-1, 1), min_len=1, lo=-16, hi=16, doc="source frames, relative to the target")
    train_split: str = opt("train")
    val_split: str = opt("val")
    # the objective
    poses: str = opt("predicted", choices=POSES, doc="predicted (the pose network) | gt (rendered poses: metric)")
    ssim_weight: float = opt(0.85, lo=0, hi=1, doc="photometric error: w·(1 − SSIM)/2 + (1 − w)·L1")
    smoothness: float = opt(0.1, lo=0, doc="λ of the edge-aware smoothness (the paper's 0.1)")
    automask: bool = opt(True, doc="drop pixels that a source frame matches better unwarped")
    # augmentation (each applied with probability 0.5, to the network inputs only)
    flip: bool = opt(True, doc="horizontal flip of a whole sample (K and poses mirrored)")
    brightness: float = opt(0.2, lo=0, hi=1)
    contrast: float = opt(0.2, lo=0, hi=1)
    saturation: float = opt(0.2, lo=0, hi=1)
    hue: float = opt(0.1, lo=0, hi=0.5)
    # optimisation: AdamW, cosine schedule over the run
    lr: float = opt(5e-4, lo=0, lo_open=True)
    weight_decay: float = opt(1e-2, lo=0)
    batch: int = opt(4, lo=1, hi=1024)
    epochs: int = opt(20, lo=1, hi=100000)
    seed: int = opt(0, lo=0, hi=2**63 - 1)
    # validation: depth scored at the working size against nearest-resized ground truth
    score_mask: str = opt("tree", choices=SCORE_MASKS, doc="validation pixels (all: every pixel with ground truth)")
    depth_range: tuple[float, float] = opt((0.05, 20.0), lo=0, doc="metres: ground truth outside is not scored")
    select: str = opt("headline", choices=SELECT,
                      doc="best/ by: headline (median-scaled AbsRel, unscaled with gt poses) | photometric")
    patience: int = opt(5, lo=1, doc="early stopping: epochs without a better select value")
    checkpoint_every: int = opt(0, lo=0, doc="also save latest/ every N steps (0 = off)")

    def _problem(self) -> tuple[str, str] | None:
        if self.width % 16 or self.height % 16:
            return "width", f"width and height must be multiples of 16, got {self.width}x{self.height}"
        if self.min_depth >= self.max_depth:
            return "min_depth", f"must be < max_depth, got {self.min_depth} and {self.max_depth}"
        if not self.min_depth < self.init_depth < self.max_depth:
            return "init_depth", f"must lie between min_depth and max_depth, got {self.init_depth}"
        if self.depth_range[0] >= self.depth_range[1]:
            return "depth_range", f"must be [min, max] with min < max, got {list(self.depth_range)}"
        if len(set(self.mambasync_stages)) != len(self.mambasync_stages):
            return "mambasync_stages", f"must be distinct, got {list(self.mambasync_stages)}"
        if 0 in self.offsets or len(set(self.offsets)) != len(self.offsets):
            return "offsets", f"must be distinct and non-zero, got {list(self.offsets)}"
        return None

    def config_check(self, t: Table) -> None:
        problem = self._problem()
        if problem:
            key = problem[0]
            if key == "width" and t.has("height") and not t.has("width"):
                key = "height"
            t.fail(key, problem[1])

    def check(self) -> None:
        """The checks of a configuration made in code or changed by options."""
        problem = self._problem()
        if problem:
            raise InputError(f"{problem[0]}: {problem[1]}")

    def to_dict(self) -> dict:
        return asdict(self)


def check_dataset(cfg: SelfsupConfig, ds, where: str, splits=None) -> None:
    """Refuse, before anything runs, a dataset this configuration cannot learn from or predict: a split it
    names that the dataset lacks (``splits``: those read, default the config's train and validation splits),
    and any frame of those shards that is not planar pinhole (:func:`orchardgen.dataset.select.require_learnable`)."""
    from orchardgen.dataset.select import require_learnable
    from orchardgen.selfsup.data import entries

    named = (("train_split", cfg.train_split), ("val_split", cfg.val_split)) if splits is None else \
        tuple(("--split", s) for s in splits)
    for key, split in named:
        if split not in ds.splits:
            raise InputError(f"{where}: {key}: the dataset has no split {split!r} (it has: {', '.join(sorted(ds.splits))})")
    for _, split in named:
        require_learnable(ds, entries(ds, split, cfg.camera_sets), where)


def load(path) -> SelfsupConfig:
    """A configuration file (every key optional)."""
    t = Table.load(path)
    check_schema(t, SCHEMA)
    cfg = fill(SelfsupConfig, t)
    t.done()
    return cfg


def from_run(doc: dict, where: str) -> SelfsupConfig:
    """The configuration recorded in a run's ``run_config.json``."""
    names = {f.name for f in fields(SelfsupConfig)}
    if not isinstance(doc, dict):
        raise InputError(f"{where}: not a selfsup configuration")
    if set(doc) - names:
        raise InputError(f"{where}: not a selfsup configuration (keys {sorted(set(doc) - names)})")
    try:
        doc = {k: tuple(v) if isinstance(v, list) else v for k, v in doc.items()}
        return SelfsupConfig(**doc)
    except TypeError as exc:
        raise InputError(f"{where}: not a selfsup configuration ({exc})") from None
