"""Worker processes for the data engine and the evaluation: spawned, never forked.

A forked child inherits the parent's memory but not its threads: if the parent has started torch's, ONNX Runtime's or
OpenMP's thread pools (a test suite, an evaluation that runs the pipeline while workers score), a lock held by one of
those threads stays held in the child forever and the child can hang on its first parallel operation. Spawned
workers start a fresh interpreter and import what they need, which costs ~1-2 s each and is always safe.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from multiprocessing import get_context
from typing import Any


def max_workers() -> int:
    """The most worker processes ``worker_map`` starts: 4 per CPU of this machine, and at least 8 (the work is
    CPU-bound and every spawned worker imports numpy, trimesh and Open3D afresh, so far more processes than CPUs
    only cost memory; the floor keeps a command that asks for 2 working on a 1-CPU machine)."""
    return max(8, 4 * (os.cpu_count() or 1))


def check_workers(workers: Any) -> int:
    """``workers`` as an int, raising ``ValueError`` unless it is an int in ``[1, max_workers()]``."""
    cap = max_workers()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: expected an int >= 1, got {workers!r}")
    if workers > cap:
        raise ValueError(f"workers: expected an int in [1, {cap}] (4 per CPU of this machine), got {workers}")
    return workers


@contextmanager
def worker_map(workers: int) -> Iterator[Callable[[Callable[[Any], Any], Iterable[Any]], Iterator[Any]]]:
    """``with worker_map(n) as imap: for out in imap(fn, items): ...`` -- results in order; ``fn`` must be a
    module-level function (it is pickled by name). ``workers`` 1 runs in this process, with no pool at all;
    at most ``max_workers()`` (``ValueError`` beyond it, before any process starts)."""
    check_workers(workers)
    if workers == 1:
        yield map
        return
    with get_context("spawn").Pool(workers) as pool:
        yield pool.imap
