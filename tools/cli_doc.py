"""Write docs/cli.md: the grammar, then every orchardgen command in one table grouped as `--help` lists them, from
the click tree itself.

    python tools/cli_doc.py            # rewrite docs/cli.md
    python tools/cli_doc.py --check    # exit 1 if docs/cli.md is not what the CLI says (tests/unit/test_docs.py)
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

DOC = Path(__file__).resolve().parents[1] / "docs" / "cli.md"


def commands(group, path=()):
    """(path, command) of every command below ``group``, in the order ``--help`` lists them."""
    for name in group.list_commands(None):
        cmd = group.get_command(None, name)
        if isinstance(cmd, click.Group):
            yield from commands(cmd, path + (name,))
        else:
            yield path + (name,), cmd


def usage(path, cmd) -> str:
    args = " ".join(p.human_readable_name for p in cmd.params if isinstance(p, click.Argument))
    required = " ".join(f"{p.opts[0]} {p.metavar or p.name.upper()}" for p in cmd.params
                        if isinstance(p, click.Option) and p.required)
    return " ".join(x for x in ("orchardgen", *path, args, required) if x)


GRAMMAR = """\
The command line reads as `orchardgen NOUN VERB [DATA] [options]`: a group names the thing (trees, a scene,
a dataset, prediction sets, a calibration, a learner, the study, the cluster), its command says what to do
with it. A command that reads a dataset takes the dataset directory as its first argument, `DATA` (never an
option); commands that create one (`dataset plan`, `build`, `submit`) take a recipe and `--out`. The torch
stages (`predictions infer` and `tile`, `da2`, `refine`, `selfsup`) take `--device auto|cpu|cuda|cuda:N|mps`
(default `auto`: CUDA when available); Blender renders (`scene render`, `dataset build`) take
`--render-device auto|cpu|cuda|optix|hip`. `--jobs N` is always a number of parallel worker processes, and
`--name` always the name of the prediction set a command writes."""


def table() -> str:
    from orchardgen.cli import cli

    lines = ["# Every command", "", GRAMMAR, "",
             "Generated from the command line itself by `python tools/cli_doc.py` (a test checks it is current).",
             "Each command's `--help` has its options; the topic pages in this folder explain them.", "",
             "| group | command | what it does |", "|---|---|---|"]
    seen = set()
    for path, cmd in commands(cli):
        what = (cmd.get_short_help_str(limit=150) or "").replace("|", "\\|")
        group = "" if path[0] in seen else \
            f"**{path[0]}**: {cli.get_command(None, path[0]).get_short_help_str(limit=80)}"
        seen.add(path[0])
        lines.append(f"| {group} | `{usage(path, cmd).replace('|', chr(92) + '|')}` | {what} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    text = table()
    if "--check" in sys.argv:
        sys.exit(0 if DOC.is_file() and DOC.read_text() == text else 1)
    DOC.write_text(text)
    print(f"wrote {DOC}")
