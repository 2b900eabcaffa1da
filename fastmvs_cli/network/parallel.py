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
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence, TypeVar

import torch

T = TypeVar("T")
R = TypeVar("R")


@contextlib.contextmanager
def _intra_op_threads(n: int):
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def map_chunks(fn: Callable[[T], R], items: Sequence[T], workers: int | None = None) -> list[R]:
    """[fn(x) for x in items], shared out among ``workers`` threads (default: torch's thread count)
    when no gradients are recorded and the work is on the CPU; else sequential."""
    workers = torch.get_num_threads() if workers is None else workers
    if workers <= 1 or len(items) < 2 or torch.is_grad_enabled():
        return [fn(x) for x in items]
    inference = torch.is_inference_mode_enabled()

    def run(x):
        with torch.inference_mode(inference), torch.no_grad():
            return fn(x)

    with _intra_op_threads(1):
        return list(_pool(workers).map(run, items))


_POOLS: dict[int, ThreadPoolExecutor] = {}


def _pool(workers: int) -> ThreadPoolExecutor:
    """One persistent pool per size: the same few threads (and their malloc arenas) every call."""
    if workers not in _POOLS:
        _POOLS[workers] = ThreadPoolExecutor(workers, thread_name_prefix="fastmvs-chunks")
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
