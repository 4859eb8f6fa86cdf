"""orchardgen: synthetic metric-depth data from cylinder models of dormant apple trees.

Importing this package is cheap: it pulls in neither bpy nor torch (those live in
``orchardgen.render`` and ``orchardgen.train`` and are imported only by the commands that use them).
"""

__version__ = "0.1.0"

from orchardgen.errors import InputError  # noqa: E402

__all__ = ["__version__", "InputError"]
