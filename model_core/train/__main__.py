"""`python -m model_core.train completion --model s2unet|pcn --data data/cars-v1 --out runs/s2unet [--config f.toml]`.

Scene reconstruction (``model_core.train.scene``):
    python -m model_core.train scene-detector --data data/scenes-v1 --out runs/votenet
        --config configs/scene_detector.toml
    python -m model_core.train shape-prior --out runs/shape_prior --config configs/shape_prior.toml
    python -m model_core.train scene-weak --variant pe|sp --target mean|random --detector runs/votenet/last.pt
        --prior runs/shape_prior/last.pt --data data/scenes-v1 --out runs/weak_pe_mean --config configs/scene_weak.toml

Multi-GPU / multi-node: `torchrun --nproc_per_node=K -m model_core.train completion ...` (no code change).
"""

from __future__ import annotations

import argparse

from model_core.cli import check_writable_folder, one_line_errors


@one_line_errors("python -m model_core.train")
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m model_core.train")
    sub = parser.add_subparsers(dest="task", required=True)
    comp = sub.add_parser("completion", help="train S2U-Net or PCN on synthetic car shards")
    comp.add_argument("--model", choices=["s2unet", "pcn"], required=True)
    comp.add_argument(
        "--data", required=True, help="dataset folder written by `python -m model_core.data cars`"
    )
    comp.add_argument(
        "--out", required=True, help="run folder (checkpoints, train_log.csv); resumed if present"
    )
    comp.add_argument("--config", default=None, help="TOML with [train] and [model] tables")
    comp.add_argument("--steps", type=int, default=None, help="override [train] steps")
    _scene_parsers(sub)
    args = parser.parse_args(argv)
    check_writable_folder(args.out, "--out")  # the run folder, before the data and the network are loaded
    if args.task == "completion":
        from model_core.train.completion import train

        path = train(args.model, args.data, args.out, args.config, args.steps)
        print(f"checkpoint: {path}")
    elif args.task in ("scene-detector", "shape-prior", "scene-weak"):
        from model_core.train import scene

        if args.task == "scene-detector":
            path = scene.train_detector(args.data, args.out, args.config, args.steps)
        elif args.task == "shape-prior":
            path = scene.train_shape_prior(args.out, args.config, args.steps)
        else:
            path = scene.train_weak(args.variant, args.target, args.detector, args.prior, args.data, args.out,
                                    args.config, args.steps)
        print(f"checkpoint: {path}")


def _scene_parsers(sub: argparse._SubParsersAction) -> None:
    det = sub.add_parser("scene-detector", help="train VoteNet on synthetic scenes")
    det.add_argument("--data", required=True, help="dataset folder written by `python -m model_core.data scenes`")
    prior = sub.add_parser("shape-prior", help="train the shape prior on procedural furniture")
    weak = sub.add_parser("scene-weak", help="weakly supervised shape encoder (frozen detector and decoder)")
    weak.add_argument("--variant", choices=["pe", "sp"], required=True, help="pe: fine-tuned prior encoder; sp: skip")
    weak.add_argument("--target", choices=["mean", "random"], required=True, help="class-mean or random embedding")
    weak.add_argument("--detector", required=True, help="checkpoint of scene-detector")
    weak.add_argument("--prior", required=True, help="checkpoint of shape-prior (embeddings.pt next to it)")
    weak.add_argument("--data", required=True, help="scene dataset folder (train split)")
    for p in (det, prior, weak):
        p.add_argument("--out", required=True, help="run folder (checkpoints, train_log.csv); resumed if present")
        p.add_argument("--config", default=None, help="TOML with a [train] table (and [model] except scene-weak)")
        p.add_argument("--steps", type=int, default=None, help="override [train] steps")


if __name__ == "__main__":
    main()
