"""The optimiser, the learning-rate schedule and the run length of a training configuration.

* :func:`make_optimizer`: ``[optim] optimizer`` — AdamW with ``weight_decay`` (decoupled; DA2's recipe) or
  Adam (paper 002, DepthFisheye: "the Adam optimizer with a learning rate of 1e-5"; ``weight_decay`` then
  enters the gradient as an L2 term, 0 in the paper's configuration). The parameter groups carry their
  learning rates (:func:`orchardgen.train.loop.param_groups`).
* :func:`lr_factor`: the factor on every group's learning rate at a step — ``poly``:
  (1 − step/total)^poly_power; ``multistep``: gamma^k after the k-th milestone (paper 002: "a multistep
  learning rate schedule"; it gives no milestones, so they are fractions of the run, default 0.6 and 0.8
  with gamma 0.1, the usual choice, and follow the run's length).
* :func:`epoch_steps`: the optimizer steps of each epoch — ``[train] iterations = 0``: ``epochs`` epochs,
  each capped by ``max_steps_per_epoch``; ``iterations = N`` (paper 002: "trained for 50,000 iterations"):
  epochs repeat the data until N steps, the last one cut short.

Plain Python apart from :func:`make_optimizer` (torch is imported there).
"""

from __future__ import annotations

from collections.abc import Callable

from orchardgen.errors import InputError


def make_optimizer(groups, cfg):
    import torch

    if cfg.optimizer == "adam":
        return torch.optim.Adam(groups, weight_decay=cfg.weight_decay)
    return torch.optim.AdamW(groups, weight_decay=cfg.weight_decay)


def lr_factor(cfg, step: int, total: int) -> float:
    """The learning-rate factor at optimizer step ``step`` of ``total``."""
    if cfg.schedule == "multistep":
        k = sum(1 for m in cfg.milestones if step >= round(m * total))
        return float(cfg.gamma) ** k
    return max(0.0, 1.0 - step / max(total, 1)) ** cfg.poly_power


def epoch_steps(cfg, batches_of_epoch: Callable[[int], int]) -> list[int]:
    """Optimizer steps per epoch; ``batches_of_epoch(e)`` is how many batches epoch ``e``'s data gives. The
    data of every epoch after the curriculum is the same, so with ``iterations`` it is counted once."""
    cap = cfg.max_steps_per_epoch

    def steps(e: int) -> int:
        n = batches_of_epoch(e)
        return min(n, cap) if cap else n

    if not cfg.iterations:
        return [steps(e) for e in range(cfg.epochs)]
    out, total = [], 0
    after = None
    while total < cfg.iterations:
        e = len(out)
        if e < cfg.curriculum_epochs:
            n = steps(e)
        else:
            after = steps(e) if after is None else after
            n = after
        if n <= 0:
            raise InputError(f"[train] iterations: epoch {e} has no batches, so {cfg.iterations} steps cannot be reached")
        n = min(n, cfg.iterations - total)
        out.append(n)
        total += n
    return out
