"""One place that sets how many threads a training or evaluation process computes with.

Both torch and numpy's OpenBLAS start one thread per core. On two shared cores their thread
hand-offs cost far more than the small matmuls they split: a 16-row LL forward in numpy took
7.7 ms with OpenBLAS's default threads against 0.31 ms with one, torch's 1.0 against 0.5 ms
(measured side by side on a loaded 2-vCPU AMD EPYC). So trainers and evaluation pin both.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from threadpoolctl import threadpool_limits


def set_threads(n: int) -> None:
    """Pin torch and the BLAS numpy uses to ``n`` threads for the rest of the process."""
    torch.set_num_threads(n)
    threadpool_limits(limits=n, user_api="blas")


@contextlib.contextmanager
def threads(n: int) -> Iterator[None]:
    """:func:`set_threads` for the ``with`` block only."""
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        with threadpool_limits(limits=n, user_api="blas"):
            yield
    finally:
        torch.set_num_threads(previous)
