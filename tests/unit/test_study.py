"""orchardgen study run: a two-seed micro study on the tiny dataset, its tables checked against the per-run JSONs,
and a SIGKILLed study that reruns without redoing its verified steps.

Here: the tests of it that start no process and render nothing; the rest is in tests/e2e/test_study.py.
"""


import pytest

from orchardgen.errors import InputError
from tests.helpers import ROOT


def test_recipe_errors(tmp_path):
    from orchardgen.study import recipe as recipes

    p = tmp_path / "bad.toml"
    p.write_text('schema = "orchardgen.study/1"\n[datasets.SPUR]\npath = "x"\nrecipe = "y"\n')
    with pytest.raises(InputError, match=r"bad.toml: datasets.SPUR.path: give exactly one"):
        recipes.load(p)
    p.write_text('schema = "orchardgen.study/1"\nseeds = [0]\n[datasets.SPUR]\npath = "x"\n'
                 '[finetune]\nbox_modes = ["A"]\n')
    with pytest.raises(InputError, match=r"bad.toml: finetune.box_modes"):
        recipes.load(p)
    p.write_text('schema = "orchardgen.study/1"\n[datasets.SPUR]\npath = "x"\n[[models]]\nname = "m"\n')
    with pytest.raises(InputError, match=r"give exactly one of weights, predictor and import"):
        recipes.load(p)
    p.write_text('schema = "orchardgen.study/1"\n[datasets.SPUR]\npath = "x"\n[anchor]\ndatasets = ["SPUR", "TRUNK"]\n'
                 '[[models]]\nname = "m"\npredictor = "test-luma"\n')
    with pytest.raises(InputError, match=r"anchor.datasets: 'TRUNK' is not one of"):
        recipes.load(p)


def test_refine_sources(tmp_path):
    """The refiners' depth sources: raw maps, the calibrated set, or a fine-tuned model's maps (Tables 7–8)."""
    from orchardgen.study import recipe as recipes
    from orchardgen.study.steps import plan

    head = ('schema = "orchardgen.study/1"\nseeds = [0, 1]\n[datasets.SPUR]\npath = "x"\n'
            '[[models]]\nname = "m"\npredictor = "test-luma"\n[finetune]\nbox_modes = ["anchor"]\n'
            f'config = "{ROOT / "configs" / "train_default.toml"}"\n')
    p = tmp_path / "r.toml"
    for body, msg in (('[refine]\nsources = ["cooked"]\n', r"refine.sources: 'cooked': one of raw"),
                      ('[refine]\nsources = ["ft:union"]\n', r"'union' is not a fine-tuning variant of SPUR: \['anchor'\]"),
                      ('[finetune]\nenabled = false\n', None),
                      ('[refine]\nsources = ["raw", "raw"]\n', r"name each source once")):
        text = head + body if "[finetune]" not in body else head.replace('[finetune]\n', body)
        p.write_text(text)
        if msg is None:
            p.write_text(text + '[refine]\nsources = ["ft:anchor"]\n')
            msg = r"refine.sources: 'ft:anchor' needs \[finetune\] enabled"
        with pytest.raises(InputError, match=msg):
            recipes.load(p)
    # a composition's no-mask run (<name>_all) is a source where [finetune] no_mask trains it
    comp = '[[finetune.compositions]]\nname = "box_only"\ncamera_sets = ["box_cam"]\n'
    p.write_text(head + '[refine]\nsources = ["ft:box_only_all"]\n' + comp)
    with pytest.raises(InputError, match=r"'box_only_all' is not a fine-tuning variant of SPUR: \['anchor', 'box_only'\]"):
        recipes.load(p)
    p.write_text(head.replace('[finetune]\n', '[finetune]\nno_mask = ["SPUR"]\n')
                 + '[refine]\nsources = ["ft:box_only_all"]\n' + comp)
    run = [s for s in plan(recipes.load(p), tmp_path / "out") if s.kind == "refine"][0]
    assert run.deps == ["ft_predict:SPUR:composition_box_only_all:s0"]
    assert run.meta["input_set"] == "ft_composition_box_only_all_s0"
    p.write_text(head.replace('[finetune]\n', '[finetune]\nno_mask = ["TRUNK"]\n'))
    with pytest.raises(InputError, match=r"finetune.no_mask: 'TRUNK' is not one of the \[finetune\] datasets"):
        recipes.load(p)
    p.write_text(head + '[calibration]\nenabled = false\n[anchor]\nenabled = false\n[refine]\n'
                 'sources = ["calibrated"]\n')
    with pytest.raises(InputError, match=r"'calibrated' needs \[calibration\] enabled"):
        recipes.load(p)
    p.write_text(head.replace('[finetune]\n', '[finetune]\npredict = "none"\n')
                 + '[refine]\nsources = ["raw", "calibrated", "ft:anchor"]\n')
    steps = {s.id: s for s in plan(recipes.load(p), tmp_path / "out")}
    # the variant the refiners start from predicts every frame even where the others predict none
    pred = steps["ft_predict:SPUR:mode_anchor:s0"]
    assert pred.job.split is None and pred.job.run_dir == str(tmp_path / "out" / "finetune" / "SPUR" / "mode_anchor"
                                                               / "s0")
    for seed in (0, 1):
        raw, cal, ft = (steps[f"refine:SPUR:{c}_cnn_rgbd_p1_fusion:s{seed}"] for c in ("raw", "calibrated", "ft-anchor"))
        assert raw.deps == ["predict:SPUR:m"] and raw.meta["input_set"] == "m"
        assert cal.deps == [f"apply:SPUR:m:s{seed}"] and cal.meta["input_set"] == f"m_cal_s{seed}"
        assert ft.deps == [f"ft_predict:SPUR:mode_anchor:s{seed}"] and ft.meta["input_set"] == f"ft_mode_anchor_s{seed}"
        assert ft.job.config.pred == f"ft_mode_anchor_s{seed}" and ft.job.split.split_seed == seed


def test_shipped_study_recipes_read():
    from orchardgen.study import recipe as recipes
    from orchardgen.study.steps import plan

    for name in ("small", "paper"):
        rec = recipes.load(ROOT / "studies" / f"{name}.toml")
        steps = plan(rec, "/tmp/orchardgen-study-plan")
        assert steps[-1].id == "tables" and len({s.id for s in steps}) == len(steps)


def test_paper_configs_read():
    from orchardgen.refine import config as refine_config
    from orchardgen.train import config as train_config

    t = train_config.load(ROOT / "configs" / "paper" / "train_da2_vitl.toml")
    assert (t.lr, t.head_lr_mult, t.weight_decay, t.poly_power, t.batch_size, t.epochs, t.patience, t.size,
            t.box_lambda, t.select) == (5e-6, 10.0, 0.01, 0.9, 2, 80, 10, 518, 0.2, "rmse")
    r = refine_config.load(ROOT / "configs" / "paper" / "refine.toml", "x")
    assert (r.lr, r.clip, r.epochs, r.patience, r.width, r.height) == (3e-5, 1.0, 80, 10, 512, 280)


def test_refiner_tables_name_the_dino_each_run_used(tmp_path):
    """NOT PRETRAINED follows the DINOv2 a run really used (its run_config.json), not the recipe's [refine] dino:
    a config file may name real weights, and a CNN or depth-only run uses none."""
    from orchardgen.study.learners import refiner_encoder

    from orchardgen.learn.run import RunConfig

    def run(name, **cfg):
        d = tmp_path / name
        d.mkdir()
        RunConfig("refine", cfg, "data").write(d / "run_config.json")
        return d

    assert refiner_encoder(run("a", model="cnn", inputs="rgbd", dino="tiny")) is None
    assert refiner_encoder(run("b", model="dino", inputs="depth", dino="tiny")) is None
    assert refiner_encoder(run("c", model="dino", inputs="rgbd", dino="/w/dinov2-large")) == "/w/dinov2-large"
    assert refiner_encoder(run("d", model="dino", inputs="rgb", dino="tiny")) == "tiny"
    with pytest.raises(InputError, match=r"run_config.json: config: model: missing"):
        refiner_encoder(run("e", modle="dino", inputs="rgb"))




def test_refine_grids(tmp_path):
    """[[refine.grids]]: the union of the tables' products, each configuration once, RGB only without a depth
    source; without grids, one product of [refine]'s axes; a grid's bad dataset or repeated name is refused."""
    from orchardgen.study import recipe as recipes

    head = ('schema = "orchardgen.study/1"\nseeds = [0]\n[datasets.TRUNK]\npath = "x"\n[datasets.SPUR]\npath = "y"\n'
            '[[models]]\nname = "m"\npredictor = "test-luma"\n[finetune]\nenabled = false\n'
            '[refine]\ndatasets = ["TRUNK", "SPUR"]\nmodels = ["cnn", "dino"]\ninputs = ["rgbd", "rgb"]\n'
            'sources = ["raw", "calibrated"]\n')
    p = tmp_path / "r.toml"
    p.write_text(head)
    names = [r.name for r in recipes.load(p).refine.runs("TRUNK")]
    # the product: rgbd per source, rgb once per encoder
    assert names == ["raw_cnn_rgbd_p1_fusion", "calibrated_cnn_rgbd_p1_fusion", "cnn_rgb_p1_fusion",
                     "raw_dino_rgbd_p1_fusion", "calibrated_dino_rgbd_p1_fusion", "dino_rgb_p1_fusion"]
    grids = ('[[refine.grids]]\nname = "a"\nmodels = ["cnn"]\ninputs = ["rgbd"]\nfusion = [true, false]\n'
             '[[refine.grids]]\nname = "b"\ndatasets = ["SPUR"]\nmodels = ["cnn"]\ninputs = ["rgbd"]\n'
             'sources = ["raw"]\npairs = [1, 2]\n')
    p.write_text(head + grids)
    rf = recipes.load(p).refine
    assert [r.name for r in rf.runs("TRUNK")] == ["raw_cnn_rgbd_p1_fusion", "calibrated_cnn_rgbd_p1_fusion",
                                                  "raw_cnn_rgbd_p1_nofusion", "calibrated_cnn_rgbd_p1_nofusion"]
    assert [r.name for r in rf.runs("SPUR")][-1] == "raw_cnn_rgbd_p2_fusion" and len(rf.runs("SPUR")) == 5
    for body, msg in ((grids.replace('"b"', '"a"'), r"refine.grids: names repeat: \['a', 'a'\]"),
                      (grids.replace('["SPUR"]', '["SIDE"]'), r"refine.grids.b.datasets: 'SIDE' is not one of"),
                      (grids.replace('sources = ["raw"]', 'sources = ["raw", "ft:x"]'),
                       r"refine.sources: 'ft:x' needs \[finetune\] enabled"),
                      (grids.replace('pairs = [1, 2]', 'pairs = [5]'), r"refine.grids.*pairs")):
        p.write_text(head + body)
        with pytest.raises(InputError, match=msg):
            recipes.load(p)
