"""Chunk-level parallelism for the gather-heavy stages (cost volume, Gauss-Newton).

Those stages are many small element-wise operations on cache-sized chunks. Splitting each one
over OpenMP threads costs a barrier per operation, which turns into seconds when the machine is
busy and a thread is descheduled. Instead the chunks are shared out among worker threads that
each run their operations single-threaded: no barriers, and the same results in the same order.
Only for inference (autograd graphs are built sequentially).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence, TypeVar

import torch

T = TypeVar("T")
R = TypeVar("R")


_LOCK = threading.Lock()
_ACTIVE = 0          # map_chunks calls in flight (they may come from several threads)
_SAVED_THREADS = 1


@contextlib.contextmanager
def _single_threaded_ops():
    """torch intra-op threads = 1 while any map_chunks call runs; restored by the last one out."""
    global _ACTIVE, _SAVED_THREADS
    with _LOCK:
        if _ACTIVE == 0:
            _SAVED_THREADS = torch.get_num_threads()
            torch.set_num_threads(1)
        _ACTIVE += 1
    try:
        yield
    finally:
        with _LOCK:
            _ACTIVE -= 1
            if _ACTIVE == 0:
                torch.set_num_threads(_SAVED_THREADS)


def map_chunks(fn: Callable[[T], R], items: Sequence[T], workers: int | None = None) -> list[R]:
    """[fn(x) for x in items], shared out among ``workers`` threads (default: torch's thread count)
    when no gradients are recorded and the work is on the CPU; else sequential."""
    workers = (torch.get_num_threads() if _ACTIVE == 0 else _SAVED_THREADS) if workers is None else workers
    in_worker = threading.current_thread().name.startswith(_PREFIX)   # nested: no waiting on our own pool
    if workers <= 1 or len(items) < 2 or torch.is_grad_enabled() or in_worker:
        return [fn(x) for x in items]
    inference = torch.is_inference_mode_enabled()

    def run(x):
        with torch.inference_mode(inference), torch.no_grad():
            return fn(x)

    with _single_threaded_ops():
        return list(_pool(workers).map(run, items))


_POOLS: dict[int, ThreadPoolExecutor] = {}
_PREFIX = "fastmvs-chunks"


def _pool(workers: int) -> ThreadPoolExecutor:
    """One persistent pool per size: the same few threads (and their malloc arenas) every call."""
    with _LOCK:
        if workers not in _POOLS:
            _POOLS[workers] = ThreadPoolExecutor(workers, thread_name_prefix=_PREFIX)
        return _POOLS[workers]


_LIBC = None


def release_free_memory() -> None:
    """Hand memory that malloc keeps after frees (in every thread's arena) back to the system
    (glibc's malloc_trim; a no-op elsewhere). Called between stages it keeps the peak RSS down:
    the worker threads' arenas otherwise hold on to their chunk buffers."""
    global _LIBC
    if _LIBC is None:
        try:
            _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _LIBC = False
    if _LIBC:
        _LIBC.malloc_trim(0)
