"""Threads for the matchers' tensor work: one intra-op thread for light steps, and independent
steps shared out between threads.

Every entry point sets ``OMP_WAIT_POLICY=PASSIVE`` (``scripts/_runtime_env.py``): spin-waiting
OpenMP threads made matches 2-15x slower whenever another process held a core. With passive threads
every parallel operation pays for waking the other thread, which costs more than the work in the
matchers' hundreds of small element-wise steps per match (window sums, normalisation, fusion, peaks:
three such operations on a 16-channel 129 x 129 float64 map took 626 us on 2 threads and 237 us on
one). Those steps run on one thread (``one_thread``); the heavy ones (the backbone, FFTs, the products
of spectra) keep the caller's thread count. Where a match has independent pieces (one per backbone
tap, one per band of the backbone's pass), ``map_on_threads`` runs them side by side instead, each on
its share of the threads (one each on 2 cores): one wake-up per piece rather than one per operation.
"""

import threading
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import TypeVar

import torch

Item, Result = TypeVar("Item"), TypeVar("Result")
_workers: ThreadPoolExecutor | None = None
_workers_lock = threading.Lock()


@contextmanager
def intra_op_threads(count: int):
    """Run the block (or, as ``@intra_op_threads(n)()``, the function) on ``count`` intra-op threads, then
    restore the caller's count. Nesting is safe; the count is per process, so threads running torch work
    beside the matcher see it too."""
    threads = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def one_thread():
    """``intra_op_threads(1)``, as a block or, as ``@one_thread()``, a function."""
    return intra_op_threads(1)


def map_on_threads(fn: Callable[[Item], Result], items: Iterable[Item]) -> list[Result]:
    """``[fn(item) for item in items]``, the items taken in turn by this thread and, with torch set to
    n >= 2 intra-op threads, by pooled worker threads: k = min(n, len(items)) threads in all, each on
    n // k intra-op threads (one each on 2 cores) and in the caller's inference mode. ``fn`` must not
    depend on the other items' calls; each result is the one the loop would give (the same operations
    on the same tensors), only the timing differs. An error in any call stops the others taking items
    and is raised once every thread has stopped. With one intra-op thread it is that loop."""
    items = list(items)
    threads = torch.get_num_threads()
    takers = min(threads, len(items))
    if takers < 2:
        return [fn(item) for item in items]
    results: list = [None] * len(items)
    pending = iter(enumerate(items))
    lock, failed, inference = threading.Lock(), threading.Event(), torch.is_inference_mode_enabled()

    def take_turns() -> None:
        with torch.inference_mode(inference), intra_op_threads(threads // takers):
            while not failed.is_set():
                with lock:
                    index, item = next(pending, (None, None))
                if index is None:
                    return
                try:
                    results[index] = fn(item)
                except BaseException:
                    failed.set()  # the others take no more items
                    raise

    turns = [_pool().submit(take_turns) for _ in range(takers - 1)]
    try:
        take_turns()
    finally:
        errors = [turn.exception() for turn in turns]  # waits: nothing runs on once this returns or raises
    for error in errors:
        if error is not None:
            raise error
    return results


def _pool() -> ThreadPoolExecutor:
    """The process's worker threads for ``map_on_threads``, made on first use: one fewer than torch's
    intra-op threads then (at least one)."""
    global _workers
    with _workers_lock:
        if _workers is None:
            _workers = ThreadPoolExecutor(max(1, torch.get_num_threads() - 1), thread_name_prefix="match")
        return _workers
