"""What the ``python -m`` commands of model_core and export share: a bad argument, a missing or unreadable file, a
folder that cannot be written or a model that does not load is one line on stderr and exit status 1, never a
traceback (``PCS_LOG_LEVEL=DEBUG`` shows the traceback). Anything else is a bug and keeps its traceback."""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any


def _expected(e: Exception) -> bool:
    """Whether ``e`` is what the library raises for a caller's mistake: ValueError (an argument, a file's content),
    OSError (a path), ModelLoadError (a models folder); imported here only, so that this module stays light."""
    from model_core.pipelines.completion import ModelLoadError

    return isinstance(e, ValueError | OSError | ModelLoadError)


def one_line_errors(prog: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorate a ``main(argv)``: an expected error becomes ``<prog>: error: <message>`` and exit status 1."""

    def wrap(main: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(main)
        def run(argv: list[str] | None = None) -> Any:
            try:
                return main(argv)
            except Exception as e:
                if not _expected(e) or os.environ.get("PCS_LOG_LEVEL", "").upper() == "DEBUG":
                    raise
                print(f"{prog}: error: {e}", file=sys.stderr)
                raise SystemExit(1) from None

        return run

    return wrap


def check_writable_folder(path: str | os.PathLike[str], name: str) -> Path:
    """``path`` as a Path if it is a folder this process can write, or can create (its nearest existing ancestor
    is a writable folder); ValueError naming ``name`` otherwise. Checked before long work, not after it."""
    out = Path(path)
    probe = out
    try:
        while not probe.exists() and probe.parent != probe:
            probe = probe.parent
        is_dir = probe.is_dir()
    except PermissionError:  # a folder on the way that cannot be entered
        raise ValueError(f"{name}: {out}: cannot write there (permission denied)") from None
    if not is_dir:
        raise ValueError(f"{name}: {out}: {probe} is a file; expected a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ValueError(f"{name}: {out}: cannot write in {probe} (permission denied)")
    return out
