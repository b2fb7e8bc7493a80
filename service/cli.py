"""``pcserve``: complete a file offline, run the server, list the models.

    pcserve complete scan.ply -o done.ply [--box cx,cy,cz,l,w,h,yaw] [--model s2unet] [--num-points 16384]
    pcserve serve [--host 0.0.0.0] [--port 8000]
    pcserve models [--json]

``complete`` runs the same ``CompletionPipeline`` as the server (settings from ``PCS_*`` too); the input format comes
from the file name (.ply .pcd .npy .bin .xyz .txt .csv), the output format from ``-o`` (.ply .pcd .npy .xyz .txt).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from service.errors import ServiceError
from service.settings import Settings

OUTPUTS = (".ply", ".pcd", ".npy", ".xyz", ".txt")


def _write(path: Path, points: np.ndarray) -> None:
    suffix = path.suffix.lower()
    if suffix == ".ply":
        from model_core.data.ply import write_ply

        write_ply(path, points)
    elif suffix == ".pcd":
        from model_core.data.pcd import pcd_bytes

        path.write_bytes(pcd_bytes(points))
    elif suffix == ".npy":
        np.save(path, points.astype(np.float32), allow_pickle=False)
    else:
        np.savetxt(path, points, fmt="%.6f")


def _complete(args: argparse.Namespace, settings: Settings) -> int:
    from model_core.data.formats import load_points
    from model_core.pipelines.completion import CompletionPipeline
    from service.codecs import check_points, parse_box_query

    out = Path(args.output)
    if out.suffix.lower() not in OUTPUTS:
        print(f"pcserve: -o {out}: expected one of {', '.join(OUTPUTS)}", file=sys.stderr)
        return 2
    box = parse_box_query(args.box) if args.box else None
    points = check_points(load_points(args.input).points, settings.max_points, name=str(args.input))
    pipeline = CompletionPipeline(args.models_dir or settings.model_dir, threads=args.threads or settings.threads)
    result = pipeline.complete(points, box=box, model=args.model, num_points=args.num_points)
    _write(out, result.points)
    print(json.dumps({"output": str(out), "num_points": len(result.points), "frame": result.frame,
                      "model": result.model, "version": result.version, "input_points": result.input_points,
                      "fidelity": result.fidelity, "timing_ms": {k: round(v, 2) for k, v in result.timing_ms.items()}}))
    return 0


def _serve(args: argparse.Namespace, settings: Settings) -> int:
    import uvicorn

    uvicorn.run("service.app:app", host=args.host or settings.host, port=args.port or settings.port,
                access_log=False, log_level=settings.log_level.lower())
    return 0


def _models(args: argparse.Namespace, settings: Settings) -> int:
    from model_core.pipelines.completion import read_manifest, sha256_file

    folder = Path(args.models_dir or settings.model_dir)
    rows = []
    for name, entry in read_manifest(folder).get("models", {}).items():
        path = folder / entry.get("file", "")
        state = "missing" if not path.is_file() else ("ok" if sha256_file(path) == entry.get("sha256") else
                                                      "sha256 mismatch")
        rows.append({"name": name, "task": entry.get("task"), "version": str(entry.get("version")),
                     "file": str(path), "sha256": entry.get("sha256"), "state": state})
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            print(f"{r['name']:<10} {r['task'] or '-':<12} {r['version']:<14} {r['sha256'][:12]}  {r['state']:<16} "
                  f"{r['file']}")
    return 0 if all(r["state"] == "ok" for r in rows) else 1


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pcserve", description="Point-cloud completion service")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("complete", help="complete one file offline with the served pipeline")
    c.add_argument("input", help="partial scan (.ply .pcd .npy .bin .xyz .txt .csv)")
    c.add_argument("-o", "--output", required=True, help=f"output file ({' '.join(OUTPUTS)})")
    c.add_argument("--box", help="cx,cy,cz,l,w,h,yaw: the input is in the sensor frame (else canonical); "
                                "write --box=-3,... when it starts with a minus")
    c.add_argument("--model", help="s2unet (default), s2unet_int8 or pcn")
    c.add_argument("--num-points", type=int, default=16384, help="points in the output (default 16384)")
    c.add_argument("--models-dir", help="models folder (default PCS_MODEL_DIR or ./models)")
    c.add_argument("--threads", type=int, help="ONNX Runtime threads (default PCS_THREADS)")
    s = sub.add_parser("serve", help="run the HTTP server (uvicorn service.app:app)")
    s.add_argument("--host", help="bind address (default PCS_HOST or 127.0.0.1)")
    s.add_argument("--port", type=int, help="port (default PCS_PORT or 8000)")
    m = sub.add_parser("models", help="list the models of the manifest and check their sha256")
    m.add_argument("--models-dir", help="models folder (default PCS_MODEL_DIR or ./models)")
    m.add_argument("--json", action="store_true", help="print JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    settings = Settings()
    try:
        return {"complete": _complete, "serve": _serve, "models": _models}[args.command](args, settings)
    except (ValueError, OSError, RuntimeError, ServiceError) as e:  # ModelLoadError is a RuntimeError
        print(f"pcserve {args.command}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
