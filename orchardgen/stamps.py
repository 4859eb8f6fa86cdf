"""Signed records of checks done: a stamp saves work, never replaces a check.

``dataset validate``, finalize and the build record that a shard passed every check of its own
(``DATA/.validated/<task_id>.json``, :mod:`orchardgen.dataset.validate`). A stamp only stands for the checks
when this user's checker wrote it: it carries an HMAC-SHA256 ``signature`` under a key kept outside every
dataset, in ``$XDG_STATE_HOME/orchardgen/stamp.key`` (default ``~/.local/state/orchardgen/stamp.key``, 32
random bytes, mode 0600, made on first use; a cluster's shared home gives its nodes one key). A stamp that
was edited, copied from another user or written by hand does not verify and is ignored (the shard is checked
again). Where no key can be made (a read-only home), nothing is stamped and everything is checked.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
from pathlib import Path

KEY_BYTES = 32
_cache: dict[str, bytes | None] = {}


def key_path() -> Path:
    state = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(state) / "orchardgen" / "stamp.key"


def _key() -> bytes | None:
    """This user's stamp key (made on first use), or None when it cannot be read or made."""
    p = key_path()
    if str(p) in _cache:
        return _cache[str(p)]
    key = None
    try:
        key = p.read_bytes()
    except FileNotFoundError:
        try:
            p.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            try:
                os.write(fd, os.urandom(KEY_BYTES))
                os.fsync(fd)
            finally:
                os.close(fd)
            try:
                os.link(tmp, p)  # the first process to make a key wins; the others read it
            except FileExistsError:
                pass
            finally:
                tmp.unlink(missing_ok=True)
            key = p.read_bytes()
        except OSError:
            key = None
    except OSError:
        key = None
    if key is not None and len(key) != KEY_BYTES:
        key = None
    _cache[str(p)] = key
    return key


def _mac(key: bytes, doc: dict) -> str:
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hmac.new(key, text.encode("utf-8"), hashlib.sha256).hexdigest()


def sign(doc: dict) -> dict | None:
    """``doc`` with its ``signature`` (None when this user has no key)."""
    key = _key()
    if key is None:
        return None
    return {**doc, "signature": _mac(key, doc)}


def verified(doc) -> dict | None:
    """``doc`` without its signature if this user's key signed it, else None."""
    key = _key()
    if key is None or not isinstance(doc, dict) or not isinstance(doc.get("signature"), str):
        return None
    body = {k: v for k, v in doc.items() if k != "signature"}
    try:
        ok = hmac.compare_digest(doc["signature"], _mac(key, body))
    except (TypeError, ValueError):
        return None
    return body if ok else None
