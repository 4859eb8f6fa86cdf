"""Training losses: masked SiLog and the paper's box modes.

``silog(pred, gt, mask, lam)`` = √(mean d² − λ·(mean d)²), d = ln gt − ln pred, pooled over the masked
pixels of the batch (optionally weighted). With T the target mask and B the box mask *of the frames
that really contain the box* (other frames contribute no box pixels):

* ``none``     SiLog(T)
* ``union``    SiLog(T ∪ B)
* ``weighted`` SiLog(T ∪ wB), box pixels weighted w = |T| / |B| so the box weighs as much as the trunk
* ``balanced`` 0.5·SiLog(T) + 0.5·SiLog(B)
* ``anchor``   SiLog(T) + λ·L1(B), L1 the mean absolute metre error on box pixels (λ = 0.2)
"""

from __future__ import annotations

import torch

BOX_MODES = ("none", "union", "weighted", "balanced", "anchor")
EPS = 1e-6


def silog(pred, gt, mask, lam: float = 0.5, weight=None):
    m = mask.bool()
    if not m.any():
        return pred.sum() * 0.0
    d = torch.log(gt[m].clamp_min(EPS)) - torch.log(pred[m].clamp_min(EPS))
    if weight is None:
        md, md2 = d.mean(), (d * d).mean()
    else:
        w = weight[m]
        md, md2 = (w * d).sum() / w.sum(), (w * d * d).sum() / w.sum()
    return torch.sqrt((md2 - lam * md * md).clamp_min(1e-12))


def box_loss(pred, gt, target, box, box_present, mode: str = "none", lam: float = 0.5, box_lambda: float = 0.2):
    """The loss for a batch: pred, gt (N, H, W); target, box (N, H, W) bool; box_present (N,) bool."""
    if mode not in BOX_MODES:
        raise ValueError(f"box mode must be one of {BOX_MODES}, got {mode!r}")
    b = box.bool() & box_present.view(-1, 1, 1).bool()
    t = target.bool()
    if mode == "none" or not b.any():
        return silog(pred, gt, t, lam)
    if mode == "union":
        return silog(pred, gt, t | b, lam)
    if mode == "weighted":
        nt, nb = t.sum().clamp_min(1), b.sum().clamp_min(1)
        w = torch.where(b & ~t, nt / nb, torch.ones_like(pred))
        return silog(pred, gt, t | b, lam, weight=w)
    if mode == "balanced":
        return 0.5 * silog(pred, gt, t, lam) + 0.5 * silog(pred, gt, b, lam)
    return silog(pred, gt, t, lam) + box_lambda * (pred[b] - gt[b]).abs().mean()
