"""Batches spread over this machine's cores: the scenarios of one batch split into shards that
worker processes drive, the results put back in the batch's order.

The world draws every random number of a scenario from keys made of its own seed,
environment and attack name (:func:`~raccon.world.simulation.attack_key`), and every strategy
acts on each row alone, so a scenario drives the same, bit for bit, in any batch, shard and
process: the number of workers changes the time a batch takes, never its results (a test
holds this).

Workers are started with ``spawn`` (no state inherited from a parent that may hold threads, a
progress bar's among them), so what they run must pickle: a function of a module, and
arguments such as :class:`~raccon.world.strategies.StrategySpec` (a strategy registered at run
time, not through the entry point, does not exist in a worker). Each worker loads the compiled
kernels from numba's on-disk cache; on a cold cache (the first run after an install) each
compiles them once, in parallel. A worker that dies (killed, out of memory) ends the work with
:class:`WorkerError`.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import pickle
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")


def cores() -> int:
    """The cores this process may run on (the default number of workers)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class WorkerError(RuntimeError):
    """A worker process died before it finished its task."""


WORKERS_ENV = "RACCON_WORKERS"
"""An environment variable that sets the default number of workers (the test suite sets 1)."""


def default_workers() -> int:
    """``$RACCON_WORKERS`` when set, else every core (:func:`cores`)."""
    raw = os.environ.get(WORKERS_ENV)
    if raw is None or raw.strip() == "":
        return cores()
    try:
        return check_workers(int(raw))
    except ValueError:
        raise ValueError(f"{WORKERS_ENV}: got {raw!r}; expected a whole number, at least 1"
                         ) from None


def check_workers(workers: int) -> int:
    """``workers`` itself, or an error that names it: at least 1."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: got {workers!r}; must be a whole number, at least 1")
    return workers


class Shards:
    """Work spread over ``workers`` processes: :meth:`map` splits a list round-robin into one
    shard per worker, :meth:`each` runs one task per call.

    With one worker (or a single item or task) it runs in this process, with no pool. Use it
    as a context manager: the pool starts on the first use and stops on exit.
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

    def _start(self, fn: Callable[..., Any], args: tuple[Any, ...], first: Any
               ) -> ProcessPoolExecutor:
        try:  # the function, its arguments and a task (the others are alike)
            pickle.dumps((fn, args, first))
        except Exception as err:  # pickling raises several types (PicklingError, TypeError)
            raise ValueError(f"workers: {getattr(fn, '__name__', fn)} or its arguments cannot "
                             f"be sent to a worker process ({err}); give a strategy name, a "
                             "StrategySpec or another factory that pickles (RacconFactory), "
                             "not a lambda or a local function") from None
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"))
        return self._pool

    def each(self, fn: Callable[..., R], tasks: Sequence[T], *args: Any,
             progress: Callable[[float], None] | None = None,
             weights: Sequence[float] | None = None) -> list[R]:
        """``fn(task, *args)`` for every task (in this process with one worker, else in the
        pool), in the order of ``tasks``. ``progress`` gets the share of the work done as
        each task completes, each task weighing its ``weights`` entry (default 1)."""
        w = [1.0] * len(tasks) if weights is None else [float(x) for x in weights]
        total, finished = sum(w) or 1.0, [0.0]

        def _done(i: int) -> None:
            finished[0] += w[i]
            if progress is not None:
                progress(finished[0] / total)

        if self.workers <= 1 or len(tasks) <= 1:
            out = []
            for i, task in enumerate(tasks):
                out.append(fn(task, *args))
                _done(i)
            return out
        pool = self._start(fn, args, tasks[0])
        futures = {pool.submit(fn, task, *args): i for i, task in enumerate(tasks)}
        results: dict[int, R] = {}
        for fut in as_completed(futures):
            i = futures[fut]
            results[i] = _result(fut)
            _done(i)
        return [results[i] for i in range(len(tasks))]

    def map(self, fn: Callable[..., Sequence[R]], items: Sequence[T], *args: Any) -> list[R]:
        """``fn(shard, *args)`` for each shard (``fn`` and ``args`` picklable; ``fn`` returns
        one result per item, in order), flattened back into the order of ``items``."""
        n = min(self.workers, len(items))
        if n <= 1:
            return _checked(fn(list(items), *args), len(items))
        parts = [list(items[i::n]) for i in range(n)]
        pool = self._start(fn, args, parts[0])
        futures = [pool.submit(fn, part, *args) for part in parts]
        out: list[Any] = [None] * len(items)
        for i, (shard, fut) in enumerate(zip(parts, futures, strict=True)):
            out[i::n] = _checked(_result(fut), len(shard))
        return out


def worker_count(workers: int | Shards) -> int:
    """How many workers ``workers`` means: a pool's, or the number itself (checked)."""
    return workers.workers if isinstance(workers, Shards) else check_workers(workers)


def shards(workers: int | Shards) -> contextlib.AbstractContextManager[Shards]:
    """A pool for ``with``: ``workers`` itself when it is one (shared by several calls, such
    as ``raccon reproduce``'s experiments, so its processes start once; left open), else a
    new one of that many workers (closed on exit)."""
    if isinstance(workers, Shards):
        return contextlib.nullcontext(workers)
    return Shards(workers)


def _result(fut: Any) -> Any:
    try:
        return fut.result()
    except BrokenProcessPool:
        raise WorkerError("a worker process died before it finished (killed, or out of "
                          "memory?); run again, with fewer --workers") from None


def _checked(results: Sequence[R], n: int) -> list[R]:
    results = list(results)
    if len(results) != n:
        raise RuntimeError(f"a shard of {n} items returned {len(results)} results")
    return results
