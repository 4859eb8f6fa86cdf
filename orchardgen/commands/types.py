"""Click parameter types that refuse NaN, infinities and out-of-range numbers at the command line.

``click.FloatRange`` lets ``nan`` through (every comparison with NaN is false) and ``inf`` too; these do not.
The same checks are available for numbers read from files (:func:`finite`), so a calibration JSON and an
option go through one rule.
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


class FiniteFloat(click.ParamType):
    """A finite float, optionally bounded (``lo``/``hi``, open with ``lo_open``/``hi_open``), optionally non-zero."""

    name = "number"

    def __init__(self, lo=None, hi=None, lo_open=False, hi_open=False, nonzero=False):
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


def split_options(recorded: str = "the output"):
    """``--split-seed``, ``--split-trees`` and ``--val-fraction`` (parameters ``split_seed``, ``split_trees``,
    ``val_fraction``): re-draw the train/validation trees at read time
    (:func:`orchardgen.dataset.select.resolve_splits`); ``recorded`` names where the draw is written."""

    def deco(f):
        f = click.option("--val-fraction", type=FiniteFloat(lo=0, hi=1, lo_open=True, hi_open=True),
                         help="With --split-seed: the validation share (default 0.2).")(f)
        f = click.option("--split-trees", type=click.IntRange(min=2),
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
