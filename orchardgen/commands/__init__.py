"""Click command groups. No logic here: parsing, output and exit codes only.

The grammar is ``orchardgen NOUN VERB [DATA] [options]``: each group below the top is a noun (``dataset``,
``predictions``, ``da2``, ...), each of its commands a verb, and a command that reads a dataset takes its
directory as the first positional argument ``DATA``."""

from __future__ import annotations

import click


class Group(click.Group):
    """A group whose commands are listed (``--help``, docs/cli.md) in the order they were added: the order of
    the pipeline, not the alphabet."""

    def list_commands(self, ctx) -> list[str]:
        return list(self.commands)


def group(name: str):
    """``@group("noun")``: a command group of the grammar (commands in the order they are defined)."""
    return click.group(name, cls=Group)
