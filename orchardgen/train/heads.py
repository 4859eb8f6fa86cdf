"""The head registry of the DA2 model: building, saving, loading and describing a head go through one entry.

A head is a :class:`Head` that its own module registers (:func:`register`) when it is imported; :data:`MODULES`
names the module of each built-in head, so a new head is its own module plus one line there (or, for a head
defined elsewhere, its ``register`` call alone). The training configuration picks the head
(``[model] head``; ``adapter = "daa"`` picks the DepthFisheye entry whatever the head), a saved model's
``orchardgen.json`` names it (``model_info.head`` / ``adapter``), and both resolve here.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable
from pathlib import Path

from orchardgen.errors import InputError

MODULES = {"dpt": __name__, "lite_fpn": "orchardgen.train.litefpn", "bins": "orchardgen.train.bins",
           "daa": "orchardgen.train.daa"}
"""Registry name → the module that registers it (imported on first use)."""
CONFIG_NAMES = {"dpt": ("dpt",), "lite_fpn": ("lite_fpn",), "bins": ("bins",), "daa": ("scaleformer",)}
"""The ``[model] head`` values each built-in entry answers to (read without importing torch)."""


@dataclasses.dataclass(frozen=True)
class Head:
    """One head. ``make(cfg, weights)`` → (model, info) for training; ``save(model, directory)`` writes a plain
    (LoRA-merged) model with its config; ``load(directory, info)`` reads it back; ``info(model)`` is what
    ``orchardgen.json`` records so ``load`` rebuilds it; ``describe(model, cfg)`` a line for the log (or None);
    ``begin_epoch(model, cfg, epoch)`` a per-epoch switch (the bins head's two-stage schedule)."""

    name: str
    make: Callable
    save: Callable
    load: Callable
    info: Callable = lambda model: {}
    describe: Callable = lambda model, cfg: None
    begin_epoch: Callable = lambda model, cfg, epoch: None
    config_names: tuple[str, ...] = ()


_HEADS: dict[str, Head] = {}


def register(head: Head) -> Head:
    _HEADS[head.name] = head
    return head


def names() -> tuple[str, ...]:
    """Every ``[model] head`` value: the built-in entries' and those registered since."""
    out = [n for ns in CONFIG_NAMES.values() for n in ns]
    out += [n for h in _HEADS.values() for n in (h.config_names or (h.name,)) if n not in out]
    return tuple(out)


def get(name: str) -> Head:
    if name not in _HEADS and name in MODULES:
        importlib.import_module(MODULES[name])
    if name not in _HEADS:
        raise InputError(f"[model] head: no head {name!r} (known: {', '.join(sorted(set(MODULES) | set(_HEADS)))})")
    return _HEADS[name]


def for_config(cfg) -> Head:
    if cfg.adapter == "daa":
        return get("daa")
    for h in list(_HEADS.values()):
        if cfg.head in h.config_names:
            return h
    return get(next((n for n, ns in CONFIG_NAMES.items() if cfg.head in ns), cfg.head))


def for_info(info: dict) -> Head:
    """The entry that loads a saved model (its ``orchardgen.json`` ``model_info``; none: a plain DA2)."""
    return get("daa" if info.get("adapter") == "daa" else info.get("head") or "dpt")


def base_model(cfg, weights: str | None):
    """(model, info): the DA2 model ``weights`` (or ``[model] init``) names, with a metric head."""
    from orchardgen.train.da2 import build_model

    model, info = build_model(weights or cfg.init, seed=cfg.seed, max_depth=cfg.max_depth)
    if getattr(model.config, "depth_estimation_type", "metric") != "metric":
        model.config.depth_estimation_type = "metric"
    return model, info


def wrapping(name: str, wrap: Callable, info: Callable) -> Callable:
    """A ``make`` for a head that goes on a plain DA2: ``wrap(model, cfg)``; a model saved with this head already
    continues as it is, one with another head is refused."""

    def make(cfg, weights):
        model, got = base_model(cfg, weights)
        was = for_info(got).name if got.get("head") or got.get("adapter") == "daa" else "dpt"
        if was == name:
            return model, got
        if was != "dpt":
            raise InputError(f"--weights: {weights or cfg.init} holds a {was} model; [model] head = {cfg.head!r}"
                             " goes on a plain Depth Anything V2")
        model = wrap(model, cfg)
        return model, {**got, "head": name, **info(model)}

    return make


def save_config_and_weights(model, directory) -> None:
    """``config.json`` + ``model.safetensors`` (the state dict): a head's model around a DA2 config."""
    from safetensors.torch import save_file

    model.config.save_pretrained(str(directory))
    save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
              str(Path(directory) / "model.safetensors"))


def _load_dpt(directory, info):
    from transformers import DepthAnythingForDepthEstimation

    return DepthAnythingForDepthEstimation.from_pretrained(str(directory), local_files_only=True)


register(Head("dpt", make=base_model, save=lambda m, d: m.save_pretrained(str(d), safe_serialization=True),
              load=_load_dpt, config_names=("dpt",)))
