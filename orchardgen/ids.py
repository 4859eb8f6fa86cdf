"""Ids that become file names, checked in one place.

Every id read from a file or the command line that ends up in a path (a frame, task or tree id, a
prediction-set or run name, a split, a camera set) goes through :func:`check` where it is read and through
:func:`join` where it becomes a path, so that nothing is ever written outside the folder it belongs to.

The documented patterns (README, ``orchardgen/dataset/plan.py``, ``orchardgen/trees/model.py``):

=============  =========================================  ======================================
kind           pattern                                    example
=============  =========================================  ======================================
``tree``       letters, digits, ``_ . -``                 ``envy_s7_000``
``task``       ``tree.material.set``                      ``envy_s7_000.bark_brown.arc``
``frame``      ``tree.material.set.shot.view``            ``envy_s7_000.bark_brown.arc.0003.c``
``group``      ``tree.material.set.gNNNN``                ``envy_s7_000.bark_brown.stereo.g0001``
``set``        prediction-set name: letters, digits,      ``da2_val``
               ``_ . -``
``run``        run name: letters, digits, ``_ . -``       ``cnn_rgbd_p1_s0``
``material``   letters, digits, ``_ . -``                 ``bark_brown``
``camera_set`` letters, digits, ``_ -``                   ``box_stereo``
``split``      a lower-case letter, then ``a-z 0-9 _``    ``train``
=============  =========================================  ======================================

Every kind also refuses ``.`` and ``..``, the empty string, and names over :data:`MAX_BYTES` bytes
(UTF-8), so that ``<id>`` plus a suffix stays within the 255-byte file-name limit of common file systems;
separators (so absolute paths), NUL and control characters cannot pass the character patterns.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from orchardgen.errors import InputError

#: Longest id, in UTF-8 bytes (file systems allow 255 per name; suffixes such as ``.depth.exr`` need room).
MAX_BYTES = 200

_DOTTED = re.compile(r"[A-Za-z0-9_.\-]+")
_PATTERNS = {
    "tree": (_DOTTED, "letters, digits, '_', '.', '-'"),
    "task": (_DOTTED, "letters, digits, '_', '.', '-'"),
    "frame": (_DOTTED, "letters, digits, '_', '.', '-'"),
    "group": (_DOTTED, "letters, digits, '_', '.', '-'"),
    "set": (_DOTTED, "letters, digits, '_', '.', '-'"),
    "run": (_DOTTED, "letters, digits, '_', '.', '-'"),
    "material": (_DOTTED, "letters, digits, '_', '.', '-'"),
    "camera_set": (re.compile(r"[A-Za-z0-9_\-]+"), "letters, digits, '_', '-'"),
    "split": (re.compile(r"[a-z][a-z0-9_]*"), "a lower-case letter, then lower-case letters, digits, '_'"),
}
KINDS = tuple(_PATTERNS)
_NAMES = {"tree": "tree id", "task": "task id", "frame": "frame id", "group": "group id",
          "set": "prediction-set name", "run": "run name", "material": "material name",
          "camera_set": "camera-set name", "split": "split name"}


def _show(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:60] + "…" + text[-12:]


def problem(kind: str, value) -> str | None:
    """Why ``value`` is not a valid ``kind`` id, or None when it is."""
    try:
        pattern, chars = _PATTERNS[kind]
    except KeyError:
        raise ValueError(f"unknown id kind {kind!r} (one of {', '.join(KINDS)})") from None
    name = _NAMES[kind]
    if not isinstance(value, str):
        return f"must be a {name} (a string), got {type(value).__name__}"
    if not value:
        return f"must be a non-empty {name}"
    size = len(value.encode("utf-8", "surrogatepass"))
    if size > MAX_BYTES:
        return f"must be a {name} of at most {MAX_BYTES} bytes, got {size} bytes"
    if value in (".", ".."):
        return f"must be a {name}, not {value!r}"
    if not pattern.fullmatch(value):
        return f"must be {chars} (a {name}; no path separators or control characters), got {_show(value)}"
    return None


def natural(text) -> int | None:
    """``text`` as a non-negative integer when it is ASCII digits only (``"12"``), else None. ``str.isdigit``
    and ``int`` also take Unicode digits (``"²"``, ``"٣"``), which no id, option or environment value here
    means."""
    if isinstance(text, str) and text and text.isascii() and text.isdigit():
        return int(text)
    return None


def check(kind: str, value, where: str):
    """``value`` if it is a valid ``kind`` id, else :class:`InputError` ``<where>: <kind> ...``."""
    why = problem(kind, value)
    if why is not None:
        raise InputError(f"{where}: {why}")
    return value


def valid(kind: str, value) -> bool:
    return problem(kind, value) is None


def join(root, kind: str, value, suffix: str = "", where: str | None = None) -> Path:
    """``root / (value + suffix)`` after checking ``value``: the one way an id becomes a path.

    Also asserts that the result is a direct child of ``root`` (lexically: symbolic links inside a
    dataset are the user's business).
    """
    check(kind, value, where or _NAMES[kind])
    if suffix and ("/" in suffix or "\\" in suffix or "\0" in suffix):
        raise ValueError(f"bad file-name suffix {suffix!r}")
    root = Path(root)
    path = root / f"{value}{suffix}"
    if os.path.normpath(path.parent) != os.path.normpath(root) or path.name in (".", ".."):
        raise AssertionError(f"{path} is not inside {root}")
    return path
