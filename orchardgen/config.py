"""Typed, validated reading of TOML recipes with one-line errors naming the file and the key.

    t = Table.load("blender_scenes/default.toml")
    samples = t.sub("render").int("samples", 16, lo=1)
    t.done()   # any key nobody asked for is an error ("render.sampels: unknown key")

Every problem raises :class:`~orchardgen.errors.InputError` like
``default.toml: render.samples: must be an integer >= 1, got 0``.
"""

from __future__ import annotations

import math
import tomllib

from orchardgen.errors import InputError, read_text

_MISSING = object()


def _show(v) -> str:
    if isinstance(v, str):
        return repr(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, dict):
        return "a table"
    return repr(v)


class Table:
    def __init__(self, data: dict, file: str, prefix: str = ""):
        self.data = data
        self.file = file
        self.prefix = prefix
        self.used: set[str] = set()
        self.children: list[Table] = []

    @classmethod
    def load(cls, path) -> "Table":
        try:
            data = tomllib.loads(read_text(path, "a TOML recipe"))
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"{path}: not valid TOML: {exc}") from None
        return cls(data, str(path))

    # ------------------------------------------------------------------ helpers
    def key(self, k: str) -> str:
        return f"{self.prefix}{k}"

    def fail(self, k: str, msg: str):
        raise InputError(f"{self.file}: {self.key(k)}: {msg}")

    def has(self, k: str) -> bool:
        return k in self.data

    def raw(self, k: str, default=_MISSING):
        self.used.add(k)
        if k not in self.data:
            if default is _MISSING:
                self.fail(k, "missing")
            return default
        return self.data[k]

    # ------------------------------------------------------------------ typed getters
    def float(self, k: str, default=_MISSING, lo=None, hi=None, lo_open=False):
        v = self.raw(k, default)
        if v is None and default is None:
            return None
        return self._number(k, v, lo, hi, lo_open)

    def _number(self, k, v, lo, hi, lo_open=False, what="a number"):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(k, f"must be {what}, got {_show(v)}")
        x = float(v)
        if not math.isfinite(x):
            self.fail(k, f"must be finite, got {_show(v)}")
        if lo is not None and (x <= lo if lo_open else x < lo):
            self.fail(k, f"must be {'>' if lo_open else '>='} {lo:g}, got {_show(v)}")
        if hi is not None and x > hi:
            self.fail(k, f"must be <= {hi:g}, got {_show(v)}")
        return x

    def int(self, k: str, default=_MISSING, lo=None, hi=None):
        v = self.raw(k, default)
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(k, f"must be an integer, got {_show(v)}")
        if lo is not None and v < lo:
            self.fail(k, f"must be an integer >= {lo}, got {v}")
        if hi is not None and v > hi:
            self.fail(k, f"must be an integer <= {hi}, got {v}")
        return v

    def bool(self, k: str, default=_MISSING):
        v = self.raw(k, default)
        if not isinstance(v, bool):
            self.fail(k, f"must be true or false, got {_show(v)}")
        return v

    def str(self, k: str, default=_MISSING, choices=None):
        v = self.raw(k, default)
        if not isinstance(v, str):
            self.fail(k, f"must be a string, got {_show(v)}")
        if choices is not None and v not in choices:
            self.fail(k, f"must be one of {', '.join(choices)}, got {_show(v)}")
        return v

    def floats(self, k: str, default=_MISSING, n=None, lo=None, hi=None, min_len=1):
        v = self.raw(k, default)
        if not isinstance(v, list):
            self.fail(k, f"must be an array of numbers, got {_show(v)}")
        if n is not None and len(v) != n:
            self.fail(k, f"must have {n} values, got {len(v)}")
        if len(v) < min_len:
            self.fail(k, f"must have at least {min_len} value{'s' if min_len > 1 else ''}")
        return [self._number(f"{k}[{i}]", x, lo, hi) for i, x in enumerate(v)]

    def strs(self, k: str, default=_MISSING):
        v = self.raw(k, default)
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            self.fail(k, f"must be an array of strings, got {_show(v)}")
        return list(v)

    def sub(self, k: str, required: bool = False) -> "Table":
        v = self.raw(k, _MISSING if required else {})
        if not isinstance(v, dict):
            self.fail(k, f"must be a table, got {_show(v)}")
        child = Table(v, self.file, f"{self.key(k)}.")
        self.children.append(child)
        return child

    def subs(self, k: str) -> list["Table"]:
        """An array of tables (``[[k]]``)."""
        v = self.raw(k, [])
        if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
            self.fail(k, "must be an array of tables ([[...]])")
        out = []
        for i, x in enumerate(v):
            child = Table(x, self.file, f"{self.key(k)}[{i}].")
            self.children.append(child)
            out.append(child)
        return out

    def tables(self, k: str) -> dict[str, "Table"]:
        """A table of named tables (``[k.name]``)."""
        v = self.raw(k, {})
        if not isinstance(v, dict):
            self.fail(k, f"must be a table, got {_show(v)}")
        out = {}
        for name, x in v.items():
            if not isinstance(x, dict):
                self.fail(f"{k}.{name}", f"must be a table, got {_show(x)}")
            child = Table(x, self.file, f"{self.key(k)}.{name}.")
            self.children.append(child)
            out[name] = child
        return out

    def done(self) -> None:
        """Reject keys that no getter read (typos), in this table and all tables below it."""
        for k in self.data:
            if k not in self.used:
                self.fail(k, "unknown key")
        for c in self.children:
            c.done()
