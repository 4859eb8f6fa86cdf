"""Typed documents between stages: one dataclass per file that one stage writes and another reads.

A document class names its schema (``SCHEMA = "orchardgen.<kind>/<version>"``) and declares its fields with
plain annotations (``int``, ``float``, ``str``, ``bool``, ``X | None``, ``list[...]``, ``dict[str, ...]``, another
:class:`Document`, or ``dict``/``list``/``object`` for free JSON). :meth:`Document.write` writes it atomically
with its ``schema`` key; :meth:`Document.read` reads it back and checks it: the schema, every field present, no
unknown key, every value of its declared type. A renamed or missing key is a one-line :class:`InputError`
naming the file and the key, never a silent gap downstream. Non-finite floats are refused on writing (JSON
has no NaN), naming the field: a value that may be undefined is declared ``float | None``.

A field whose JSON key is not a Python name (``global``) says so in its metadata:
``global_: Fit = field(metadata={"key": "global"})``. Fields named in ``OPTIONAL`` (each with a default of
None) are left out of the JSON while None, and may be absent when read: a report's optional parts.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from pathlib import Path
from typing import Any, ClassVar

from orchardgen.errors import InputError


def key_of(f: dataclasses.Field) -> str:
    """The JSON key of a document field (its name unless its metadata says otherwise)."""
    return f.metadata.get("key", f.name)


def _show(v) -> str:
    s = json.dumps(v, default=str) if not isinstance(v, str) else repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def _check(tp, v, where: str):
    """``v`` as type ``tp`` (nested documents built), or an InputError naming ``where``."""
    origin = typing.get_origin(tp)
    if tp is Any or tp is object:
        return v
    if origin in (typing.Union, types.UnionType):
        opts = typing.get_args(tp)
        if v is None and type(None) in opts:
            return None
        errors = []
        for o in opts:
            if o is type(None):
                continue
            try:
                return _check(o, v, where)
            except InputError as exc:
                errors.append(exc)
        raise errors[0] if errors else InputError(f"{where}: must not be null")
    if isinstance(tp, type) and issubclass(tp, Document):
        if not isinstance(v, dict):
            raise InputError(f"{where}: must be an object, got {_show(v)}")
        return tp._from(v, where, nested=True)
    if tp is bool:
        if not isinstance(v, bool):
            raise InputError(f"{where}: must be true or false, got {_show(v)}")
        return v
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise InputError(f"{where}: must be an integer, got {_show(v)}")
        return v
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise InputError(f"{where}: must be a number, got {_show(v)}")
        if not math.isfinite(v):
            raise InputError(f"{where}: must be a finite number, got {v}")
        return float(v)
    if tp is str:
        if not isinstance(v, str):
            raise InputError(f"{where}: must be a string, got {_show(v)}")
        return v
    if tp in (list, dict):
        if not isinstance(v, tp):
            raise InputError(f"{where}: must be {'a list' if tp is list else 'an object'}, got {_show(v)}")
        return v
    if origin in (list, tuple):
        if not isinstance(v, list):
            raise InputError(f"{where}: must be a list, got {_show(v)}")
        args = typing.get_args(tp)
        item = args[0] if args else Any
        out = [_check(item, x, f"{where}[{i}]") for i, x in enumerate(v)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(v, dict):
            raise InputError(f"{where}: must be an object, got {_show(v)}")
        _, val = typing.get_args(tp) or (str, Any)
        return {str(k): _check(val, x, f"{where}.{k}") for k, x in v.items()}
    raise TypeError(f"document field type {tp!r} is not supported")  # a bug in a document class


def _plain(v, where: str):
    """JSON-ready copy of ``v``; non-finite floats refused, naming ``where``."""
    if isinstance(v, Document):
        return v._body(where)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise InputError(f"{where}: {v} is not a finite number (JSON has none); use null for 'undefined'")
        return v
    if isinstance(v, dict):
        return {str(k): _plain(x, f"{where}.{k}") for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x, f"{where}[{i}]") for i, x in enumerate(v)]
    if hasattr(v, "item") and callable(v.item):  # a numpy scalar
        return _plain(v.item(), where)
    return v


def _defined(v):
    """``v`` with non-finite floats as None and numpy scalars and arrays as plain values."""
    if isinstance(v, Document):
        return _defined(v._body(""))
    if isinstance(v, dict):
        return {str(k): _defined(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_defined(x) for x in v]
    if hasattr(v, "tolist") and callable(v.tolist):  # numpy scalar or array
        return _defined(v.tolist())
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


@dataclasses.dataclass
class Document:
    """Base of the stage documents (see the module notes). Subclasses are dataclasses with ``SCHEMA``."""

    SCHEMA: ClassVar[str] = ""
    OPTIONAL: ClassVar[tuple[str, ...]] = ()

    def _body(self, where: str) -> dict:
        return {key_of(f): _plain(getattr(self, f.name), f"{where}.{key_of(f)}" if where else key_of(f))
                for f in dataclasses.fields(self)
                if not (f.name in self.OPTIONAL and getattr(self, f.name) is None)}

    def to_json(self) -> dict:
        return {"schema": self.SCHEMA, **self._body("")}

    def dumps(self) -> str:
        return json.dumps(self.to_json(), indent=1, allow_nan=False) + "\n"

    def write(self, path) -> Path:
        from orchardgen import atomic

        path = Path(path)
        try:
            text = self.dumps()
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from None
        atomic.write_text(path, text)
        return path

    @classmethod
    def _from(cls, doc: dict, where: str, nested: bool = False):
        hints = typing.get_type_hints(cls)
        names = [key_of(f) for f in dataclasses.fields(cls)]
        got = dict(doc)
        if not nested:
            schema = got.pop("schema", None)
            if schema != cls.SCHEMA:
                raise InputError(f"{where}: schema: expected {cls.SCHEMA!r}, got {_show(schema)}"
                                 + (" (written by an older release: make it again)" if isinstance(schema, str)
                                    and schema.rpartition("/")[0] == cls.SCHEMA.rpartition("/")[0] else ""))
        sep = "." if nested else ": "
        unknown = sorted(set(got) - set(names))
        if unknown:
            raise InputError(f"{where}{sep}{unknown[0]}: unknown key (expected {', '.join(names)})")
        values = {}
        for f in dataclasses.fields(cls):
            key = key_of(f)
            at = f"{where}{sep}{key}"
            if key not in got:
                if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                    continue
                raise InputError(f"{at}: missing")
            values[f.name] = _check(hints[f.name], got[key], at)
        out = cls(**values)
        out.validate(where)
        return out

    def validate(self, where: str) -> None:
        """Checks of values beyond their types (ranges, choices), raising a one-line InputError that names
        ``where`` and the field; none by default."""

    @classmethod
    def of(cls, values: dict, where: str = "document"):
        """The document of a stage's result ``values`` (a dict of its fields, JSON keys): non-finite floats
        become None (undefined), numpy scalars plain numbers, and the whole is checked as a read would."""
        return cls.from_json({"schema": cls.SCHEMA, **_defined(values)}, where)

    @classmethod
    def from_json(cls, doc, where: str = "document"):
        if not isinstance(doc, dict):
            raise InputError(f"{where}: must be a JSON object, got {_show(doc)}")
        return cls._from(doc, where)

    @classmethod
    def read(cls, path, option: str | None = None):
        """The document in ``path``, checked; ``option``: the option that named the file, put before every
        refusal (``--calib: FILE: global.alpha: missing``)."""
        from orchardgen.errors import read_json

        path = Path(path)
        try:
            return cls.from_json(read_json(path, f"a {cls.SCHEMA} document"), str(path))
        except InputError as exc:
            if option is None:
                raise
            raise InputError(f"{option}: {exc}") from None
