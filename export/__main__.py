"""`python -m export completion --checkpoint runs/s2unet/last.pt --out models/s2unet.onnx [--name s2unet]`.

`python -m export quantize --model s2unet --data data/cars-v1` writes models/s2unet_int8.onnx (static int8) and its
manifest entry.

`python -m export scene --detector runs/votenet/last.pt --prior runs/shape_prior/last.pt --weak <weak run>/last.pt`
writes models/votenet.onnx, shape_encoder.onnx, shape_decoder.onnx and their manifest entries.
"""

from __future__ import annotations

import argparse
import json

from model_core.cli import one_line_errors


@one_line_errors("python -m export")
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m export")
    sub = parser.add_subparsers(dest="task", required=True)
    comp = sub.add_parser("completion", help="export an S2U-Net / PCN checkpoint to ONNX + manifest entry")
    comp.add_argument("--checkpoint", required=True)
    comp.add_argument("--out", required=True, help="models/<name>.onnx")
    comp.add_argument("--name", default=None, help="manifest name (default: the architecture)")
    comp.add_argument("--version", default="1")
    comp.add_argument("--metrics", default=None, help="evaluation JSON whose numbers go into the manifest")
    quant = sub.add_parser("quantize", help="static int8 quantisation of an exported completion model + entry")
    quant.add_argument("--model", default="s2unet", help="manifest name of the fp32 model")
    quant.add_argument("--data", required=True, help="cars dataset whose *training* sampler calibrates the ranges")
    quant.add_argument("--name", default=None, help="manifest name of the result (default: <model>_int8)")
    quant.add_argument("--calibration", type=int, default=64, help="number of calibration partials")
    quant.add_argument("--models-dir", default="models")
    quant.add_argument("--version", default=None, help="default: the fp32 model's version")
    quant.add_argument("--metrics", default=None, help="evaluation JSON whose numbers go into the manifest")
    scene = sub.add_parser("scene", help="export the scene detector, shape encoder and decoder + manifest entries")
    scene.add_argument("--detector", required=True, help="checkpoint of `python -m model_core.train scene-detector`")
    scene.add_argument("--prior", required=True, help="checkpoint of `python -m model_core.train shape-prior`")
    scene.add_argument("--weak", default=None, help="checkpoint of `... train scene-weak` (the served encoder; "
                       "default: the prior's own encoder)")
    scene.add_argument("--models-dir", default="models")
    scene.add_argument("--version", default="1")
    scene.add_argument("--detector-points", type=int, default=None,
                       help="points of a scan the served detector reads (default: its training num_points)")
    scene.add_argument("--metrics", default=None, help="evaluation JSON (`python -m model_core.evaluate scene`) "
                       "whose headline numbers go into the manifest")
    args = parser.parse_args(argv)
    if args.task == "scene":
        from export.scene import export_scene, metrics_for
        from model_core.train.checks import read_json

        metrics = metrics_for(read_json(args.metrics, "metrics"), args.weak) if args.metrics else None
        entries = export_scene(args.detector, args.prior, args.weak, args.models_dir, args.version, metrics,
                               detector_points=args.detector_points)
        print(json.dumps({k: {f: e[f] for f in ("arch", "file", "sha256", "parity_max_abs_diff")}
                          for k, e in entries.items()}, indent=2))
        return
    if args.task == "quantize":
        from export.quantize import quantize_cli

        entry = quantize_cli(args.models_dir, args.model, args.data, args.name, args.calibration, args.version,
                             args.metrics)
        print(json.dumps({k: entry[k] for k in ("file", "sha256", "bytes", "parity_vs_fp32")}, indent=2))
        return
    from export.completion import export_completion

    entry = export_completion(args.checkpoint, args.out, args.name, args.version, args.metrics)
    print(json.dumps({k: entry[k] for k in ("arch", "file", "sha256", "parity_max_abs_diff")}, indent=2))


if __name__ == "__main__":
    main()
