"""Prediction files in each import format for the importer tests."""

import numpy as np


def _write(path, a, kind):
    import cv2
    import OpenEXR
    import tifffile

    if kind == "npy":
        np.save(path, a)
    elif kind == "npz":
        np.savez_compressed(path, depth=a, conf=np.ones_like(a))
    elif kind == "tiff":
        tifffile.imwrite(path, a)
    elif kind == "png":
        cv2.imwrite(str(path), np.rint(a * 1000).astype(np.uint16))
    elif kind == "exr":
        with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"Z": a}) as f:
            f.write(str(path))
