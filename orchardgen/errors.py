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
