"""Refiner view groups on the paper's three-view rigs (views c, l, r sharing a group id) and the refusal of
depth that is not metres, without Blender: the shards' cheap columns are made from the planned cameras
(scene.shots.expand) of blender_scenes/paper.toml, as the planner records them in dataset.json."""

import numpy as np
import pytest

from orchardgen.errors import InputError
from orchardgen.refine.data import _orders, check_input_kind, shard_plan, shot_levels
from orchardgen.scene import recipe as recipes
from orchardgen.scene.shots import expand
from tests.helpers import ROOT

PAPER = ROOT / "blender_scenes" / "paper.toml"
FAMILIES = ("cam", "box_cam", "box_ref")


def _camera_info(views) -> dict:
    """A camera set's dataset.json record (per shot: its position and number of views), as the planner writes it."""
    shots: dict[int, list[int]] = {}
    for v in views:
        shots.setdefault(v.shot, [v.position, 0])[1] += 1
    return {"positions": [shots[k][0] for k in sorted(shots)], "views": [shots[k][1] for k in sorted(shots)]}


class _Shard:
    """One planned shard's cheap columns (what shard_plan reads) and a prediction set holding every frame."""

    def __init__(self, name: str, tree="t0"):
        cs = recipes.load(PAPER).camera_sets[name]
        self.views = expand(cs, 0)
        self.manifest = {"camera_sets": {name: _camera_info(self.views)}}
        self.entry = {"task_id": f"{tree}.bark_brown_02.{name}", "camera_set": name}
        self.rows_ = [{"frame_id": v.frame_id(tree), "shot": v.shot, "view": v.view, "group_id": v.group_id(tree),
                       "cam2world": v.cam2world, "depth_kind": "planar", "camera_model": "pinhole"} for v in self.views]
        self.by_id = {r["frame_id"]: (r, v) for r, v in zip(self.rows_, self.views)}
        self.kind = "metric"

    def rows(self, entry, columns):
        return [{k: r[k] for k in columns} for r in self.rows_]

    def frame_ids(self, task_id):
        return [r["frame_id"] for r in self.rows_]


def _heights(views) -> dict[int, float]:
    return {v.shot: round(float(v.cam2world[2, 3]), 9) for v in views}


@pytest.mark.parametrize("family", FAMILIES)
def test_paper_rigs_group_lr_pairs_with_same_height_neighbours(family):
    sh = _Shard(family)
    positions = sorted({v.position for v in sh.views})
    rigs = {v.group for v in sh.views}
    assert {v.view for v in sh.views} == {"c", "l", "r"} and len(sh.views) == 3 * len(rigs)  # three-view rigs
    for pairs in (1, 2, 3, 4):
        plan = shard_plan(sh, sh, sh.entry, pairs)
        # every l and r view of a rig is a target when its height has pairs - 1 other rigs; c never is
        want = 2 * len(rigs) if pairs <= len(positions) else 0
        assert len(plan) == want, (family, pairs)
        targets = [g[0] for g in plan]
        assert len(set(targets)) == len(targets)
        for group in plan:
            assert len(group) == 2 * pairs
            rows = [sh.by_id[f] for f in group]
            assert all(r["view"] in ("l", "r") for r, _ in rows)  # never the centre view
            t, partner = rows[0], rows[1]
            assert t[0]["group_id"] == partner[0]["group_id"] and {t[0]["view"], partner[0]["view"]} == {"l", "r"}
            level = round(float(t[1].cam2world[2, 3]), 3)
            seen = {t[1].position}
            for k in range(1, pairs):
                (a, va), (b, vb) = rows[2 * k], rows[2 * k + 1]
                assert a["group_id"] == b["group_id"] and (a["view"], b["view"]) == ("l", "r")  # a whole pair
                assert va.shot == vb.shot and round(float(va.cam2world[2, 3]), 3) == level  # same height
                assert va.position not in seen  # another position, each once
                seen.add(va.position)


def test_neighbours_are_drawn_by_inverse_distance_and_seeded():
    sh = _Shard("cam")
    a, b = shard_plan(sh, sh, sh.entry, 2), shard_plan(sh, sh, sh.entry, 2)
    assert a == b  # the same groups every time (the plan is fixed before any image is decoded)
    assert shard_plan(sh, sh, sh.entry, 2, seed=1) != a  # another draw seed, other neighbours
    # which position the one neighbour comes from, against the target's: nearer rigs far more often
    steps = [abs(sh.by_id[g[2]][1].position - sh.by_id[g[0]][1].position) for s in range(6)
             for g in shard_plan(sh, sh, sh.entry, 2, seed=s)]
    counts = np.bincount(steps, minlength=10)
    assert counts[0] == 0 and counts[1] > counts[3] > counts[9] >= 0 and counts[2:].sum() > 0  # drawn, not nearest


def test_levels_are_shot_ranks_within_positions():
    sh = _Shard("cam")
    levels = shot_levels(sh.manifest["camera_sets"]["cam"])
    heights = sorted(set(_heights(sh.views).values()))
    assert len(heights) == 6
    for v in sh.views:
        assert levels[v.shot] == heights.index(round(float(v.cam2world[2, 3]), 9))
    assert shot_levels(None) is None and shot_levels({"views": [3]}) is None


def test_two_view_rigs_and_datasets_without_positions():
    def view(fid, g, v, x, shot):
        m = np.eye(4)
        m[0, 3] = x
        return {"frame_id": fid, "group_id": g, "view": v, "cam2world": m, "shot": shot}

    views = [view("a.l", "a", "l", 0.0, 0), view("a.r", "a", "r", 0.24, 0),
             view("b.l", "b", "l", 1.0, 1), view("b.r", "b", "r", 1.24, 1)]
    assert _orders(views, 1) == [[0, 1], [1, 0], [2, 3], [3, 2]]
    assert _orders(views, 2) == [[0, 1, 2, 3], [1, 0, 2, 3], [2, 3, 0, 1], [3, 2, 0, 1]]  # no positions: one height
    assert _orders(views, 2, {0: 0, 1: 1}) == []  # two heights: no neighbour at the same height
    assert _orders(views, 3) == []
    # a group id over several shots (a sequence's) is no rig: never a group, as before
    seq = [view(f"s{i}.{v}", "s", v, float(i), i) for i in range(3) for v in ("l", "r")]
    assert _orders(seq, 1) == []


class _PS:
    def __init__(self, kind):
        self.name, self.kind = "rel", kind


@pytest.mark.parametrize("kind", ["relative", "disparity"])
def test_relative_and_disparity_sets_are_refused_without_a_calibration(kind):
    with pytest.raises(InputError) as exc:
        check_input_kind(_PS(kind), None)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg == (f"--pred: rel: holds {kind} depth, not metres; the refiners take metric depth: give --calib with a"
                   " calibration fit on it, or a calibrated set (orchardgen predictions calibrate)")
    check_input_kind(_PS(kind), {"alpha": 1.0, "beta": 0.0, "space": "inverse", "kind": kind})  # converted: taken
    with pytest.raises(InputError, match="--calib: fit on metric predictions, but --pred rel holds"):
        check_input_kind(_PS(kind), {"alpha": 1.0, "beta": 0.0, "space": "depth"})
    check_input_kind(_PS("metric"), None)
    check_input_kind(_PS("metric"), {"alpha": 1.0, "beta": 0.0, "space": "depth", "kind": "metric"})


