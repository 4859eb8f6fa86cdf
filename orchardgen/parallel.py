"""The one parallel map: :class:`Workers`, a set of worker processes whose lifetime its caller owns.

::

    with Workers(jobs) as pool:           # nothing starts yet
        a = pool.map(first_pass, items)   # the processes start here (when there is work for them) ...
        b = pool.map(second_pass, more)   # ... and serve every pass of the block
                                          # they stop when the block ends (or with close())

Results, and the first error, come in the order of the items, as ``[fn(x) for x in items]`` gives them; with
one job, or one item, the items are mapped in this process. There is no module state: two owners never share
processes, and nothing outlives its owner.

``start``: ``spawn`` (the default: nothing is forked, so it is safe whatever this process imported; what
``fn`` needs travels with each item) or ``fork`` (a cheap start for numpy-only callers that map many small
items; where fork does not exist the items are mapped in this process). ``fn`` and the items are pickled:
a function of a module, with what it needs bound by :func:`functools.partial`.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor

START_METHODS = ("spawn", "fork")


class Workers:
    """Up to ``jobs`` worker processes (see the module docstring); a context manager."""

    def __init__(self, jobs: int, start: str = "spawn"):
        if start not in START_METHODS:
            raise ValueError(f"start must be one of {', '.join(START_METHODS)}, got {start!r}")
        self.jobs = max(1, int(jobs))
        self.start = start
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> Workers:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def parallel(self) -> bool:
        """Whether :meth:`map` may use worker processes (more than one job, and the start method exists)."""
        return self.jobs > 1 and self.start in mp.get_all_start_methods()

    def _executor(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=self.jobs, mp_context=mp.get_context(self.start))
        return self._pool

    def imap(self, fn: Callable, items: Iterable, weights: Sequence[float] | None = None,
             chunksize: int = 1) -> Iterator:
        """``fn`` of each item, yielded in the items' order. ``weights`` (e.g. each shard's rows): the heaviest
        items are handed out first, one at a time, so that no large item is left to one worker at the end;
        without them the items go out in order, ``chunksize`` at a time."""
        items = list(items)
        if not self.parallel or len(items) <= 1:
            yield from map(fn, items)
            return
        pool = self._executor()
        try:
            if weights is None:
                yield from pool.map(fn, items, chunksize=max(1, chunksize))
            else:
                order = sorted(range(len(items)), key=lambda i: -weights[i])
                futures = {i: pool.submit(fn, items[i]) for i in order}
                for i in range(len(items)):
                    yield futures[i].result()
        except BaseException:
            # A worker that died (or an interrupt, or a consumer that stopped early) leaves the processes in an
            # unknown state: they are stopped, and the next map starts fresh ones.
            self._pool = None
            pool.shutdown(wait=False, cancel_futures=True)
            raise

    def map(self, fn: Callable, items: Iterable, weights: Sequence[float] | None = None, chunksize: int = 1) -> list:
        """:meth:`imap` as a list."""
        return list(self.imap(fn, items, weights, chunksize))

    def close(self) -> None:
        """Stop the processes (waiting for them: their CPU time is then counted as this process's children's)."""
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
