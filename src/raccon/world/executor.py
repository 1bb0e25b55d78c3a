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
time, not through the entry point, does not exist in a worker). The world's engine is
compiled (or loaded) in this process before the workers start (:func:`warm_world_kernels`),
so they load it from numba's on-disk cache rather than each compiling it. A worker that
dies (killed, out of memory) ends the work with :class:`WorkerError`.

:class:`RayShards` does the same on a Ray cluster (``--executor ray``): a local one it starts,
or one at an address (``ray start --head`` on one machine, ``ray start --address`` on the
others). Its tasks are the same as the processes', so the results are too, bit for bit.
"""

from __future__ import annotations

import contextlib
import importlib
import multiprocessing
import os
import pickle
import socket
from collections.abc import Callable, Iterator, Sequence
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


#: on an error, how long each stopped worker is waited for (s)
ABORT_JOIN_S = 5.0
#: how long a pool's start waits for the warm-ups' process (s; a cold on-board step is 23 s
#: here): beyond it the workers compile what it has not
WARM_UP_WAIT_S = 180.0


class _Discard:
    """A file that keeps nothing: pickling into it checks a task without a copy of it."""

    def write(self, data: Any) -> None:  # (large buffers come as PickleBuffer views)
        return None


class Shards:
    """Work spread over ``workers`` processes: :meth:`map` splits a list round-robin into one
    shard per worker, :meth:`each` runs one task per call.

    With one worker (or a single item or task) it runs in this process, with no pool. Use it
    as a context manager: the pool starts on the first use and stops on exit.
    """

    def __init__(self, workers: int) -> None:
        self.workers = check_workers(workers)
        self._pool: ProcessPoolExecutor | None = None

    @property
    def in_process(self) -> bool:
        """Whether the work runs in this process (one worker: no pool)."""
        return self.workers <= 1

    def __enter__(self) -> Shards:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(abort=exc_type is not None)

    def close(self, abort: bool = False) -> None:
        """Stop the pool once its running tasks end; ``abort`` (an error on the way out):
        at once, the running tasks stopped too (their results are no longer wanted, and the
        error should not wait for them)."""
        if self._pool is not None:
            try:
                if abort:
                    # the pool has no public call for this: its processes, stopped, and not
                    # waited for through the pool (whose result reader may be stuck on a
                    # result half sent by a process now dead), each joined a short while
                    procs = list((getattr(self._pool, "_processes", None) or {}).values())
                    for proc in procs:
                        proc.terminate()
                    self._pool.shutdown(wait=False, cancel_futures=True)
                    for proc in procs:
                        proc.join(ABORT_JOIN_S)
                else:
                    self._pool.shutdown(wait=True, cancel_futures=True)
            finally:
                self._pool = None
                _release_threads()

    def _start(self, fn: Callable[..., Any], args: tuple[Any, ...], tasks: Sequence[Any]
               ) -> ProcessPoolExecutor:
        _picklable(fn, args, tasks)
        if self._pool is None:
            warm_world_kernels()
            # the workers inherit this environment when they start (on the first tasks)
            _hold_threads()
            try:
                self._pool = ProcessPoolExecutor(
                    max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"))
            except BaseException:
                _release_threads()
                raise
        return self._pool

    def background(self, fn: Callable[..., R], task: T, *args: Any) -> Callable[[], R]:
        """``fn(task, *args)`` started in a worker while this process goes on; the function
        returned waits for its result (with one worker it runs here, at once)."""
        if self.in_process:
            result = fn(task, *args)
            return lambda: result
        fut = self._start(fn, args, [task]).submit(fn, task, *args)
        return lambda: _result(fut)

    def each(self, fn: Callable[..., R], tasks: Sequence[T], *args: Any,
             progress: Callable[[float], None] | None = None,
             weights: Sequence[float] | None = None) -> list[R]:
        """``fn(task, *args)`` for every task (in this process with one worker, else in the
        pool), in the order of ``tasks``. ``progress`` gets the share of the work done as
        each task completes, each task weighing its ``weights`` entry (default 1)."""
        results: dict[int, R] = dict(self.completed(fn, tasks, *args, progress=progress,
                                                    weights=weights))
        return [results[i] for i in range(len(tasks))]

    def completed(self, fn: Callable[..., R], tasks: Sequence[T], *args: Any,
                  progress: Callable[[float], None] | None = None,
                  weights: Sequence[float] | None = None) -> Iterator[tuple[int, R]]:
        """``(i, fn(tasks[i], *args))`` for every task, as each completes (in the order of
        ``tasks`` in this process, in any order in a pool): a caller that writes each result
        away holds none of them. ``progress`` and ``weights`` as in :meth:`each`."""
        w = [1.0] * len(tasks) if weights is None else [float(x) for x in weights]
        total, finished = sum(w) or 1.0, [0.0]
        for i, res in self._completed(fn, tasks, args):
            finished[0] += w[i]
            if progress is not None:
                progress(finished[0] / total)
            yield i, res

    def _completed(self, fn: Callable[..., R], tasks: Sequence[T], args: tuple[Any, ...]
                   ) -> Iterator[tuple[int, R]]:
        if self.in_process or len(tasks) <= 1:
            for i, task in enumerate(tasks):
                yield i, fn(task, *args)
            return
        pool = self._start(fn, args, tasks)
        futures = {pool.submit(fn, task, *args): i for i, task in enumerate(tasks)}
        try:
            for fut in as_completed(list(futures)):
                # let go of each result once given: a long campaign holds none of them
                yield futures.pop(fut), _result(fut)
        finally:  # a caller that stops early (an error) leaves nothing queued
            for fut in futures:
                fut.cancel()

    def map(self, fn: Callable[..., Sequence[R]], items: Sequence[T], *args: Any) -> list[R]:
        """``fn(shard, *args)`` for each shard (``fn`` and ``args`` picklable; ``fn`` returns
        one result per item, in order), flattened back into the order of ``items``."""
        n = min(self.workers, len(items))
        if n <= 1 and self.in_process:
            return _checked(fn(list(items), *args), len(items))
        n = max(n, 1)
        parts = [list(items[i::n]) for i in range(n)]
        out: list[Any] = [None] * len(items)
        for i, res in self._completed(fn, parts, args):
            out[i::n] = _checked(res, len(parts[i]))
        return out


class RayShards(Shards):
    """:class:`Shards` on a Ray cluster: every task a Ray task of one CPU.

    ``address`` is a running cluster's (``ray start --head`` prints it; ``"auto"`` finds one
    on this machine); without it, ``$RAY_ADDRESS`` when set, else a local cluster of
    ``workers`` CPUs is started for the run and stopped after it. ``workers`` (default: the
    cluster's CPUs) is how many tasks run at once and how many shards :meth:`map` makes.
    The cluster's workers must import the same raccon (install it on every node); they load
    the compiled kernels from numba's on-disk cache (warmed on this machine first, see
    :func:`warm_world_kernels`; another node's first run compiles them in each worker).
    """

    def __init__(self, address: str | None = None, workers: int | None = None) -> None:
        if workers is not None:
            check_workers(workers)
        try:
            import ray
        except ImportError:
            raise ValueError("--executor ray: Ray is not installed; pip install -e "
                             "\".[ray]\"") from None
        self._ray = ray
        self._started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                      "logging_level": "ERROR"}
            source = "--ray-address"
            if address is None and os.environ.get("RAY_ADDRESS"):
                source, address = "RAY_ADDRESS", os.environ["RAY_ADDRESS"]
            if address is None:  # a new local cluster, even beside a running one
                kwargs["num_cpus"] = workers or cores()
            else:
                _reachable(address, source)
            from ray.exceptions import AuthenticationError, RayError

            try:
                ray.init(address=address or "local", **kwargs)
            except ConnectionError as err:
                if address is None:
                    raise ValueError(f"--executor ray: a local Ray cluster did not start "
                                     f"({err})") from None
                raise ValueError(f"{source}: got {address!r}; no Ray cluster answers there "
                                 f"({err}; a cluster with token authentication wants "
                                 "RAY_AUTH_MODE=token here too, and its token in "
                                 "RAY_AUTH_TOKEN or ~/.ray/auth_token)") from None
            except AuthenticationError as err:  # the cluster wants a token: say which
                raise ValueError(f"{source}: the Ray cluster at {address!r} refused this "
                                 f"driver's token: {err}") from None
            except (RayError, RuntimeError) as err:  # versions that differ, among others
                where = f"at {address!r}" if address else "(a local one)"
                raise ValueError(f"--executor ray: Ray could not start or join the cluster "
                                 f"{where}: {err}") from None
            self._started = True
        cpus = int(ray.cluster_resources().get("CPU", 1))
        super().__init__(workers or max(1, cpus))
        self._task = ray.remote(num_cpus=1, max_retries=0)(_call)

    @property
    def in_process(self) -> bool:
        return False

    def close(self, abort: bool = False) -> None:
        # (an error's running tasks are cancelled where it is raised: see _completed)
        if self._started and self._ray.is_initialized():
            self._ray.shutdown()
        self._started = False

    def background(self, fn: Callable[..., R], task: T, *args: Any) -> Callable[[], R]:
        ray = self._ray
        _picklable(fn, args, [task])
        warm_world_kernels(warm_ups=False)
        ref = self._task.remote(ray.put((fn, args)), task)
        return lambda: _ray_result(ray, ref)

    def _completed(self, fn: Callable[..., R], tasks: Sequence[T], args: tuple[Any, ...]
                   ) -> Iterator[tuple[int, R]]:
        ray = self._ray
        _picklable(fn, args, tasks)
        warm_world_kernels(warm_ups=False)
        shared = ray.put((fn, args))  # sent once, not with every task
        pending: dict[Any, int] = {}
        queue = iter(enumerate(tasks))
        try:
            while True:
                while len(pending) < self.workers:  # at most `workers` tasks at once
                    nxt = next(queue, None)
                    if nxt is None:
                        break
                    pending[self._task.remote(shared, nxt[1])] = nxt[0]
                if not pending:
                    return
                ready, _ = ray.wait(list(pending), num_returns=1)
                ref = ready[0]
                yield pending.pop(ref), _ray_result(ray, ref)
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)


def _reachable(address: str, name: str, timeout_s: float = 5.0) -> None:
    """An error naming ``name`` unless a cluster's port answers at ``address`` (``HOST:PORT``;
    ``auto`` and ``ray://`` addresses are left to Ray): ``ray.init`` would wait for minutes."""
    if address == "auto" or address.startswith("ray://"):
        return
    host, sep, port = address.rpartition(":")
    bracketed = host.startswith("[") and host.endswith("]")  # [::1]:6379
    host = host[1:-1] if bracketed else host
    if not sep or not host or not port.isdigit() or (":" in host and not bracketed):
        raise ValueError(f"{name}: got {address!r}; expected HOST:PORT (as `ray start "
                         "--head` prints it; [HOST]:PORT for IPv6), auto, or ray://HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as err:
        raise ValueError(f"{name}: got {address!r}; no Ray cluster answers there "
                         f"({err.strerror or err})") from None


def _call(shared: tuple[Callable[..., Any], tuple[Any, ...]], task: Any) -> Any:
    fn, args = shared
    return fn(task, *args)


def _ray_result(ray: Any, ref: Any) -> Any:
    from ray import exceptions as rex

    try:
        return ray.get(ref)
    except rex.RayTaskError as err:  # the task's own exception, as a process pool gives it
        cause = err.cause
        if isinstance(cause, BaseException):
            raise cause from None
        raise
    except rex.RayError as err:  # a worker, a node or an object lost on the way
        raise WorkerError(f"a Ray worker died before it finished ({type(err).__name__}: "
                          f"{err}); run again, with fewer --workers") from None


def executor(name: str, workers: int | None = None, address: str | None = None) -> Shards:
    """The executor ``--executor name`` means: ``local`` (processes on this machine; default
    workers :func:`default_workers`) or ``ray`` (:class:`RayShards`)."""
    if name == "local":
        if address is not None:
            raise ValueError("--ray-address: only with --executor ray")
        return Shards(default_workers() if workers is None else workers)
    if name == "ray":
        if address is not None and not address.strip():
            raise ValueError(f"--ray-address: got {address!r}; expected HOST:PORT (as `ray "
                             "start --head` prints it), auto, or ray://HOST:PORT")
        return RayShards(address, workers)
    raise ValueError(f"--executor: got {name!r}; expected local or ray")


def _picklable(fn: Callable[..., Any], args: tuple[Any, ...], tasks: Sequence[Any]) -> None:
    """An error naming what cannot be sent to a worker: the function, its arguments or a
    task (every task: a pool pickles them later, in a thread, where an error is no message)."""
    try:
        pickle.dumps((fn, args))
    except Exception as err:  # pickling raises several types (PicklingError, TypeError)
        raise ValueError(f"workers: {getattr(fn, '__name__', fn)} or its arguments cannot "
                         f"be sent to a worker process ({err}); give a strategy name, a "
                         "StrategySpec or another factory that pickles (RacconFactory), "
                         "not a lambda or a local function") from None
    for i, task in enumerate(tasks):
        try:
            pickle.Pickler(_Discard(), pickle.HIGHEST_PROTOCOL).dump(task)
        except Exception as err:
            raise ValueError(f"workers: task {i} of {len(tasks)} for "
                             f"{getattr(fn, '__name__', fn)} cannot be sent to a worker "
                             f"process ({err})") from None


#: the thread pools of the numerical libraries a worker loads (numpy's BLAS, torch's OpenMP):
#: one thread each, since the workers already fill the cores. Left to spin, the BLAS threads
#: of two workers took each other's core: fitting the two Predictors at once took 77 s
#: against 60 s with one thread each (and 91 s one after the other)
WORKER_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


_thread_holders = 0  # local pools open now
_threads_set: list[str] = []  # the variables the first of them set (the user set the others)


def _hold_threads() -> None:
    """Set :data:`WORKER_THREAD_VARS` to 1 where the user has not set them, while any local
    pool is open (this process's environment, which a library loaded meanwhile reads too:
    torch imported then starts with one thread)."""
    global _thread_holders
    if _thread_holders == 0:
        _threads_set[:] = [v for v in WORKER_THREAD_VARS if v not in os.environ]
        for var in _threads_set:
            os.environ[var] = "1"
    _thread_holders += 1


def _release_threads() -> None:
    """The environment as it was, once the last local pool has closed."""
    global _thread_holders
    _thread_holders = max(0, _thread_holders - 1)
    if _thread_holders == 0:
        for var in _threads_set:
            os.environ.pop(var, None)
        _threads_set.clear()


_warmed = False
#: other packages' kernel warm-ups, as ``"module:function"`` (the on-board step's registers
#: itself when RACCON's strategies are loaded: the world never imports the on-board code)
_warm_ups: list[str] = []
_warmed_ups: set[str] = set()


def register_warm_up(name: str) -> None:
    """Have :func:`warm_world_kernels` also run ``name`` (``"module:function"``, a function
    of no arguments that compiles or loads a package's kernels), in a process of its own."""
    if name.count(":") != 1:
        raise ValueError(f"warm-up: got {name!r}; expected 'module:function'")
    if name not in _warm_ups:
        _warm_ups.append(name)


def _run_warm_ups(names: list[str]) -> None:
    for name in names:
        module, fn = name.split(":")
        getattr(importlib.import_module(module), fn)()


def warm_world_kernels(warm_ups: bool = True) -> None:
    """Compile the world's engine here, once, before workers start: on a cold numba cache
    (the first run after an install or a change) it compiles in this process and every
    worker then loads it from the on-disk cache, instead of each worker compiling its own
    (15 s each here); on a warm cache it loads in well under a second. The registered
    warm-ups (:func:`register_warm_up`: the on-board step's, 23 s cold) run meanwhile in a
    process of their own, waited for (up to :data:`WARM_UP_WAIT_S`) before this returns;
    one that fails or hangs leaves its kernels to the workers, as before. ``warm_ups=False``
    (a Ray driver) runs the engine's alone. Workers on other machines of a Ray cluster
    compile theirs once per node's cache."""
    global _warmed
    # (not for Ray's driver: a spawned process re-imports the main script, which a Ray
    # driver, unlike a local pool's, has not had to guard with ``if __name__ == ...``)
    pending = [n for n in _warm_ups if n not in _warmed_ups] if warm_ups else []
    if _warmed and not pending:
        return
    side = None
    if pending:
        try:
            side = multiprocessing.get_context("spawn").Process(
                target=_run_warm_ups, args=(pending,), daemon=True)
            side.start()
        except Exception:  # (a daemonic process may not start one): left to the workers
            side = None
    ok = False
    try:
        if not _warmed:
            from raccon.world.environments import ENVIRONMENTS
            from raccon.world.simulation import Scenario, simulate
            from raccon.world.strategies import NaiveCacc

            env = next(iter(ENVIRONMENTS.values()))
            simulate([Scenario(env)], NaiveCacc(), None, 0.05)  # the one kernel, both paths
            _warmed = True
        ok = True
    finally:
        if side is not None:
            if ok:
                side.join(WARM_UP_WAIT_S)
            if side.is_alive():  # an error here, or a warm-up that hangs: not waited for
                side.terminate()
        _warmed_ups.update(pending)  # tried once; one that failed leaves its kernels to
        # the workers, as without it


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
