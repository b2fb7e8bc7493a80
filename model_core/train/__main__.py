"""`python -m model_core.train completion --model s2unet|pcn --data data/cars-v1 --out runs/s2unet [--config f.toml]`.

Multi-GPU / multi-node: `torchrun --nproc_per_node=K -m model_core.train completion ...` (no code change).
"""

from __future__ import annotations

import argparse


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
    args = parser.parse_args(argv)
    if args.task == "completion":
        from model_core.train.completion import train

        path = train(args.model, args.data, args.out, args.config, args.steps)
        print(f"checkpoint: {path}")


if __name__ == "__main__":
    main()
