"""Click parameter types that refuse NaN, infinities and out-of-range numbers at the command line.

``click.FloatRange`` lets ``nan`` through (every comparison with NaN is false) and ``inf`` too; these do not.
The same checks are available for numbers read from files (:func:`finite`), so a calibration JSON and an
option go through one rule.

**Every numeric option has a range, stated once** (tests/e2e/test_trust.py walks every command): an option that
overrides a configuration field takes its type from the field (:func:`from_field`: the field's ``lo``/``hi``,
so the TOML key and the option share one range); any other option uses :func:`count` or
:class:`FiniteFloat` with both bounds. Where a field states no upper bound, integers stop at
:data:`INT_MAX` (64 bits: a larger number is refused, not an ``OverflowError``) and floats at
:data:`FLOAT_MAX`. Click prints the range in ``--help``.
"""

from __future__ import annotations

import math

import click

from orchardgen.errors import InputError


def _bounds(lo, hi, lo_open, hi_open) -> str:
    parts = []
    if lo is not None:
        parts.append(f"{'>' if lo_open else '>='} {lo:g}")
    if hi is not None:
        parts.append(f"{'<' if hi_open else '<='} {hi:g}")
    return " and ".join(parts)


def check_number(value: float, lo=None, hi=None, lo_open=False, hi_open=False, nonzero=False) -> str | None:
    """Why ``value`` is refused, or None."""
    if not math.isfinite(value):
        return f"must be a finite number, got {value}"
    if (lo is not None and (value < lo or (lo_open and value == lo))) or \
            (hi is not None and (value > hi or (hi_open and value == hi))):
        return f"must be {_bounds(lo, hi, lo_open, hi_open)}, got {value:g}"
    if nonzero and value == 0:
        return "must not be 0"
    return None


def finite(value, where: str, lo=None, hi=None, lo_open=False, hi_open=False, nonzero=False) -> float:
    """A number read from a file: a real, finite float within the bounds, or an :class:`InputError` at ``where``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{where}: must be a number, got {value!r}")
    try:
        v = float(value)
    except OverflowError:
        raise InputError(f"{where}: must be a finite number, got {value}") from None
    why = check_number(v, lo, hi, lo_open, hi_open, nonzero)
    if why:
        raise InputError(f"{where}: {why}")
    return v


class FiniteFloat(click.FloatRange):
    """A finite float, optionally bounded (``lo``/``hi``, open with ``lo_open``/``hi_open``), optionally non-zero.
    A click range type, so ``--help`` shows the range."""

    name = "number"

    def __init__(self, lo=None, hi=None, lo_open=False, hi_open=False, nonzero=False):
        super().__init__(min=lo, max=hi, min_open=lo_open, max_open=hi_open)
        self.lo, self.hi, self.lo_open, self.hi_open, self.nonzero = lo, hi, lo_open, hi_open, nonzero

    def convert(self, value, param, ctx):
        if isinstance(value, float) and math.isfinite(value):
            v = value
        else:
            try:
                v = float(value)
            except (TypeError, ValueError):
                self.fail(f"must be a number, got {value!r}", param, ctx)
        why = check_number(v, self.lo, self.hi, self.lo_open, self.hi_open, self.nonzero)
        if why:
            self.fail(why, param, ctx)
        return v

    def __repr__(self) -> str:
        return f"FiniteFloat({_bounds(self.lo, self.hi, self.lo_open, self.hi_open) or 'any'})"


INT_MAX = 2 ** 63 - 1
FLOAT_MAX = 1e12


def count(lo: int = 0, hi: int = INT_MAX) -> click.IntRange:
    """A whole number from ``lo`` to ``hi`` (both stated: the option's documented range)."""
    return click.IntRange(lo, hi)


class _FieldMixin:
    """Convert as click does, then check with the configuration's own rule (the same message as the TOML key)."""

    def convert(self, value, param, ctx):
        from orchardgen.config import _scalar_problem

        try:
            v = self.kind(value) if isinstance(value, str) else value
        except (TypeError, ValueError, OverflowError):
            self.fail(f"must be {'an integer' if self.kind is int else 'a number'}, got {value!r}"[:200], param, ctx)
        why = _scalar_problem(self.kind, v, self.spec)
        if why:
            self.fail(why, param, ctx)
        return v


class _IntField(_FieldMixin, click.IntRange):
    pass


class _FloatField(_FieldMixin, click.FloatRange):
    pass


def from_field(cls, name: str):
    """The click type of an option that overrides field ``name`` of configuration dataclass ``cls``: its range
    is the field's (:func:`orchardgen.config.opt` ``lo``/``hi``/``lo_open``; an unbounded side stops at
    :data:`INT_MAX` / :data:`FLOAT_MAX`), checked by the configuration's own rule, so the option and the TOML
    key refuse a value with the same message."""
    import dataclasses
    import typing

    from orchardgen.config import Spec

    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    spec = f.metadata.get("config") or Spec()
    kind = typing.get_type_hints(cls)[name]
    args = [a for a in typing.get_args(kind) if a is not type(None)]
    kind = args[0] if args else kind
    if kind not in (int, float):
        raise TypeError(f"{cls.__name__}.{name} is not a number field")
    big = INT_MAX if kind is int else FLOAT_MAX
    spec = dataclasses.replace(spec, lo=-big - (kind is int) if spec.lo is None else spec.lo,
                               hi=big if spec.hi is None else spec.hi)
    t = (_IntField if kind is int else _FloatField)(min=spec.lo, max=spec.hi, min_open=spec.lo_open)
    t.kind, t.spec = kind, spec
    return t


def split_options(recorded: str = "the output"):
    """``--split-seed``, ``--split-trees`` and ``--val-fraction`` (parameters ``split_seed``, ``split_trees``,
    ``val_fraction``): re-draw the train/validation trees at read time
    (:func:`orchardgen.dataset.select.resolve_splits`); ``recorded`` names where the draw is written."""

    def deco(f):
        f = click.option("--val-fraction", type=FiniteFloat(lo=0, hi=1, lo_open=True, hi_open=True),
                         help="With --split-seed: the validation share (default 0.2).")(f)
        f = click.option("--split-trees", type=count(2, 100000),
                         help="With --split-seed: how many trees to draw (default all; 10 = 8 + 2).")(f)
        f = click.option("--split-seed", type=click.IntRange(0, 2**31 - 1),
                         help="Re-draw the train/val trees with this seed (one render serves every seed; the"
                              f" manifest's split without it); the draw is recorded in {recorded}.")(f)
        return f

    return deco


def parse_size(text, example: str = "224x168"):
    """``--size WIDTHxHEIGHT`` as ``(w, h)``; ``(None, None)`` when not given."""
    if text is None:
        return None, None
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--size: must be WIDTHxHEIGHT like {example}, got {text!r}") from None
    return w, h


# --------------------------------------------------------------------------------- the shared options

#: ``DATA``: the dataset directory, the first positional argument of every command that reads a dataset.
data_argument = click.argument("data", metavar="DATA")


def jobs_option(what: str):
    """``--jobs N``: parallel worker processes, everywhere (``what`` says what each one does)."""
    return click.option("--jobs", type=count(1, 1024), default=1, show_default=True,
                        help=f"Parallel worker processes ({what}).")


class TorchDevice(click.ParamType):
    """``--device`` of every torch stage: ``auto`` (CUDA when available, else the CPU), ``cpu``, ``cuda``,
    ``cuda:N`` or ``mps``. The spelling is checked here; :func:`torch_device` checks the machine has it."""

    name = "auto|cpu|cuda|cuda:N|mps"

    def get_metavar(self, param, ctx=None) -> str:
        return f"[{self.name}]"

    def convert(self, value, param, ctx):
        v = str(value).strip().lower()
        if v in ("auto", "cpu", "cuda", "mps") or (v.startswith("cuda:") and v[5:].isdigit()):
            return v
        self.fail(f"must be auto, cpu, cuda, cuda:N or mps, got {value!r}", param, ctx)


#: The one default of ``--device`` (every torch stage).
TORCH_DEVICE_DEFAULT = "auto"


def torch_device_option(f):
    """``--device`` of a torch stage (:class:`TorchDevice`, default ``auto``)."""
    return click.option("--device", type=TorchDevice(), default=TORCH_DEVICE_DEFAULT, show_default=True,
                        help="Torch device: auto = CUDA when available, else the CPU.")(f)


def torch_device(device: str | None) -> str:
    """The device a ``--device`` value names on this machine (``auto``/None: ``cuda`` when available, else
    ``cpu``), or a one-line InputError naming ``--device`` when this machine does not have it. Imports torch."""
    import torch

    d = TORCH_DEVICE_DEFAULT if device is None else device
    if d == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if d == "cpu":
        return d
    if d.startswith("cuda"):
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if n == 0:
            raise InputError(f"--device {d}: CUDA is not available here (use --device cpu or auto)")
        if ":" in d and int(d.split(":")[1]) >= n:
            raise InputError(f"--device {d}: this machine has {n} CUDA device(s) (cuda:0..cuda:{n - 1})")
        return d
    if d == "mps":
        if not torch.backends.mps.is_available():
            raise InputError(f"--device {d}: MPS is not available here (use --device cpu or auto)")
        return d
    raise InputError(f"--device: must be auto, cpu, cuda, cuda:N or mps, got {device!r}")


def render_device_option(help: str):
    """``--render-device``: the Cycles device of a Blender render (named apart from the torch ``--device``)."""
    from orchardgen.vocab import RENDER_DEVICES

    return click.option("--render-device", "render_device", type=click.Choice(RENDER_DEVICES), help=help)
