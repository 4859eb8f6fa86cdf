"""The frames a stage reads with: the dataset's own tree split, or trees re-drawn at read time, and a selection
of the frames (camera sets, bark materials, rig views)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(frozen=True)
class SplitDraw:
    """The trees re-drawn at read time (``--split-seed``, ``--split-trees``, ``--val-fraction``;
    :func:`orchardgen.dataset.select.resolve_splits`); all None: the dataset's own split. ``camera_sets``
    (with position ranges: ``cam[0:4]``), ``materials`` and ``views`` (rig members: ``l``, ``r``, ``c``) keep
    only the frames they name (None: all; :func:`orchardgen.dataset.select.split_entries`)."""

    split_seed: int | None = None
    split_trees: int | None = None
    val_fraction: float | None = None
    camera_sets: tuple[str, ...] | None = None
    materials: tuple[str, ...] | None = None
    views: tuple[str, ...] | None = None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def selection(self) -> str:
        """The selection as a short line: ``bark_brown_02 · box_cam · views l,r``; ``all frames`` without one."""
        return describe(self.materials, self.camera_sets, self.views)


def describe(materials=None, camera_sets=None, views=None) -> str:
    """A frame selection as a short line (``bark_brown_02 · box_cam, box_ref · views l,r``); ``all frames``."""
    parts = [", ".join(materials or []), ", ".join(camera_sets or []),
             f"views {','.join(views)}" if views else ""]
    return " · ".join(p for p in parts if p) or "all frames"
