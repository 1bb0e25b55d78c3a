"""Batches spread over this machine's cores: the scenarios of one batch split into shards that
worker processes drive, the results put back in the batch's order.

The world draws every random number of a scenario from keys made of its own seed,
environment and attack name (:func:`~raccon.world.simulation.attack_key`), and every strategy
acts on each row alone, so a scenario drives the same, bit for bit, in any batch, shard and
process: the number of workers changes the time a batch takes, never its results (a test
holds this).

Workers are started with ``spawn`` (no state inherited from a parent that may hold threads, a
progress bar's among them). Each loads the compiled kernels from numba's on-disk cache, which
the parent fills by driving first: create the pool after the parent's first batch.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")


def cores() -> int:
    """The cores this process may run on (the default number of workers)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def check_workers(workers: int) -> int:
    """``workers`` itself, or an error that names it: at least 1."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: got {workers!r}; must be a whole number, at least 1")
    return workers


class Shards:
    """Run ``fn(items)`` over a list split round-robin into one shard per worker.

    ``fn`` must return one result per item, in order; :meth:`map` returns them in the order
    of ``items``. With one worker (or a single item) it runs in this process, with no pool.
    Use it as a context manager: the pool starts on the first use and stops on exit.
    """

    def __init__(self, workers: int) -> None:
        self.workers = check_workers(workers)
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> Shards:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def map(self, fn: Callable[..., Sequence[R]], items: Sequence[T], *args: Any) -> list[R]:
        """``fn(shard, *args)`` for each shard (``fn`` and ``args`` picklable), flattened back
        into the order of ``items``."""
        n = min(self.workers, len(items))
        if n <= 1:
            return _checked(fn(list(items), *args), len(items))
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"))
        shards = [list(items[i::n]) for i in range(n)]
        futures = [self._pool.submit(fn, shard, *args) for shard in shards]
        out: list[Any] = [None] * len(items)
        for i, (shard, fut) in enumerate(zip(shards, futures, strict=True)):
            out[i::n] = _checked(fut.result(), len(shard))
        return out


def _checked(results: Sequence[R], n: int) -> list[R]:
    results = list(results)
    if len(results) != n:
        raise RuntimeError(f"a shard of {n} items returned {len(results)} results")
    return results
