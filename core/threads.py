"""The threads a stage may use for numpy and scipy work that releases the GIL (large ufuncs,
ndimage filters, Embree ray casts): as many as torch may use, which is the one setting a
process's thread budget lives in (``scan2cad train --threads``, each batch-conversion
worker's share)."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable, TypeVar

T = TypeVar("T")
R = TypeVar("R")


def thread_count() -> int:
    import torch

    return max(1, torch.get_num_threads())


def map_in_threads(function: Callable[[T], R], items: Iterable[T]) -> list[R]:
    """``[function(item) for item in items]``, in order, spread over :func:`thread_count` threads."""
    items = list(items)
    workers = min(thread_count(), len(items))
    if workers <= 1:
        return [function(item) for item in items]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(function, items))


def imap_in_threads(function: Callable[[T], R], items: Iterable[T]):
    """``function(item)`` for each item, yielded in order, with at most :func:`thread_count`
    of them running or waiting at a time (a bounded look-ahead, where all results at once
    would not fit in memory)."""
    items = list(items)
    ahead = thread_count()
    with ThreadPoolExecutor(max_workers=ahead) as pool:
        pending = [pool.submit(function, item) for item in items[:ahead]]
        for nxt in items[ahead:] + [None] * min(ahead, len(items)):
            result = pending.pop(0).result()
            if nxt is not None:
                pending.append(pool.submit(function, nxt))
            yield result
