"""Stopping at a safe point on SIGTERM (what SLURM sends before it kills, preempts or times out a job, and what
``scancel --signal=TERM`` sends): :class:`StopOnSignal` turns the signal into a request that a long loop honours
at its next safe point (a training step's end, a rendered frame); the command then exits with
:data:`orchardgen.vocab.EXIT_RESUMABLE`, and a rerun (``--resume`` for the learners) goes on from there."""

from __future__ import annotations

import signal
import threading



class StopOnSignal:
    """While active, SIGTERM sets :attr:`requested` (and :attr:`event`) instead of ending the process (the previous
    handler comes back on exit). Outside the main thread it does nothing, and nothing is ever requested."""

    def __init__(self, signals=(signal.SIGTERM,)):
        self.signals = tuple(signals)
        self.requested: int | None = None
        self.event = threading.Event()
        self._old: dict = {}

    def _handle(self, signum, frame) -> None:
        self.requested = signum
        self.event.set()

    def __enter__(self) -> "StopOnSignal":
        if threading.current_thread() is threading.main_thread():
            for s in self.signals:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}
