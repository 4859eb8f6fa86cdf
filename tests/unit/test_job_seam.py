"""The render-job seam: typed job records with an exact JSON round trip, geometry dispatched on the object
type, each tree meshed once per scene build, one process protocol, one fisheye conversion per camera set.
None of these need Blender: the worker's geometry is numpy only."""

import json
from pathlib import Path

import numpy as np
import pytest

from orchardgen.errors import InputError
from orchardgen.vocab import LABELS
from orchardgen.scene import job as jobs
from orchardgen.scene import protocol
from orchardgen.scene import recipe as recipes
from orchardgen.scene.objects import (OBJECT_TYPES, BoxObject, CylindersObject, PlaneObject, RenderJob, SceneObject,
                                      SphereObject, TreeObject)
from orchardgen.trees import mesh as meshing
from orchardgen.trees import model
from tests.helpers import DATA, ROOT, TINY

DEFAULT = ROOT / "blender_scenes" / "default.toml"
FISHEYE = ROOT / "blender_scenes" / "fisheye.toml"


def _jobs(recipe_path, tree_path=TINY, **kw):
    rec = recipes.load(recipe_path)
    tree = model.load(tree_path)
    return [jobs.build(rec, tree, tree_path, cs, out_dir="/tmp/unused", seed=0, samples=4, threads=2, **kw)
            for cs in rec.camera_sets.values()]


@pytest.mark.parametrize("recipe_path", [DEFAULT, FISHEYE, DATA / "small_scene.toml"])
def test_json_round_trip_is_exact(recipe_path):
    for job in _jobs(recipe_path):
        assert isinstance(job, RenderJob)
        text = job.to_json()
        back = RenderJob.from_json(text)
        assert back == job
        assert back.to_json() == text
        d = json.loads(text)
        assert [o["type"] for o in d["objects"]] == [type(o).TYPE for o in job.objects]
        assert d["frames"][0]["meta"]["frame_id"] == job.frames[0].frame_id


def test_one_tree_object_per_tree():
    (job, *_) = _jobs(DATA / "small_scene.toml")
    trees = [o for o in job.objects if isinstance(o, TreeObject)]
    assert [t.name for t in trees] == ["tree", "neighbour_0"]
    main, neighbour = trees
    assert main.split_kinds and main.class_ids == tuple(LABELS[k] for k in main.kinds)
    assert not neighbour.split_kinds and set(neighbour.class_ids) == {LABELS["other_trees"]}


def test_bad_job_files_are_one_line_errors():
    (job, *_) = _jobs(DEFAULT)
    d = job.to_dict()
    d["objects"][0] = {**d["objects"][0], "type": "teapot"}
    with pytest.raises(InputError, match=r"job.json: objects\[0\]: .*type must be one of tree, plane.*'teapot'"):
        RenderJob.from_dict(d, where="job.json")
    with pytest.raises(InputError, match="job_version"):
        RenderJob.from_dict({**job.to_dict(), "job_version": 1})
    with pytest.raises(InputError, match="not JSON"):
        RenderJob.from_json("{", where="job.json")


def _one_of_each():
    return [
        TreeObject(name="tree", tree=str(TINY), kinds=("trunk", "branch", "spur"), class_ids=(1, 2, 3)),
        PlaneObject(name="ground", class_id=5, size=4.0, material="ground"),
        CylindersObject(name="posts", class_id=6, start=[[0, 0, 0], [1, 0, 0]], end=[[0, 0, 2], [1, 0, 2]],
                        radius=[0.03, 0.03], material="post"),
        SphereObject(name="ball", class_id=4, center=[0, 0, 1], radius=0.1, to_world=np.eye(4)),
        BoxObject(name="wall", class_id=5, size=[1, 2, 0.01]),
    ]


def test_dispatch_covers_every_object_type():
    from orchardgen.render import worker

    objects = _one_of_each()
    assert {type(o) for o in objects} == set(OBJECT_TYPES.values())
    assert set(OBJECT_TYPES.values()) <= set(worker.object_parts.registry)
    for o in objects:
        parts = worker.object_parts(o, 8)
        assert parts, o
        for name, class_id, V, F in parts:
            assert V.ndim == 2 and V.shape[1] == 3 and F.ndim == 2 and F.shape[1] == 3
            assert F.min() >= 0 and F.max() < len(V)
    parts = worker.scene_parts(objects, 8)
    assert [p.name for p in parts] == ["tree_trunk", "tree_branch", "tree_spur", "ground", "posts", "ball", "wall"]
    assert [p.class_id for p in parts] == [1, 2, 3, 5, 6, 4, 5]
    assert [p.smooth for p in parts] == [True, True, True, False, True, False, False]

    class Teapot(SceneObject):
        TYPE = "teapot"

    with pytest.raises(TypeError, match="'pot': no geometry for objects of type Teapot"):
        worker.object_parts(Teapot(name="pot"), 8)


def test_tree_is_meshed_once_per_scene_build(monkeypatch):
    from orchardgen.render import worker

    (job, *_) = _jobs(DATA / "small_scene.toml")  # the tiny tree and one tiny neighbour
    calls = {"load": 0, "tree_meshes": 0}
    load, tree_meshes = model.load, meshing.tree_meshes

    def counting_load(*a, **kw):
        calls["load"] += 1
        return load(*a, **kw)

    def counting_tree_meshes(*a, **kw):
        calls["tree_meshes"] += 1
        return tree_meshes(*a, **kw)

    monkeypatch.setattr(worker.model, "load", counting_load)
    monkeypatch.setattr(worker.meshing, "tree_meshes", counting_tree_meshes)
    parts = worker.scene_parts(job.objects, job.settings.segments)
    assert calls == {"load": 2, "tree_meshes": 2}  # the tree and its neighbour, once each
    by_name = {p.name: p for p in parts}
    tree = load(TINY)
    ref = tree_meshes(tree, job.settings.segments)
    t2w = np.asarray(job.objects[0].to_world)
    for kind, m in ref.items():  # one Blender object per kind, as before: same names, ids and vertices
        p = by_name[f"tree_{kind}"]
        assert p.class_id == LABELS[kind]
        assert np.array_equal(p.faces, m.faces)
        assert np.array_equal(p.vertices, m.vertices @ t2w[:3, :3].T + t2w[:3, 3])
    n = by_name["neighbour_0"]
    assert n.class_id == LABELS["other_trees"] and len(n.vertices) == sum(len(m.vertices) for m in ref.values())


def test_protocol_round_trips():
    line = protocol.format_progress(3, 12, "tiny.bark_brown.front.0002.c", 1.23456)
    assert line == "PROGRESS 3 12 tiny.bark_brown.front.0002.c 1.235"
    assert protocol.parse_progress(line + "\n") == protocol.Progress(3, 12, "tiny.bark_brown.front.0002.c", 1.235)
    timing = {"frame_id": "f", "render_s": 0.5, "exr_read_s": 0.01, "encode_s": 0.02, "frame_s": 0.6}
    assert protocol.parse_timing(protocol.format_timing(timing) + "\n") == timing
    scene = {"import_bpy_s": 1.0, "build_s": 0.25, "total_s": 3.5}
    assert protocol.parse_scene(protocol.format_scene(scene)) == scene
    for parse in (protocol.parse_progress, protocol.parse_timing, protocol.parse_scene):
        assert parse("Fra:1 Mem:12.3M | Rendering 1 / 16 samples\n") is None
    assert protocol.parse_timing(protocol.format_scene(scene)) is None
    err = protocol.format_input_error("--render-device optix: Cycles reports no OPTIX device here")
    assert protocol.parse_input_error(f"Blender quit\n{err}\n") == "--render-device optix: Cycles reports no OPTIX device here"
    assert protocol.parse_input_error("Traceback ...\n") is None
    found = {"CUDA": ["NVIDIA H100"], "CPU": ["AMD EPYC"]}
    assert protocol.parse_devices("Blender 5.0.1\n" + protocol.format_devices(found) + "\n") == found
    assert protocol.parse_argv(protocol.job_argv("/x/job.json")[3:]) == ("job", "/x/job.json")
    assert protocol.job_argv("/x/job.json")[1:3] == ["-m", protocol.WORKER_MODULE]
    assert protocol.parse_argv(protocol.list_devices_argv()[3:]) == ("list-devices", None)
    assert protocol.parse_argv([]) is None and protocol.parse_argv(["a", "b"]) is None


def test_worker_usage_and_bad_job_file(tmp_path, capsys):
    from orchardgen.render import worker

    assert worker.main([]) == 2
    assert protocol.USAGE in capsys.readouterr().err
    bad = tmp_path / "job.json"
    bad.write_text('{"job_version": 1}')
    assert worker.main([str(bad)]) == 2
    err = capsys.readouterr().err
    assert protocol.parse_input_error(err).startswith(f"{bad}: job_version")


def test_opencv_fisheye_is_converted_once_per_camera_set(monkeypatch):
    from orchardgen import fisheye

    calls = []
    real = fisheye.from_opencv

    def counting(*a, **kw):
        calls.append(a)
        return real(*a, **kw)

    monkeypatch.setattr(fisheye, "from_opencv", counting)
    rec = recipes.load(FISHEYE)
    tree = model.load(TINY)
    cs = rec.camera_sets["calibrated"]
    job = jobs.build(rec, tree, TINY, cs, out_dir="/tmp/unused", seed=0, samples=4, threads=2)
    assert len(calls) == 1 and len(job.frames) > 1
    lens, fit_px = real(*calls[0])
    assert all(f.fisheye == lens for f in job.frames)
    assert all(f.meta["opencv_fisheye_fit_worst_px"] == fit_px for f in job.frames)
    calls.clear()
    jobs.build(rec, tree, TINY, rec.camera_sets["equisolid"], out_dir="/tmp/unused", seed=0, samples=4, threads=2)
    assert calls == []


def test_job_files_stay_readable():
    (job, *_) = _jobs(DEFAULT)
    text = job.to_json()
    assert text.startswith('{\n "job_version": 2,') and '"type": "tree"' in text
    assert Path(job.out_dir).is_absolute()
