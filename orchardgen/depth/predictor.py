"""The depth-predictor protocol (core, no torch) and the predictors that need no weights.

A predictor has a ``kind`` (``metric``, ``relative`` or ``disparity``) and ``predict(images)`` taking a
batch of RGB images ``(N, H, W, 3)`` uint8 of one size and returning depth-like maps ``(N, H, W)``
float32 at the input size (a model that works at its own resolution resizes back itself). ``calls``
counts forward passes.

:func:`load` resolves a name or a path: the built-in test predictors below, or a predictor of a
registered family. Families that need torch register themselves from their own stage (the core never
imports ``orchardgen.train``): :func:`register` takes a test of the name and the dotted path of a loader,
imported only when a name matches. The command layer registers Depth Anything V2 (``da2-tiny``, a
Hugging Face model directory, an official ``.pth`` checkpoint, or a training run) through
``orchardgen.train.predictors.register``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from orchardgen.errors import InputError


class Predictor(Protocol):
    kind: str
    name: str
    calls: int

    def predict(self, images: np.ndarray) -> np.ndarray: ...


def _features(images: np.ndarray) -> np.ndarray:
    """A smooth, known function of the image: 0.5 + 2·luma (float64)."""
    x = images.astype(np.float64) / 255.0
    return 0.5 + 2.0 * (0.299 * x[..., 0] + 0.587 * x[..., 1] + 0.114 * x[..., 2])


class LumaPredictor:
    """Test predictor, ``metric``: depth = 0.5 + 2·luma of each pixel (a local function of the image)."""

    kind = "metric"
    name = "test-luma"

    def __init__(self):
        self.calls = 0

    def predict(self, images: np.ndarray) -> np.ndarray:
        self.calls += 1
        return _features(images).astype(np.float32)


class RelativeLumaPredictor(LumaPredictor):
    """Test predictor, ``relative``: the luma function standardised per image (zero mean, unit std), as a
    relative-depth network's arbitrary affine per call; tiling must undo it by matching to the base map."""

    kind = "relative"
    name = "test-relative"

    def predict(self, images: np.ndarray) -> np.ndarray:
        self.calls += 1
        f = _features(images)
        mu = f.mean(axis=(1, 2), keepdims=True)
        sd = f.std(axis=(1, 2), keepdims=True) + 1e-12
        return ((f - mu) / sd).astype(np.float32)


class VignettePredictor(LumaPredictor):
    """Test predictor, ``relative``: luma plus a bowl centred on each input image, a distortion that is
    not affine, so tiles disagree with the base map and only the blending can hide their borders."""

    kind = "relative"
    name = "test-vignette"

    def predict(self, images: np.ndarray) -> np.ndarray:
        self.calls += 1
        n, h, w = images.shape[:3]
        y, x = np.mgrid[0:h, 0:w]
        bowl = 0.2 * (((x - (w - 1) / 2) / max(w, 1)) ** 2 + ((y - (h - 1) / 2) / max(h, 1)) ** 2)
        return (_features(images) + bowl[None]).astype(np.float32)


BUILTIN = {"test-luma": LumaPredictor, "test-relative": RelativeLumaPredictor, "test-vignette": VignettePredictor}


@dataclass(frozen=True)
class Family:
    """A registered predictor family: ``matches(name)`` says whether it loads ``name``; ``loader`` is
    ``"module:function"``, called as ``function(name, device=device)`` after importing the module."""

    label: str
    matches: Callable[[str], bool]
    loader: str


FAMILIES: list[Family] = []


def register(label: str, matches: Callable[[str], bool], loader: str) -> None:
    """Add a predictor family (idempotent by label)."""
    if not any(f.label == label for f in FAMILIES):
        FAMILIES.append(Family(label, matches, loader))


def load(name_or_path: str, device: str = "cpu", **options) -> Predictor:
    """A predictor by built-in name or through the first registered family that matches; ``options`` go to the
    family's loader (e.g. a DA2 ``.pth``'s ``checkpoint_kind`` and ``max_depth``)."""
    if name_or_path in BUILTIN:
        return BUILTIN[name_or_path]()
    for fam in FAMILIES:
        if fam.matches(name_or_path):
            module, func = fam.loader.split(":")
            return getattr(importlib.import_module(module), func)(name_or_path, device=device, **options)
    raise InputError(f"--predictor: {name_or_path!r} is neither a built-in predictor"
                     f" ({', '.join([*BUILTIN, *(f.label for f in FAMILIES)])}) nor an existing path")


def predict_batched(predictor: Predictor, images: np.ndarray, batch: int) -> np.ndarray:
    """Run ``images`` (N, H, W, 3) through the predictor ``batch`` at a time."""
    out = [predictor.predict(images[i:i + batch]) for i in range(0, len(images), max(1, batch))]
    return np.concatenate(out) if out else np.zeros((0,) + images.shape[1:3], np.float32)
