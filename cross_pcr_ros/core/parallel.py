"""A small shared thread pool for the numpy-heavy loops of one registration.

Most of a registration's time is spent in numpy and KD-tree calls on arrays of thousands of
rows, which release the GIL, so independent chunks of work (row blocks of a descriptor table,
column blocks of a consistency matrix) run side by side on threads. Results never depend on the
number of threads of this pool: every caller splits its work into the same chunks and combines
them in the same order. The BLAS library's own threads are another matter: OpenBLAS sums a
matrix product in an order that depends on its thread count (``OPENBLAS_NUM_THREADS``, by
default the machine's cores). The second-order counts, whose scores tie exactly in real
arithmetic (inliers consistent with the same keys), are summed exactly
(:func:`~cross_pcr_ros.core.matching.exact_mixer`), so their ties do not follow it; other sums
(an ICP's normal equations) still round in its order in their last bits: pin the BLAS threads
for bit-identical reruns across machines.

The pool has :func:`max_threads` workers: the count given to :func:`set_max_threads` (the
node's ``ros.threads``), else the ``CROSS_PCR_THREADS`` environment variable when set (``1`` =
everything on the calling thread), else the number of CPUs the process may use, at most 8.
Work submitted from inside a pool thread runs on that thread (no nested pools, no deadlock).

More threads are not always faster: in a process whose other threads need the CPU and the GIL
as well (a ROS node's executor taking in 30 clouds a second), the blocks compete with them.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import Future, ThreadPoolExecutor, wait
from typing import Callable, Iterable, TypeVar

from .errors import ConfigError

T = TypeVar('T')
R = TypeVar('R')

#: Upper bound of the default thread count (more rarely pays off for arrays of this size).
DEFAULT_MAX_THREADS = 8

_lock = threading.Lock()
_pool: ThreadPoolExecutor | None = None
_pool_threads = 0


def _forget_pool_after_fork() -> None:
    """In a forked child (a torch DataLoader worker): the parent's pool came along without its
    threads, so work handed to it would wait forever; the child starts a pool of its own (and
    a lock no parent thread holds)."""
    global _lock, _pool, _pool_threads
    _lock, _pool, _pool_threads = threading.Lock(), None, 0


if hasattr(os, 'register_at_fork'):
    os.register_at_fork(after_in_child=_forget_pool_after_fork)
_inside = threading.local()
_override: int | None = None


def set_max_threads(count: int | None) -> None:
    """Fix the pool's size for this process (``None``: back to the environment and CPUs).

    :raises ConfigError: when ``count`` is not a positive integer or ``None``.
    """
    global _override
    if count is not None and (isinstance(count, bool) or not isinstance(count, int)
                              or count < 1):
        raise ConfigError(f'thread count must be a positive integer or None, got {count!r}')
    _override = count


def thread_override() -> int | None:
    """The count :func:`set_max_threads` fixed, or None (to put it back after a change)."""
    return _override


def max_threads() -> int:
    """Worker threads of the pool: :func:`set_max_threads`, ``CROSS_PCR_THREADS``, or the CPUs.

    :raises ConfigError: when ``CROSS_PCR_THREADS`` is set but not a positive integer.
    """
    if _override is not None:
        return _override
    value = os.environ.get('CROSS_PCR_THREADS', '').strip()
    if value:
        try:
            count = int(value)
        except ValueError:
            count = 0
        if count < 1:
            raise ConfigError(f'CROSS_PCR_THREADS must be a positive integer, got {value!r}')
        return count
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(DEFAULT_MAX_THREADS, cpus))


def spare_threads() -> int:
    """Threads a caller may spread work over now: 1 inside a pool thread (work given to the
    pool from there runs on that thread), else :func:`max_threads`."""
    return 1 if getattr(_inside, 'active', False) else max_threads()


def thread_map(function: Callable[[T], R], items: Iterable[T]) -> list[R]:
    """``[function(x) for x in items]``, the calls spread over the pool's threads.

    Exceptions propagate as from the plain loop (the first failing item's, in order).
    """
    items = list(items)
    threads = spare_threads()
    if threads == 1 or len(items) < 2:
        return [function(x) for x in items]
    futures = [_submit(threads, lambda x=x: function(x)) for x in items]
    # Every item ends before the call returns or raises: no work of this call runs on after it.
    wait(futures)
    return [future.result() for future in futures]


def submit(function: Callable[..., R], *args: object, **kwargs: object) -> 'Future[R]':
    """``function(*args, **kwargs)`` started on a pool thread, for the caller to go on beside it.

    With one thread, or from inside a pool thread, it runs at once on the calling thread and
    the returned future is already done (its exception, if any, comes from ``result()`` as
    in the other case). Work the call gives to :func:`thread_map` runs on its own thread.
    Use it for a few independent stages whose inputs are ready (a second core would
    otherwise idle through the caller's single-threaded parts).
    """
    threads = spare_threads()
    if threads == 1:
        future: Future[R] = Future()
        try:
            future.set_result(function(*args, **kwargs))
        except Exception as exc:  # handed to the caller by result(), as from a thread
            future.set_exception(exc)
        return future
    return _submit(threads, lambda: function(*args, **kwargs))


def _submit(threads: int, call: Callable[[], R]) -> 'Future[R]':
    # Under the lock: a resize from another thread cannot shut the pool down between finding
    # it and handing it the work.
    with _lock:
        return _executor(threads).submit(_run_inside, call)


def _run_inside(call: Callable[[], R]) -> R:
    _inside.active = True
    try:
        return call()
    finally:
        _inside.active = False


def _executor(threads: int) -> ThreadPoolExecutor:
    """The pool of ``threads`` workers (a new one when the size changed); call under
    ``_lock``. A pool replaced here finishes the work it was given."""
    global _pool, _pool_threads
    if _pool is None or _pool_threads != threads:
        if _pool is not None:
            _pool.shutdown(wait=False)
        _pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix='cross_pcr')
        _pool_threads = threads
    return _pool
