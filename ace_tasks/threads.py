"""A context manager for torch's intra-op thread count.

Tiny models (the LPM, batch-of-one encoding while exploring) run many small operations;
with more than one thread each operation pays a synchronisation cost, and on a shared,
busy machine the threads spin against each other. Measured on the 2-core machine while
another training ran: 60 LPM epochs took 40.7 s with 2 threads and 0.53 s with 1.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` intra-op threads, then restore the previous count."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
