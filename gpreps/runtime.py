"""Process-wide torch settings, set and restored in one place."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Temporarily set torch's intra-op thread count (``None`` or the current count: leave it).

    Results repeat exactly only for the same thread count (round-off differs), which is why
    runs pin it (``trainer.num_threads``) and a GP fit may pin its own (``num_threads``).
    """
    old = torch.get_num_threads()
    if n is None or int(n) == old:
        yield
        return
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)
