"""`dataset export` in each format, read back by the library its users use (HF datasets, webdataset, pycocotools,
OpenCV, PIL, imageio), values compared with the reader's frames; staging and one-line refusals.

Here: the tests of it that start no process and render nothing; the rest is in tests/render/test_export_formats.py.
"""


import numpy as np
import pytest


pytestmark = pytest.mark.blender  # the shared tiny dataset is rendered once per session


def test_large_ids_go_to_int32_tiff_and_far_depth_is_refused_as_png16(tmp_path):
    import cv2
    from PIL import Image

    from orchardgen.dataset import export_files
    from orchardgen.errors import InputError

    ids_ = np.arange(12, dtype=np.int32).reshape(3, 4) * 10000  # up to 110,000: beyond 16 bits
    suffix, data = export_files.id_file(ids_)
    assert suffix == ".tiff"
    (tmp_path / "ids.tiff").write_bytes(data)
    for read in (lambda p: cv2.imread(str(p), cv2.IMREAD_UNCHANGED), lambda p: np.array(Image.open(p))):
        got = read(tmp_path / "ids.tiff")
        assert got.dtype == np.int32 and np.array_equal(got, ids_)
    assert export_files.id_file(ids_ // 10)[0] == ".png"
    with pytest.raises(InputError, match="beyond 65.535 m"):
        export_files.depth_file(np.full((2, 2), 70.0, np.float32), "png16", "f")
