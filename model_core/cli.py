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
    OSError (a path), ModelLoadError (a models folder), ModuleNotFoundError (an optional dependency this environment
    lacks, e.g. open3d for the scanners); imported here only, so that this module stays light."""
    from model_core.pipelines.manifest import ModelLoadError

    return isinstance(e, ValueError | OSError | ModelLoadError | ModuleNotFoundError)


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


def _process_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists on this machine (one of another user's counts as alive)."""
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True


def _remove_stale_temporaries(path: Path) -> None:
    """Remove the ``.name.<pid>.<hex>.tmp`` files that killed writers of ``path`` left beside it: those whose
    process is gone. A live writer's file is left alone, so two runs writing one file never delete each other's."""
    for tmp in path.parent.glob(f".{path.name}.*.tmp"):
        pid = tmp.name[len(path.name) + 2 :].split(".")[0]
        if pid.isdigit() and int(pid) != os.getpid() and not _process_alive(int(pid)):
            tmp.unlink(missing_ok=True)


def write_atomic(path: str | os.PathLike[str], text: str) -> None:
    """``text`` into ``path`` by way of a temporary file beside it, renamed into place: an interrupted run leaves
    the old file or the new one, never a truncated one. A killed run also leaves its ``.name.<pid>.<hex>.tmp``; the
    next write of ``path`` removes it (and any other whose process is gone)."""
    import secrets

    path = Path(path)
    _remove_stale_temporaries(path)  # (an empty glob when the folder does not exist: open() below says so)
    # a name of its own per writer (two runs writing one manifest never share a temporary file), created with the
    # usual permissions (0o666 less the umask; mkstemp's would be 0o600)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), "w") as f:
            f.write(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_report(out: str | os.PathLike[str], result: Any, markdown: str | None = None, **json_args: Any) -> None:
    """An evaluation's ``out.json`` (``json.dumps(result, **json_args)``) and, given ``markdown``, ``out.md``:
    both rendered before either is written, each written atomically, the folder created."""
    import json

    out = Path(out)
    text = json.dumps(result, **json_args)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out.with_suffix(".json"), text)
    if markdown is not None:
        write_atomic(out.with_suffix(".md"), markdown)
