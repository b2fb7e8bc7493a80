"""Dataset builders.

    python -m model_core.data cars --count 6000 --val 100 --test 500 --out data/cars-v1 [--workers 2]
    python -m model_core.data scenes --count 300 --val 20 --test 60 --out data/scenes-v1 [--workers 2]

Splits are fixed by disjoint seed ranges, so a held-out car or scene is never seen in training. ``--out`` must be
a new or empty folder: a build never mixes with, or overwrites, another dataset, and its manifest.json is written
last, so an interrupted build leaves no folder that reads as a dataset. Bad arguments are one-line errors (exit
status 2) before any work.
"""

from __future__ import annotations

import argparse

from model_core.cli import one_line_errors

_FLAGS = {"counts['train']": "--count", "counts['val']": "--val", "counts['test']": "--test",
          "workers": "--workers", "out": "--out"}


@one_line_errors("python -m model_core.data")
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m model_core.data")
    sub = parser.add_subparsers(dest="kind", required=True)
    subs = {}
    for kind in ("cars", "scenes"):
        p = subs[kind] = sub.add_parser(kind, help=f"build the synthetic {kind} dataset")
        p.add_argument("--count", type=int, required=True, help="training examples")
        p.add_argument("--val", type=int, default=0)
        p.add_argument("--test", type=int, default=0)
        p.add_argument("--out", required=True)
        p.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)
    parser = subs[args.kind]  # errors below name the subcommand: "python -m model_core.data cars: error: ..."
    # every argument is checked here, before the (long) generation: a bad one is a one-line error, exit status 2
    if args.count < 1:
        parser.error(f"--count: expected an int >= 1 (training {args.kind}), got {args.count}")
    for flag, n in (("--val", args.val), ("--test", args.test)):
        if n < 0:
            parser.error(f"{flag}: expected an int >= 0, got {n}")
    counts = {"train": args.count, "val": args.val, "test": args.test}
    if args.kind == "cars":
        from model_core.data.cars import CarDataConfig, build_cars, check_build_args

        cfg = CarDataConfig()
        check, build = (lambda: check_build_args(args.out, counts, cfg, args.workers)), build_cars
    else:
        from model_core.data.scenes import SceneDataConfig, build_scenes
        from model_core.data.scenes import check_build_args as check_scenes

        cfg = SceneDataConfig()
        check, build = (lambda: check_scenes(args.out, counts, args.workers, cfg)), build_scenes
    try:
        check()
    except ValueError as e:
        msg = str(e)
        for name, flag in _FLAGS.items():  # name the command-line flag, not the Python argument
            if msg.startswith(name + ":"):
                msg = flag + msg[len(name):]
        parser.error(msg)
    print(build(args.out, counts, workers=args.workers))


if __name__ == "__main__":
    main()
