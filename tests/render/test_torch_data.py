"""`orchardgen.train.torch_data.FrameDataset`: tensors equal to the reader's frames, through a DataLoader with
several workers, with a transform; no warning about read-only arrays."""

import warnings

import numpy as np
import pytest

pytestmark = pytest.mark.blender  # the shared tiny dataset

torch = pytest.importorskip("torch")


def _flip(sample):
    sample["image"] = sample["image"].flip(-1)
    sample["depth"] = sample["depth"].flip(-1)
    return sample


def test_dataloader_with_workers_and_a_transform(ref):
    from torch.utils.data import DataLoader

    from orchardgen import dataset
    from orchardgen.train.torch_data import FrameDataset

    want = {f["frame_id"]: f for f in dataset.open(ref).where(split="validation")}
    ds = FrameDataset(ref, split="validation", transform=_flip)
    assert len(ds) == 4
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch warns on non-writable arrays
        batches = list(DataLoader(ds, batch_size=2, shuffle=False, num_workers=2))
    assert len(batches) == 2
    seen = set()
    for b in batches:
        assert b["image"].shape == (2, 3, 120, 160) and b["image"].dtype == torch.float32
        assert b["depth"].dtype == torch.float32 and b["K"].shape == (2, 3, 3) and b["cam2world"].shape == (2, 4, 4)
        for j, fid in enumerate(b["frame_id"]):
            f = want[fid]
            rgb = (b["image"][j].flip(-1).permute(1, 2, 0) * 255).round().to(torch.uint8).numpy()
            assert np.array_equal(rgb, f["rgb"])
            assert np.array_equal(b["depth"][j].flip(-1).numpy(), f["depth"])
            assert np.array_equal(b["labels"][j].numpy(), f["labels"]) and b["labels"].dtype == torch.int64
            assert np.array_equal(b["K"][j].numpy(), f["K"]) and np.array_equal(b["cam2world"][j].numpy(), f["cam2world"])
            assert np.array_equal(b["part_ids"][j].numpy(), f["part_ids"])
            seen.add(fid)
    assert seen == set(want)
    left = FrameDataset(ref, camera_set="box_stereo", view="l")
    assert len(left) == 3 and {left[i]["view"] for i in range(3)} == {"l"}
