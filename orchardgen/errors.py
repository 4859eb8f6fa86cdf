"""The one exception type for bad user input.

Every problem with something a user handed us (a file, a config value, a path) is raised as
:class:`InputError` with a one-line message that names the file and the field. The CLI turns it into
``orchardgen: error: <message>`` on stderr and exit status 2, with no traceback.
"""


class InputError(ValueError):
    """Bad user input: a malformed file, a wrong config value, a missing path."""

    exit_code = 2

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
