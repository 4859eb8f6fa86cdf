"""The ``orchardgen`` command line: a click group whose subcommand groups live in ``orchardgen.commands``.

This module imports only click and the core. Each command imports what it needs when it runs, so
``orchardgen --help`` never loads bpy or torch.
"""

from __future__ import annotations

import errno
import logging
import sys
import traceback

import click

from orchardgen import __version__
from orchardgen.commands import Group
from orchardgen.errors import InputError
from orchardgen.vocab import EXIT_INPUT


class _InputFailure(click.ClickException):
    """An :class:`InputError` surfaced by the CLI: one line on stderr, exit status 2."""

    exit_code = EXIT_INPUT

    def show(self, file=None) -> None:
        click.echo(f"orchardgen: error: {self.message}", err=True)


def _param_hint(exc: click.BadParameter, ctx) -> str:
    if exc.param_hint:
        hint = exc.param_hint
        return " / ".join(hint) if isinstance(hint, (list, tuple)) else str(hint)
    if exc.param is not None:
        if isinstance(exc.param, click.Option) and exc.param.opts:
            return exc.param.opts[0]
        return exc.param.human_readable_name
    return "argument"


class _Group(Group):
    """The one CLI boundary: bad input of any kind becomes ``orchardgen: error: <file or option>: <what>``,
    exit status 2. :class:`InputError`, click's bad parameter values, and (through
    :func:`orchardgen.errors.describe`) file-system refusals, damaged files and absent devices; with ``-v``
    the traceback of a mapped failure is printed too. Anything else is a bug and keeps its traceback."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except InputError as exc:
            raise _InputFailure(str(exc)) from None
        except click.MissingParameter as exc:  # its .message is empty: say what is missing and where to look
            what = "option" if isinstance(exc.param, click.Option) else "argument"
            where = exc.ctx.command_path if exc.ctx is not None else "orchardgen"
            raise _InputFailure(f"{_param_hint(exc, ctx)}: missing: the {what} is required"
                                f" (see `{where} --help`)") from None
        except click.BadParameter as exc:
            raise _InputFailure(f"{_param_hint(exc, ctx)}: {exc.message}") from None
        except (click.ClickException, click.exceptions.Exit, click.Abort):
            raise
        except Exception as exc:
            if isinstance(exc, OSError) and exc.errno == errno.EPIPE:
                raise  # click handles a closed pipe (`orchardgen ... | head`)
            from orchardgen.errors import describe

            message = describe(exc)
            if message is None:
                raise  # a bug: the traceback says where
            if ctx.meta.get("orchardgen.verbose"):
                traceback.print_exception(exc, file=sys.stderr)
            raise _InputFailure(message) from None


class _EchoHandler(logging.Handler):
    """Log lines to whatever stderr is now (so tests capturing stderr see them)."""

    def emit(self, record):
        msg = record.getMessage()
        if record.levelno >= logging.WARNING:
            msg = f"orchardgen: {record.levelname.lower()}: {msg}"
        click.echo(msg, err=True)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "--version", prog_name="orchardgen")
@click.option("-v", "--verbose", count=True, help="More log output (repeat for debug); also the traceback behind an error message.")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors.")
def cli(verbose: int, quiet: bool) -> None:
    """Synthetic metric-depth training data from cylinder models of dormant apple trees.

    \b
    The grammar is `orchardgen NOUN VERB [DATA] [options]`: a group (below), then what to do.
    A command that reads a dataset takes its directory first (DATA). Torch stages take
    --device (auto|cpu|cuda|cuda:N|mps); Blender renders take --render-device.
    `orchardgen NOUN --help` lists a group's commands."""
    click.get_current_context().meta["orchardgen.verbose"] = verbose
    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
    root = logging.getLogger("orchardgen")
    root.setLevel(level)
    if not any(isinstance(h, _EchoHandler) for h in root.handlers):
        root.addHandler(_EchoHandler())
    root.propagate = False


def _register() -> None:
    """The groups in the order of the pipeline: trees → scenes → datasets → prediction sets → calibration →
    the learners → the study; the cluster last."""
    from orchardgen.commands import calib, da2, dataset, refine, render, selfsup, study, submit, trees

    for g in (trees.group, render.group, dataset.group, calib.predictions_group, calib.calibrate_group, da2.group,
              refine.group, selfsup.group, study.group, submit.group):
        cli.add_command(g)


_register()


def main() -> None:
    cli(prog_name="orchardgen")


if __name__ == "__main__":
    main()
