"""Tiling --batch auto: the faster of batch 1 and the candidate on the first tiles, the same output."""

import numpy as np
import pytest

from orchardgen.depth import predictor as predictors
from orchardgen.depth import tiling
from orchardgen.errors import InputError


def _image(h=120, w=160):
    rng = np.random.default_rng(1)
    return (rng.random((h, w, 3)) * 255).astype(np.uint8)


class _Clocked(predictors.LumaPredictor):
    """A predictor whose calls cost ``per_call + per_tile * n`` seconds of a fake clock."""

    def __init__(self, per_call, per_tile):
        super().__init__()
        self.now, self.per_call, self.per_tile, self.sizes = 0.0, per_call, per_tile, []

    def clock(self):
        return self.now

    def predict(self, images):
        self.now += self.per_call + self.per_tile * len(images)
        self.sizes.append(len(images))
        return super().predict(images)


@pytest.mark.parametrize("per_call, per_tile, want", [(1.0, 0.1, tiling.AUTO_CANDIDATE),  # call overhead: batch
                                                      (0.0, 0.1, 1),  # a tie keeps batch 1
                                                      (0.0, 0.0, 1)])
def test_auto_keeps_the_faster_and_the_output(per_call, per_tile, want):
    img = _image()
    ref = tiling.tiled_predict(img, predictors.LumaPredictor(), tiling.TileOptions(batch=1))["final"]
    p = _Clocked(per_call, per_tile)
    p._tiling_auto_batch = tiling.AutoBatch(clock=p.clock)
    out = tiling.tiled_predict(img, p, tiling.TileOptions(batch="auto"))["final"]
    np.testing.assert_array_equal(out, ref)
    assert tiling.chosen_batch(p, "auto") == want
    c = tiling.AUTO_CANDIDATE
    # base pass, then c tiles one by one, c at once, the rest at the choice; nothing predicted twice
    assert p.sizes[:c + 2] == [1] * (c + 1) + [c]
    assert sum(p.sizes) == 1 + sum(len(tiling.layout(120, 160, g, 0.5)[0]) for g in (4, 8))
    assert set(p.sizes[c + 2:]) <= {want, (49 - 2 * c) % want or want, 225 % want or want}


def test_auto_with_too_few_tiles_is_batch_1_and_the_choice_is_kept():
    p = predictors.LumaPredictor()
    ab = tiling.AutoBatch(candidate=8)
    crops = np.stack([_image(16, 16)] * 5)
    assert ab.predict(p, crops).shape == (5, 16, 16) and ab.batch is None and p.calls == 5
    ab.batch = 4
    ab.predict(p, np.stack([_image(16, 16)] * 9))
    assert p.calls == 5 + 3


@pytest.mark.parametrize("bad", [0, -1, "8", 2.5, True])
def test_batch_option_checked(bad):
    with pytest.raises(InputError, match="--batch"):
        tiling.TileOptions(batch=bad).check()


def test_cli_batch_values():
    import click

    from orchardgen.commands.infer import BatchSize

    t = BatchSize()
    assert t.convert("auto", None, None) == "auto" and t.convert("4", None, None) == 4
    for bad in ("0", "x", "-3"):
        with pytest.raises(click.BadParameter):
            t.convert(bad, None, None)
