"""One intra-op thread for the matchers' light tensor work.

Every entry point sets ``OMP_WAIT_POLICY=PASSIVE`` (``scripts/_runtime_env.py``): spin-waiting
OpenMP threads made matches 2-15x slower whenever another process held a core. With passive threads
every parallel operation pays for waking the other thread, which costs more than the work in the
matchers' hundreds of small element-wise steps per match (window sums, normalisation, fusion, peaks:
three such operations on a 16-channel 129 x 129 float64 map took 626 us on 2 threads and 237 us on
one). Those steps run on one thread; the heavy ones (the backbone, FFTs, the products of spectra)
keep the caller's thread count.
"""

from contextlib import contextmanager

import torch


@contextmanager
def one_thread():
    """Run the block (or, as ``@one_thread()``, the function) on one intra-op thread, then restore the
    caller's count. Nesting is safe; the count is per process, so threads running torch work beside
    the matcher see it too."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
