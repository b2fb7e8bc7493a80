"""`python -m export completion --checkpoint runs/s2unet/last.pt --out models/s2unet.onnx [--name s2unet]`."""

from __future__ import annotations

import argparse
import json


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m export")
    sub = parser.add_subparsers(dest="task", required=True)
    comp = sub.add_parser("completion", help="export an S2U-Net / PCN checkpoint to ONNX + manifest entry")
    comp.add_argument("--checkpoint", required=True)
    comp.add_argument("--out", required=True, help="models/<name>.onnx")
    comp.add_argument("--name", default=None, help="manifest name (default: the architecture)")
    comp.add_argument("--version", default="1")
    comp.add_argument("--metrics", default=None, help="evaluation JSON whose numbers go into the manifest")
    args = parser.parse_args(argv)
    from export.completion import export_completion

    entry = export_completion(args.checkpoint, args.out, args.name, args.version, args.metrics)
    print(json.dumps({k: entry[k] for k in ("arch", "file", "sha256", "parity_max_abs_diff")}, indent=2))


if __name__ == "__main__":
    main()
