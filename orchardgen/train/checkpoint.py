"""The exit status of a training run stopped by SIGTERM (the checkpoints themselves: :mod:`orchardgen.learn`)."""

EXIT_RESUMABLE = 75
"""Exit status of a run stopped by SIGTERM after saving ``latest/`` (EX_TEMPFAIL, sysexits.h: try again;
rerun with ``--resume``)."""
