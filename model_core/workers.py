"""Worker processes for the data engine and the evaluation: spawned, never forked.

A forked child inherits the parent's memory but not its threads: if the parent has started torch's, ONNX Runtime's or
OpenMP's thread pools (a test suite, an evaluation that runs the pipeline while workers score), a lock held by one of
those threads stays held in the child forever and the child can hang on its first parallel operation. Spawned
workers start a fresh interpreter and import what they need, which costs ~1-2 s each and is always safe.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from multiprocessing import get_context
from typing import Any


@contextmanager
def worker_map(workers: int) -> Iterator[Callable[[Callable[[Any], Any], Iterable[Any]], Iterator[Any]]]:
    """``with worker_map(n) as imap: for out in imap(fn, items): ...`` -- results in order; ``fn`` must be a
    module-level function (it is pickled by name). ``workers`` 1 runs in this process, with no pool at all."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: expected an int >= 1, got {workers!r}")
    if workers == 1:
        yield map
        return
    with get_context("spawn").Pool(workers) as pool:
        yield pool.imap
