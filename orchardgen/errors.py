"""The one exception type for bad user input.

Every problem with something a user handed us (a file, a config value, a path) is raised as
:class:`InputError` with a one-line message that names the file and the field. The CLI turns it into
``orchardgen: error: <message>`` on stderr and exit status 2, with no traceback.
"""


import os
import re

from orchardgen.vocab import EXIT_INPUT


class InputError(ValueError):
    """Bad user input: a malformed file, a wrong config value, a missing path."""

    exit_code = EXIT_INPUT

    def __init__(self, message: str):
        # Keep messages on one line whatever the caller passed in.
        super().__init__(" ".join(str(message).split()))


def where(path, field: str | None = None) -> str:
    """Format ``file: field`` (or just ``file``) for an error message."""
    name = str(path)
    return f"{name}: {field}" if field else name


def read_text(path, what: str) -> str:
    """A user's text file, or a one-line :class:`InputError` (missing, a directory, unreadable, not UTF-8)."""
    from pathlib import Path

    try:
        raw = Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, expected {what}") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror}") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{path}: not {what} (not UTF-8 text)") from None


def parse_json(text: str, path):
    """JSON from a user's file, or a one-line :class:`InputError` naming the line and column."""
    import json

    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON: line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except RecursionError:
        raise InputError(f"{path}: not valid JSON: nested too deeply") from None


def read_json(path, what: str):
    """:func:`read_text` then :func:`parse_json`: a JSON file, or a one-line :class:`InputError` naming it."""
    return parse_json(read_text(path, what), path)


# ------------------------------------------------------------------------------ the CLI boundary

_ERRNO_HINTS = {
    "ENAMETOOLONG": "file name too long (each name in a path must be at most 255 bytes)",
    "ENOTDIR": "not a directory (a part of this path is a file, where a folder is needed)",
    "EISDIR": "is a directory (a file is needed here)",
    "ENOSPC": "no space left on the device",
    "EDQUOT": "disk quota exceeded",
    "EACCES": "permission denied",
    "EPERM": "operation not permitted",
    "EROFS": "read-only file system",
    "ENOENT": "no such file or directory",
    "EEXIST": "already exists",
    "ENOTEMPTY": "directory not empty",
    "EXDEV": "cannot move across file systems",
    "EMFILE": "too many open files",
    "EIO": "input/output error (a failing disk or network file system?)",
}

#: RuntimeError / AssertionError messages of torch about a device that does not exist here.
_DEVICE_MESSAGES = re.compile(
    r"Expected one of .* device type at start of device string"
    r"|Invalid device string"
    r"|Torch not compiled with CUDA enabled"
    r"|Found no NVIDIA driver on your system"
    r"|No CUDA GPUs are available"
    r"|CUDA error: invalid device ordinal"
    r"|Attempting to deserialize object on a CUDA device but torch\.cuda\.is_available\(\) is False"
    r"|but torch\.cuda\.is_available\(\) is False"
    r"|The MPS backend is supported|MPS backend is not available|invalid device ordinal")
#: RuntimeError messages of OpenEXR / image decoders about a damaged file.
_IMAGE_MESSAGES = re.compile(r"Unable to open '.*' for read|Error reading pixel data|Early end of file"
                             r"|Cannot read image file|is not an image file|Error opening file")


def _one_line(text, limit: int = 300) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _short_path(path: str) -> str:
    """A path for a message: any name over 60 characters shortened to its ends and its size in bytes."""
    parts = []
    for name in path.split("/"):
        size = len(name.encode("utf-8", "surrogateescape"))
        parts.append(name if len(name) <= 60 else f"{name[:24]}…{name[-12:]} ({size} bytes)")
    return "/".join(parts)


def _innermost_module(exc: BaseException) -> str:
    tb = exc.__traceback__
    name = ""
    while tb is not None:
        name = tb.tb_frame.f_globals.get("__name__", "") or name
        tb = tb.tb_next
    return name


def describe(exc: BaseException) -> str | None:
    """The one-line ``<file or option>: <what>`` for a failure that is not a bug in orchardgen (a file system
    refusal, a damaged file, a device that is not there), or None for a bug (which keeps its traceback).

    Matches narrowly: an exception is mapped by its type and, where the type is generic (RuntimeError),
    by the library's own message."""
    import errno as errnos
    import json

    if isinstance(exc, InputError):
        return str(exc)
    if isinstance(exc, OSError) and not type(exc).__module__.startswith("pyarrow"):
        code = errnos.errorcode.get(exc.errno or -1, "")
        what = _ERRNO_HINTS.get(code) or (exc.strerror or _one_line(exc) or type(exc).__name__)
        if exc.filename is not None:
            where = os.fsdecode(exc.filename)
            if code == "EEXIST" and os.path.lexists(where) and not os.path.isdir(where):
                what = "is a file, where a folder is needed"
            where = _short_path(where)
            if exc.filename2 is not None:
                where = f"{where} -> {_short_path(os.fsdecode(exc.filename2))}"
            return _one_line(f"{where}: {what}", 600)
        detail = _one_line(exc)
        return detail if code and what.lower() in detail.lower() else _one_line(f"{what} ({detail})")
    if isinstance(exc, RecursionError):
        mod = _innermost_module(exc)
        if mod.split(".")[0] in ("json", "tomllib", "_json"):
            return "a JSON or TOML file is nested too deeply to read"
        return None
    if isinstance(exc, json.JSONDecodeError):
        return _one_line(f"a damaged JSON file (line {exc.lineno} column {exc.colno}: {exc.msg})")
    if isinstance(exc, UnicodeDecodeError):
        return _one_line(f"a file that should be UTF-8 text is not ({exc.reason} at byte {exc.start})")
    if isinstance(exc, MemoryError):
        return "not enough memory (a size in the input or the options is too large?)"
    name, mod = type(exc).__name__, type(exc).__module__
    if mod.startswith("pyarrow") and name in ("ArrowInvalid", "ArrowIOError", "OSError", "ArrowException"):
        return _one_line(f"damaged or unreadable Parquet data: {exc}")
    if mod.startswith("cv2") and name == "error":
        return _one_line(f"image decoding failed: {str(exc).strip().splitlines()[-1]}")
    if name == "SafetensorError":
        return _one_line(f"a damaged safetensors file: {exc}")
    if name == "UnpicklingError" or isinstance(exc, EOFError) and _innermost_module(exc).startswith("torch"):
        return _one_line(f"a checkpoint that cannot be loaded safely (plain tensors only): {str(exc).splitlines()[0]}")
    if isinstance(exc, (RuntimeError, AssertionError)):
        text = str(exc)
        if _DEVICE_MESSAGES.search(text):
            return _one_line(f"--device: {text.splitlines()[0]}")
        if _IMAGE_MESSAGES.search(text):
            return _one_line(f"damaged image: {text}")
        if "PytorchStreamReader failed" in text or "failed finding central directory" in text:
            return _one_line(f"a damaged or empty PyTorch checkpoint: {text.splitlines()[0]}")
    return None
