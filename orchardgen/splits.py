"""The train/validation tree split a stage reads with: the dataset's own, or re-drawn at read time."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(frozen=True)
class SplitDraw:
    """The trees re-drawn at read time (``--split-seed``, ``--split-trees``, ``--val-fraction``;
    :func:`orchardgen.dataset.select.resolve_splits`); all None: the dataset's own split."""

    split_seed: int | None = None
    split_trees: int | None = None
    val_fraction: float | None = None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
