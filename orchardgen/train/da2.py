"""Depth Anything V2 through transformers' ``DepthAnythingForDepthEstimation``: building models and the
predictor adapter used by ``orchardgen predictions tile`` and ``orchardgen predictions infer``.

Model sources: ``da2-tiny`` (a small random configuration for tests and demos: *not pretrained*, and
reported as such), a local Hugging Face model directory (``config.json`` + safetensors, loaded with
``local_files_only=True``), a directory holding one (a training run's ``best/``), or an official ``.pth``
checkpoint (:mod:`orchardgen.train.official`: metric or relative by ``checkpoint_kind``; the official
position-embedding interpolation, kept by runs fine-tuned from one).

Predictor kinds: a metric head gives ``metric`` depth in metres; a relative DA2 model gives ``disparity``
(its output grows towards the camera, an affine-ambiguous inverse depth), so calibration's inverse space
fits what it says.

Preprocessing (:class:`DA2Predictor`) follows the official ``infer_image``: the short side to
``input_size`` keeping the aspect ratio, each side to the *nearest* multiple of 14 (never below
``input_size``: the official ``Resize(keep_aspect_ratio=True, ensure_multiple_of=14,
resize_method='lower_bound')``), bicubic (a = −0.75, pixel centres; OpenCV's INTER_CUBIC), ImageNet
normalisation, and the output resized back to the image with bilinear ``align_corners=True``.
"""

from __future__ import annotations

import contextlib
import contextvars
import json
from pathlib import Path

import numpy as np

from orchardgen.errors import InputError
from orchardgen.vocab import IMAGENET_MEAN, IMAGENET_STD


def tiny_config(max_depth: int = 20, hidden: int = 32, layers: int = 4, heads: int = 2):
    from transformers import DepthAnythingConfig, Dinov2Config

    bb = Dinov2Config(hidden_size=hidden, num_hidden_layers=layers, num_attention_heads=heads,
                      intermediate_size=hidden * 2, patch_size=14, image_size=518,
                      out_features=[f"stage{i}" for i in range(1, layers + 1)][-4:], reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=bb, neck_hidden_sizes=[hidden // 2, hidden, hidden * 2, hidden * 2],
                              fusion_hidden_size=hidden, head_hidden_size=max(8, hidden // 2),
                              reassemble_hidden_size=hidden, depth_estimation_type="metric", max_depth=int(max_depth))
    return cfg


def use_fused_attention(model):
    """Run the DINOv2 encoder with PyTorch's fused attention (about twice as fast as the eager path on the
    CPU, same results). transformers does not offer it for the whole DepthAnything model, so it is set on
    the backbone's config, which the attention layers read at run time."""
    backbone = getattr(model, "backbone", None)
    if backbone is not None and hasattr(backbone, "config"):
        backbone.config._attn_implementation = "sdpa"
    return model


def _hf_dir(path: Path) -> Path | None:
    """The model directory: the path itself, or a training run's best/ checkpoint."""
    for cand in (path / "best", path, path / "model"):
        if (cand / "config.json").is_file() and any((cand / f).is_file() for f in (
                "model.safetensors", "model.safetensors.index.json", "pytorch_model.bin")):
            return cand
    return None


_CHECKPOINT_KIND = contextvars.ContextVar("orchardgen_checkpoint_kind", default=None)


@contextlib.contextmanager
def checkpoint_kind(kind: str | None):
    """Within this block, official ``.pth`` checkpoints that :func:`build_model` loads without an explicit
    kind take ``kind`` (``orchardgen da2 train --checkpoint-kind``; the training loop calls build_model itself)."""
    token = _CHECKPOINT_KIND.set(kind)
    try:
        yield
    finally:
        _CHECKPOINT_KIND.reset(token)


def build_model(source: str, seed: int = 0, max_depth: float = 20, checkpoint_kind: str | None = None,
                for_training: bool = True):
    """(model, info). ``info['pretrained']`` is False for random initialisations. For an official ``.pth``:
    ``checkpoint_kind`` auto|metric|relative and ``for_training`` as in :func:`orchardgen.train.official.load_pth`
    (training takes the config's ``max_depth``)."""
    import torch
    from transformers import DepthAnythingForDepthEstimation

    if source in ("tiny", "da2-tiny"):
        torch.manual_seed(seed)
        m = use_fused_attention(DepthAnythingForDepthEstimation(tiny_config(max_depth)))
        return m, {"source": "tiny", "pretrained": False, "note": "random tiny configuration, not pretrained"}
    p = Path(source)
    if not p.exists():
        raise InputError(f"--weights: {source}: no such file or directory")
    if p.is_file() and p.suffix.lower() in (".pth", ".pt"):
        from orchardgen.train.official import load_pth

        m, info = load_pth(p, kind=checkpoint_kind or _CHECKPOINT_KIND.get(), max_depth=max_depth,
                           for_training=for_training)
        return use_fused_attention(m), info
    if checkpoint_kind not in (None, "auto"):
        raise InputError(f"--checkpoint-kind: only for official .pth checkpoints, not {source}")
    d = _hf_dir(p) if p.is_dir() else None
    if d is None:
        raise InputError(f"--weights: {source}: not a Hugging Face model directory or a training run"
                         " (no config.json with model weights)")
    info = {"source": str(d.resolve()), "pretrained": True}
    meta = d / "orchardgen.json"
    if meta.is_file():
        info.update(json.loads(meta.read_text()).get("model_info", {}))
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()
    from orchardgen.train import heads

    head = heads.for_info(info)
    try:
        m = head.load(d, info)
    except (OSError, ValueError, RuntimeError) as exc:
        raise InputError(f"--weights: {d}: cannot load the model: {str(exc).splitlines()[0]}") from None
    if info.get("pos_embed_interpolation") == "official":  # fine-tuned from an official checkpoint
        from orchardgen.train.official import use_official_interpolation

        use_official_interpolation(m)
    return use_fused_attention(m), info


def lower_bound_size(h: int, w: int, size: int, multiple: int = 14) -> tuple[int, int]:
    """The training loader's 'lower bound' resize: scale so the shorter side is at least ``size``, keep the
    aspect ratio, round each side up to a multiple of 14."""
    s = size / min(h, w)
    return (int(np.ceil(h * s / multiple) * multiple), int(np.ceil(w * s / multiple) * multiple))


def infer_size(h: int, w: int, size: int, multiple: int = 14) -> tuple[int, int]:
    """The official ``infer_image`` input size: scale so the shorter side is ``size``, keep the aspect
    ratio, round each side to the *nearest* multiple of 14, or up where that would fall below ``size``."""
    s = max(size / h, size / w)

    def side(x):
        y = int(np.round(x / multiple) * multiple)
        return y if y >= size else int(np.ceil(x / multiple) * multiple)

    return side(s * h), side(s * w)


class DA2Predictor:
    """The predictor protocol for a DA2 model: RGB uint8 batches in, depth at the input size out."""

    def __init__(self, model, info: dict, input_size: int = 518, device: str = "cpu"):
        import torch

        self.model = model.eval().to(device)
        self.info = info
        self.input_size = input_size
        self.device = device
        kind = getattr(model, "prediction_kind", None) or getattr(model.config, "depth_estimation_type", "metric")
        self.kind = "metric" if kind == "metric" else "disparity"  # relative DA2: larger is nearer
        # A camera-aware model (DepthFisheye adapters) needs each frame's lens: the caller reads these
        # columns too and hands each frame to use_frame() before predict().
        self.needs_camera = bool(getattr(model, "needs_camera", False))
        self.frame_columns = ("camera_model", "camera_params", "K") if self.needs_camera else ()
        self._frame = None
        self.name = f"da2:{info.get('source')}"
        self.calls = 0
        self._mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)

    def predict(self, images: np.ndarray) -> np.ndarray:
        import torch
        import torch.nn.functional as F

        self.calls += 1
        n, h, w = images.shape[:3]
        x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0
        x = (x - self._mean) / self._std  # per-channel affine: commutes with the (linear) resize
        x = F.interpolate(x, size=infer_size(h, w, self.input_size), mode="bicubic", align_corners=False)
        extra = {"camera": self._camera(h, w, x.shape[-2:], n)} if self.needs_camera else {}
        with torch.no_grad():
            d = self.model(pixel_values=x.to(self.device), **extra).predicted_depth
        d = F.interpolate(d[:, None].float(), size=(h, w), mode="bilinear", align_corners=True)[:, 0]
        return d.cpu().numpy().astype(np.float32)

    def use_frame(self, frame: dict) -> None:
        """The frame the next :meth:`predict` call sees (its lens, for a camera-aware model)."""
        self._frame = frame

    def _camera(self, h: int, w: int, size, n: int):
        import torch

        from orchardgen.train import fisheye_embed

        f = self._frame
        if f is None:
            raise InputError(f"{self.name}: a camera-aware model (DepthFisheye adapters) needs each frame's lens")
        fh, fw = (int(f["height"]), int(f["width"])) if "height" in f else f["rgb"].shape[:2]
        if (fh, fw) != (h, w):
            raise InputError(f"{self.name}: a camera-aware model predicts whole {fw}x{fh} frames, not {w}x{h}"
                             " pieces of them (no tiling)")
        emb = fisheye_embed.camera_embedding(fisheye_embed.frame_lens(f), h, w, tuple(size),
                                             order=self.model.sh_order, patch=int(self.model.config.patch_size))
        return torch.from_numpy(emb)[None].expand(n, -1, -1, -1).to(self.device)


def load_predictor(name_or_path: str, device: str = "cpu", input_size: int = 518, checkpoint_kind: str | None = None,
                   max_depth: float | None = None) -> DA2Predictor:
    """A predictor for inference: an official relative ``.pth`` gives the whole relative model
    (``disparity``); ``max_depth`` applies to a metric ``.pth`` (default 20 m)."""
    model, info = build_model(name_or_path, max_depth=20 if max_depth is None else max_depth,
                              checkpoint_kind=checkpoint_kind, for_training=False)
    return DA2Predictor(model, info, input_size=input_size, device=device)
