"""`python -m model_core.evaluate completion --models s2unet pcn input --data data/cars-v1 --out <out>`.

Writes <out>.md and <out>.json. Real scans are read from ../shared/real-data (or --real / $PCS_REAL_DATA) and
skipped when absent.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from model_core.cli import check_writable_folder, one_line_errors, write_atomic, write_report

DEFAULT_REAL = Path(__file__).resolve().parents[2].parent / "shared" / "real-data"
PARTS = ("synthetic", "real", "registration", "figures")


def _count(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def _pairs(parser: argparse.ArgumentParser, flag: str, items: list[str], what: str) -> dict[str, str]:
    """{name: value} from NAME=VALUE items; anything else is a usage error naming the flag."""
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name or not value:
            parser.error(f"{flag}: expected NAME={what}, got {item!r}")
        out[name] = value
    return out


def _notes(parser: argparse.ArgumentParser, items: list[str]) -> dict[int, str]:
    """{step: text} from STEP:TEXT items (--curve-note)."""
    out = {}
    for item in items:
        step, sep, text = item.partition(":")
        if not sep or not step.strip().isdigit():
            parser.error(f"--curve-note: expected STEP:TEXT with an integer step, got {item!r}")
        out[int(step)] = text
    return out


def _outputs(args) -> list[tuple[str, Path]]:
    """(flag, folder) for each folder a task writes into: its results, its pictures."""
    out = [("--out", Path(args.out).parent)] if getattr(args, "out", None) else []
    if args.task == "completion" and "figures" in args.parts or args.task == "scene-real":
        out.append(("--figures-dir", Path(args.figures_dir)))
    return out


@one_line_errors("python -m model_core.evaluate")
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m model_core.evaluate")
    sub = parser.add_subparsers(dest="task", required=True)
    comp = sub.add_parser("completion", help="the held-out cars, the real cars, registration and the figures")
    comp.add_argument(
        "--models",
        nargs="+",
        default=["s2unet", "pcn", "input"],
        help="manifest names, plus 'input' for the trivial baseline",
    )
    comp.add_argument("--models-dir", default="models")
    comp.add_argument("--data", default=None, help="car dataset folder (held-out 'test' split)")
    comp.add_argument("--real", default=None, help="real-data folder (default: $PCS_REAL_DATA or ../shared/real-data; "
                      "skipped when that is absent, an error when a folder given here is)")
    comp.add_argument("--out", default="docs/results/completion")
    comp.add_argument("--cars", type=_count, default=500)
    comp.add_argument("--pairs", type=_count, default=200)
    comp.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS))
    comp.add_argument("--figures-dir", default="docs/img")
    comp.add_argument("--curve-note", nargs="*", default=[], metavar="STEP:TEXT",
                      help="mark a step on the training curves (e.g. a change of loss)")
    comp.add_argument("--runs", nargs="*", default=["s2unet=runs/s2unet", "pcn=runs/pcn"],
                      help="name=run-folder pairs whose train_log.csv is plotted; name=stage1+stage2 joins the logs "
                           "of consecutive stages")
    ckpt = sub.add_parser("checkpoints", help="compare completion checkpoints on the validation split")
    ckpt.add_argument("checkpoints", nargs="+")
    ckpt.add_argument("--data", required=True, help="car dataset folder")
    ckpt.add_argument("--split", default="val")
    ckpt.add_argument("--cars", type=_count, default=60)
    ckpt.add_argument("--split-patches", type=float, nargs="*", default=[], metavar="HALF",
                      help="also score each output with its patches split into two layers, +-HALF (canonical "
                           "units) either side of each patch along its normal")
    ckpt.add_argument("--merge-input", action="store_true",
                      help="also score each output with the input points added to it before the final FPS")
    _scene_parser(sub)
    args = parser.parse_args(argv)
    for flag, folder in _outputs(args):  # checked before the (long) work, not after it
        try:
            check_writable_folder(folder, flag)
        except ValueError as e:
            parser.error(str(e))
    if args.task == "completion":
        if args.real is not None and not Path(args.real).is_dir():
            parser.error(f"--real {args.real}: no such folder (leave --real out to skip absent real data)")
        if args.real is None:
            args.real = os.environ.get("PCS_REAL_DATA", str(DEFAULT_REAL))
        runs = _pairs(parser, "--runs", args.runs, "RUN[+RUN...]")
        notes = _notes(parser, args.curve_note)
        if "synthetic" in args.parts and not args.data:
            parser.error("--parts synthetic: expected --data (a cars dataset folder with a test split)")
        if args.data and {"synthetic", "figures"} & set(args.parts):
            from model_core.train.checks import check_dataset

            try:
                check_dataset(args.data, ("test",), "cars")
            except ValueError as e:
                parser.error(str(e))
    if args.task == "scene":
        args.weak_runs = _pairs(parser, "--weak", args.weak, "CHECKPOINT")
    if args.task == "checkpoints":
        from model_core.evaluate.checkpoints import compare, markdown

        print(markdown(compare(args.checkpoints, args.data, args.split, args.cars,
                              split_halves=tuple(args.split_patches), merge=args.merge_input)))
        return
    if args.task == "scene":
        _scene(args)
        return
    if args.task == "scene-real":
        _scene_real(args)
        return
    if args.task == "scene-ap":
        _scene_ap(args)
        return
    if args.task == "scene-served":
        _scene_served(args)
        return
    from model_core.evaluate.completion import markdown_report, run

    result = run(
        args.models_dir, args.models, args.data, args.real, args.out, args.cars, args.pairs, tuple(args.parts)
    )
    print(markdown_report(result))
    if "figures" in args.parts:
        from model_core.evaluate.completion import make_figures
        from model_core.pipelines.completion import CompletionPipeline

        learned = [n for n in args.models if n != "input"]
        paths = make_figures(CompletionPipeline(args.models_dir, names=tuple(learned)), learned, args.data,
                             args.real, args.figures_dir, runs, notes=notes)
        print("figures:", *map(str, paths))


def _scene_parser(sub) -> None:
    scene = sub.add_parser("scene", help="detection AP and shape quality on held-out synthetic scenes")
    scene.add_argument("--detector", required=True, help="checkpoint of `python -m model_core.train scene-detector`")
    scene.add_argument("--prior", required=True, help="checkpoint of `python -m model_core.train shape-prior`")
    scene.add_argument("--weak", nargs="*", default=[], help="name=checkpoint pairs of `... train scene-weak` runs")
    scene.add_argument("--data", required=True, help="scene dataset folder")
    scene.add_argument("--split", default="test")
    scene.add_argument("--scenes", type=_count, default=50)
    scene.add_argument("--mesh-resolution", type=int, default=32)
    scene.add_argument("--seed", type=int, default=0, help="draws of the detector's input points and the groups")
    scene.add_argument("--no-prior-encoder", action="store_true", help="leave out the prior's-encoder reference row")
    scene.add_argument("--num-points", type=int, default=None,
                       help="detector input points per room (default: its training num_points)")
    scene.add_argument("--out", default="docs/results/scene")
    draws = sub.add_parser("scene-ap", help="detection mAP over several draws of the detector's input points")
    draws.add_argument("--detector", required=True, nargs="+", help="one or more detector checkpoints")
    draws.add_argument("--data", required=True, help="scene dataset folder")
    draws.add_argument("--split", default="val")
    draws.add_argument("--scenes", type=_count, default=20)
    draws.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    draws.add_argument("--num-points", type=int, default=None,
                       help="detector input points per room (default: its training num_points)")
    draws.add_argument("--out", default=None, help="JSON file for the results (one entry per detector)")
    served = sub.add_parser("scene-served", help="precision / recall of the served detections' post-processing")
    served.add_argument("--models-dir", default="models")
    served.add_argument("--data", required=True, help="scene dataset folder")
    served.add_argument("--split", default="val")
    served.add_argument("--scenes", type=_count, default=20)
    served.add_argument("--seeds", type=int, nargs="+", default=[0])
    served.add_argument("--out", default=None, help="writes <out>.md and <out>.json")
    real = sub.add_parser("scene-real", help="the served scene pipeline on the real ScanNet scans (+ pictures)")
    real.add_argument("--models-dir", default="models")
    real.add_argument("--real", default=os.environ.get("PCS_REAL_DATA", str(DEFAULT_REAL)))
    real.add_argument("--data", default=None, help="scene dataset folder: also draw held-out synthetic scenes")
    real.add_argument("--figures-dir", default="docs/img")
    real.add_argument("--out", default="docs/results/scene_real")


def _scene(args) -> None:
    from model_core.evaluate.scene import markdown_report, run

    result = run(args.detector, args.prior, args.weak_runs, args.data, args.out, args.scenes, args.split,
                 args.mesh_resolution, seed=args.seed, prior_encoder=not args.no_prior_encoder,
                 num_points=args.num_points)
    print(markdown_report(result))


def _scene_ap(args) -> None:
    import json

    from model_core.evaluate.scene import ap_over_draws

    results = [ap_over_draws(d, args.data, args.scenes, args.split, tuple(args.seeds), num_points=args.num_points)
               for d in args.detector]
    print("| detector | split | rooms | input points | draws | protocol | mAP@0.25 mean (std) | min-max "
          "| mAP@0.5 mean (std) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        for protocol, s in (("VoteNet", "_votenet"), ("argmax", "")):
            a25, a50 = f"ap25{s}", f"ap50{s}"
            print(f"| {r['detector']} | {r['split']} | {r['scenes']} | {r['num_points']} | {len(r['seeds'])} | "
                  f"{protocol} | "
                  f"{r[a25 + '_mean']:.3f} ({r[a25 + '_std']:.3f}) | {min(r[a25]):.3f}-{max(r[a25]):.3f} | "
                  f"{r[a50 + '_mean']:.3f} ({r[a50 + '_std']:.3f}) |")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        write_atomic(args.out, json.dumps(results, indent=1))


def _scene_served(args) -> None:

    from model_core.evaluate.scene_served import markdown_served, served_variants

    result = served_variants(args.models_dir, args.data, args.split, args.scenes, tuple(args.seeds))
    print(markdown_served(result))
    if args.out:
        write_report(args.out, result, markdown_served(result), indent=1)


def _scene_real(args) -> None:

    from model_core.evaluate.scene_real import markdown_real, run_real, synthetic_figures

    result = run_real(args.models_dir, args.real, args.figures_dir)
    write_report(args.out, result, markdown_real(result), indent=1, default=float)
    print(markdown_real(result))
    if args.data:
        print("figures:", *map(str, synthetic_figures(args.models_dir, args.data, args.figures_dir)))


if __name__ == "__main__":
    main()
