"""``pcserve``: complete a file offline, run the server, list the models.

    pcserve complete scan.ply -o done.ply [--box cx,cy,cz,l,w,h,yaw | box.json] [--model s2unet] [--num-points 16384]
    pcserve serve [--host 0.0.0.0] [--port 8000]
    pcserve models [--json]

``complete`` runs the same ``CompletionPipeline`` as the server (settings from ``PCS_*`` too); the input format comes
from the file name (.ply .pcd .npy .bin .xyz .txt .csv), the output format from ``-o`` (.ply .pcd .npy .xyz .txt).

Every failure is one line on stderr, ``pcserve <command>: <what was wrong and what was expected>``, never a
traceback (``PCS_LOG_LEVEL=DEBUG`` shows the traceback of an unexpected one). Exit status: 0 done; 1 the input,
the box, the models, the settings or the completion failed (``models``: a file is missing or does not match its
sha256); 2 the command line does not parse (an unknown option, a count or port that is not a whole number in its
range) or ``-o`` names a format the CLI cannot write; 130 Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import sys
import tempfile
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from service.errors import ServiceError
from service.settings import Settings, SettingsError, from_env

OUTPUTS = (".ply", ".pcd", ".npy", ".xyz", ".txt")
INPUTS = (".ply", ".pcd", ".npy", ".bin", ".xyz", ".txt", ".csv")
BOX_FIELDS = ("cx", "cy", "cz", "l", "w", "h", "yaw")
MAX_THREADS = 256  # as PCS_THREADS


class CliError(Exception):
    """A failure the CLI reports as one line; ``code`` is the exit status."""

    def __init__(self, message: str, code: int = 1) -> None:
        super().__init__(message)
        self.code = code


class _Parser(argparse.ArgumentParser):
    """argparse with its errors on one line (argparse prints the whole usage first)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


# ------------------------------------------------------------------------------------------ argument types


def _integer(text: str, low: int, high: int | None, what: str) -> int:
    bound = f"from {low} to {high}" if high is not None else f">= {low}"
    try:
        value = int(text.strip(), 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, a whole number {bound}, got {text!r}") from None
    if value < low or (high is not None and value > high):
        raise argparse.ArgumentTypeError(f"expected {what}, a whole number {bound}, got {value}")
    return value


def _num_points(text: str) -> int:
    return _integer(text, 1, None, "the number of output points")


def _threads(text: str) -> int:
    return _integer(text, 1, MAX_THREADS, "ONNX Runtime threads")


def _port(text: str) -> int:
    return _integer(text, 1, 65535, "a TCP port")


def _host(text: str) -> str:
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a bind address (e.g. 127.0.0.1 or 0.0.0.0), got ''")
    return text.strip()


def _box(text: str) -> Any:
    """``--box`` -> Box3D: seven comma-separated numbers, a JSON object ``{"center", "size", "yaw"}`` (as
    ``/complete`` takes it), or a ``.json`` file holding one (``python -m model_core.synth examples`` writes
    ``car_box.json``); CliError naming the value that is not a finite number or the file that cannot be read."""
    from service.codecs import parse_box_json, parse_box_query

    if text.strip().lower().endswith(".json"):
        path = Path(text.strip())
        try:
            return parse_box_json(path.read_bytes())
        except OSError as e:
            raise CliError(f"--box: cannot read {path} ({e.strerror or e}); expected a JSON file with the box "
                           '{"center": [x, y, z], "size": [l, w, h], "yaw": rad}') from None
    if text.lstrip().startswith("{"):
        return parse_box_json(text)
    parts = [p.strip() for p in text.split(",")]
    if len(parts) == len(BOX_FIELDS):
        for field, part in zip(BOX_FIELDS, parts, strict=True):
            try:
                value = float(part)
            except ValueError:
                raise CliError(f"--box: {field} is {part!r}; expected 7 comma-separated numbers "
                               f"{','.join(BOX_FIELDS)}") from None
            if not np.isfinite(value):
                raise CliError(f"--box: {field} is {part!r}; expected finite numbers {','.join(BOX_FIELDS)}")
    return parse_box_query(text)  # the count, and the sizes the pipeline accepts


def _join_negative_box(argv: list[str]) -> list[str]:
    """``--box -3,1,...`` as ``--box=-3,1,...`` (argparse takes a value starting with '-' for an option)."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] == "--box" and i + 1 < len(argv) and re.match(r"-[\d.]", argv[i + 1]):
            out.append(f"--box={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


# ----------------------------------------------------------------------------------------------- settings


def _settings() -> Settings:
    try:
        return from_env()
    except SettingsError as e:  # names each variable, never the API key's value
        raise CliError(str(e)) from None


# ------------------------------------------------------------------------------------------------- models


def _manifest(folder: Path, source: str) -> dict[str, dict[str, Any]]:
    """The ``models`` of ``folder``'s manifest.json, its structure checked (``read_manifest``); CliError naming what
    is wrong. ``source`` says where the folder came from (for the message)."""
    from model_core.pipelines.manifest import MANIFEST, ModelLoadError, read_manifest

    hint = f"expected {source} to name the folder holding {MANIFEST} and the .onnx files"
    if not folder.exists():
        raise CliError(f"models: the folder {folder} does not exist ({hint})")
    if not folder.is_dir():
        raise CliError(f"models: {folder} is not a folder ({hint})")
    try:
        return read_manifest(folder)["models"]
    except ModelLoadError as e:
        raise CliError(f"{e} ({hint})") from e


def _file_state(folder: Path, entry: dict[str, Any]) -> str:
    """"ok", "missing" or "sha256 mismatch" for the file of manifest ``entry``."""
    from model_core.pipelines.manifest import sha256_file

    path = folder / entry["file"]
    if not path.is_file():
        return "missing"
    return "ok" if sha256_file(path) == entry["sha256"] else "sha256 mismatch"


def _models_folder(models_dir: str | None, settings: Settings) -> tuple[Path, str]:
    """The models folder and where it came from: ``--models-dir``, else PCS_MODEL_DIR (or its default)."""
    if models_dir is not None:
        return Path(models_dir), "--models-dir"
    return Path(settings.model_dir), "PCS_MODEL_DIR" if "PCS_MODEL_DIR" in os.environ else "PCS_MODEL_DIR (default)"


# ------------------------------------------------------------------------------------------------ complete


def _check_input(path: Path) -> None:
    if not path.exists():
        raise CliError(f"input {path}: no such file")
    if path.is_dir():
        raise CliError(f"input {path}: is a folder; expected a point-cloud file ({' '.join(INPUTS)})")
    if path.suffix.lower() not in INPUTS:
        raise CliError(f"input {path}: unsupported format {path.suffix or '(no extension)'!r}; expected one of "
                       f"{' '.join(INPUTS)}")
    if not os.access(path, os.R_OK):
        raise CliError(f"input {path}: cannot be read (permission denied)")


def _check_output(text: str) -> Path:
    """The ``-o`` path, checked before any work is done."""
    try:
        return _check_output_path(text)
    except PermissionError:  # a folder on the way this process cannot enter (Path.is_dir raises for it)
        raise CliError(f"-o {text}: cannot write there (permission denied)") from None


def _check_output_path(text: str) -> Path:
    out = Path(text)
    if text.endswith(("/", os.sep)) or out.is_dir():
        raise CliError(f"-o {text}: names a folder; expected a file name ending in one of {' '.join(OUTPUTS)}")
    if out.suffix.lower() not in OUTPUTS:
        what = f"cannot write {out.suffix!r} files" if out.suffix else "has no extension"
        raise CliError(f"-o {text}: {what}; expected a file name ending in one of {' '.join(OUTPUTS)}", code=2)
    parent = out.parent
    if not parent.exists():
        raise CliError(f"-o {text}: the folder {parent} does not exist")
    if not parent.is_dir():
        raise CliError(f"-o {text}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise CliError(f"-o {text}: cannot write there (permission denied)")
    return out


def _write(path: Path, points: np.ndarray) -> None:
    """Write ``points`` to ``path`` in the format of its extension; through a temporary file in the same folder,
    so that a failure leaves no half-written file (and an existing one untouched)."""
    suffix = path.suffix.lower()
    points = np.ascontiguousarray(points, dtype=np.float32)
    tmp = ""
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            if suffix == ".ply":
                from model_core.data.ply import write_ply

                write_ply(f, points)
            elif suffix == ".pcd":
                from model_core.data.pcd import pcd_bytes

                f.write(pcd_bytes(points))
            elif suffix == ".npy":
                np.save(f, points, allow_pickle=False)
            else:
                np.savetxt(f, points, fmt="%.9g")  # 9 significant digits: float32 read back exactly
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it 0600; give it a plain file's mode
        os.replace(tmp, path)
    except BaseException as e:
        if tmp:
            Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError):
            raise CliError(f"-o {path}: cannot write it ({e.strerror or e})") from e
        raise


def _complete(args: argparse.Namespace, settings: Settings) -> int:
    from model_core.data.formats import load_points
    from model_core.pipelines.completion import CompletionPipeline, default_model
    from service.codecs import check_points

    out = _check_output(args.output)
    box = _box(args.box) if args.box is not None else None  # --box= (empty) is an error, not no box
    source = Path(args.input)
    _check_input(source)
    if out.exists() and os.path.samefile(source, out):
        raise CliError(f"-o {args.output}: is the input file; the completion would overwrite the scan it is made "
                       "from (choose another -o)")
    folder, where = _models_folder(args.models_dir, settings)
    models = _manifest(folder, where)
    completion = sorted(k for k, v in models.items() if v.get("task") == "completion")
    if not completion:
        raise CliError(f"models: no completion model in {folder}/manifest.json (expected an entry with "
                       f"\"task\": \"completion\")")
    if args.model is not None and args.model not in completion:
        raise CliError(f"--model {args.model!r}: expected one of {', '.join(completion)} (the completion models of "
                       f"{folder}/manifest.json)")
    try:  # as the server: --model, else PCS_DEFAULT_MODEL, else the pipeline's default
        name = args.model or default_model(completion, settings.default_model,
                                           f"completion models of {folder}/manifest.json")
    except ValueError as e:
        raise CliError(f"PCS_DEFAULT_MODEL: {e}") from e
    try:
        cloud = load_points(source)
    except PermissionError as e:
        raise CliError(f"input {source}: cannot be read ({e.strerror})") from e
    points = check_points(cloud.points, settings.max_points, name=f"input {source}")
    threads = args.threads if args.threads is not None else settings.threads
    pipeline = CompletionPipeline(folder, threads=threads, names=(name,))  # only the model that is used
    result = pipeline.complete(points, box=box, model=name, num_points=args.num_points)
    _write(out, result.points)
    print(json.dumps({"output": str(out), "num_points": len(result.points), "frame": result.frame,
                      "model": result.model, "version": result.version, "input_points": result.input_points,
                      "fidelity": result.fidelity, "timing_ms": {k: round(v, 2) for k, v in result.timing_ms.items()}}))
    return 0


# --------------------------------------------------------------------------------------------------- serve


def _check_listen(host: str, port: int, host_from: str = "--host") -> None:
    """CliError when ``host:port`` cannot be listened on (unknown address, port taken, no permission), before
    the models are loaded; uvicorn would only say so after."""
    where = f"{host}:{port}" if ":" not in host else f"[{host}]:{port}"
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as e:
        reason = e.strerror if isinstance(e, socket.gaierror) else str(e)
        raise CliError(f"{host_from} {host!r}: not an address to listen on ({reason}); expected e.g. 127.0.0.1 or "
                       f"0.0.0.0") from e
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does
        try:
            s.bind(address)
        except OSError as e:
            raise CliError(f"cannot listen on {where} ({e.strerror or e}); expected a free port on an address of "
                           f"this machine") from e


def _serve(args: argparse.Namespace, settings: Settings) -> int:
    import uvicorn

    host = args.host if args.host is not None else settings.host
    port = args.port if args.port is not None else settings.port
    folder, where = _models_folder(None, settings)
    models = _manifest(folder, where)
    if not any(v.get("task") == "completion" for v in models.values()):
        raise CliError(f"models: no completion model in {folder}/manifest.json")
    _check_listen(host, port, "--host" if args.host is not None else "PCS_HOST")
    app = _loaded_app(settings)
    uvicorn.run(app, host=host, port=port, access_log=False, log_level=settings.log_level.lower())
    return 0


def _loaded_app(settings: Settings) -> Any:
    """The service app with its models already loaded (each file's sha256 checked once, by the pipelines), the
    default model checked and every model warmed up, so that a missing, mismatched or unloadable model file, a
    PCS_DEFAULT_MODEL that is not loaded or a graph that fails its warm-up is one CliError line here, not a
    traceback from uvicorn's lifespan (which then has nothing left to warm up)."""
    from model_core.pipelines.completion import CompletionPipeline
    from model_core.pipelines.manifest import ModelLoadError
    from service.app import create_app
    from service.runtime import default_completion_model, default_scene, warm_up

    try:
        pipeline = CompletionPipeline(settings.model_dir, threads=settings.threads)
        scene = default_scene(settings)
        default_completion_model(settings, pipeline)
        if settings.warmup:
            warm_up(pipeline, scene)
    except ModelLoadError as e:
        raise CliError(f"models: {e}") from e
    return create_app(settings.model_copy(update={"warmup": False}), pipeline_factory=lambda _: pipeline,
                      scene_factory=lambda _: scene)


# -------------------------------------------------------------------------------------------------- models


def _models(args: argparse.Namespace, settings: Settings) -> int:
    folder, where = _models_folder(args.models_dir, settings)
    models = _manifest(folder, where)
    if not models:
        raise CliError(f"models: {folder}/manifest.json lists no models")
    rows = [{"name": name, "task": entry.get("task"), "version": str(entry.get("version")),
             "file": str(folder / entry["file"]), "sha256": entry["sha256"], "state": _file_state(folder, entry)}
            for name, entry in models.items()]
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            print(f"{r['name']:<10} {r['task'] or '-':<12} {r['version']:<14} {r['sha256'][:12]}  {r['state']:<16} "
                  f"{r['file']}")
    return 0 if all(r["state"] == "ok" for r in rows) else 1


# ---------------------------------------------------------------------------------------------------- main


def parser() -> argparse.ArgumentParser:
    p = _Parser(prog="pcserve", description="Point-cloud completion service")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    c = sub.add_parser("complete", help="complete one file offline with the served pipeline")
    c.add_argument("input", help="partial scan (.ply .pcd .npy .bin .xyz .txt .csv)")
    c.add_argument("-o", "--output", required=True, help=f"output file ({' '.join(OUTPUTS)})")
    c.add_argument("--box", help="cx,cy,cz,l,w,h,yaw, a JSON object {center, size, yaw} or a .json file holding "
                   "one: the input is in the sensor frame (else canonical)")
    c.add_argument("--model", help="s2unet (default, or PCS_DEFAULT_MODEL), s2unet_int8 or pcn")
    c.add_argument("--num-points", type=_num_points, default=16384,  # OUTPUT_POINTS, unimported: --help stays light
                   help="points in the output (default 16384)")
    c.add_argument("--models-dir", help="models folder (default PCS_MODEL_DIR or ./models)")
    c.add_argument("--threads", type=_threads, help=f"ONNX Runtime threads, 1 to {MAX_THREADS} (default PCS_THREADS)")
    s = sub.add_parser("serve", help="run the HTTP server (uvicorn service.app:app)")
    s.add_argument("--host", type=_host, help="bind address (default PCS_HOST or 127.0.0.1)")
    s.add_argument("--port", type=_port, help="port, 1 to 65535 (default PCS_PORT or 8000)")
    m = sub.add_parser("models", help="list the models of the manifest and check their sha256")
    m.add_argument("--models-dir", help="models folder (default PCS_MODEL_DIR or ./models)")
    m.add_argument("--json", action="store_true", help="print JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(_join_negative_box(list(sys.argv[1:] if argv is None else argv)))
    prefix = f"pcserve {args.command}"
    debug = os.environ.get("PCS_LOG_LEVEL", "").upper() == "DEBUG"
    try:
        settings = _settings()
        return {"complete": _complete, "serve": _serve, "models": _models}[args.command](args, settings)
    except CliError as e:
        print(f"{prefix}: {e}", file=sys.stderr)
        return e.code
    except (ValueError, OSError, RuntimeError, ServiceError) as e:  # ModelLoadError is a RuntimeError
        print(f"{prefix}: {' '.join(str(e).split())}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prefix}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # a bug: still one line, the traceback with PCS_LOG_LEVEL=DEBUG
        if debug:
            raise
        print(f"{prefix}: unexpected {type(e).__name__}: {' '.join(str(e).split())} (a bug; PCS_LOG_LEVEL=DEBUG "
              f"shows the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
