"""Dataset builders.

    python -m model_core.data cars --count 2000 --val 100 --test 500 --out data/cars-v1 [--workers 2]
    python -m model_core.data scenes --count 300 --val 20 --test 60 --out data/scenes-v1 [--workers 2]

Splits are fixed by disjoint seed ranges, so a held-out car or scene is never seen in training.
"""

from __future__ import annotations

import argparse


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m model_core.data")
    sub = parser.add_subparsers(dest="kind", required=True)
    for kind in ("cars", "scenes"):
        p = sub.add_parser(kind, help=f"build the synthetic {kind} dataset")
        p.add_argument("--count", type=int, required=True, help="training examples")
        p.add_argument("--val", type=int, default=0)
        p.add_argument("--test", type=int, default=0)
        p.add_argument("--out", required=True)
        p.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)
    counts = {"train": args.count, "val": args.val, "test": args.test}
    if args.kind == "cars":
        from model_core.data.cars import build_cars

        print(build_cars(args.out, counts, workers=args.workers))
    else:
        from model_core.data.scenes import build_scenes

        print(build_scenes(args.out, counts, workers=args.workers))


if __name__ == "__main__":
    main()
