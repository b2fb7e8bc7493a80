"""`python -m bench.synth`: how long the synthetic data engine takes per example, in one process on one core.

Times, per seed, the steps that `python -m model_core.data cars` and `... scenes` run for one example: a vehicle
mesh (`make_vehicle`), one whole car example (`generate_car`: mesh, ground truth, 4 LiDAR scans and 8 depth views)
and one scanned room (`generate_scene`: furniture, 6 RGB-D poses). Seeds come from the validation range, so the
examples are ones the data builder really makes. Prints the median and the range per step (ms), as a markdown table.
These are the numbers docs/data.md quotes; speed is measured here, not asserted in tests.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

from bench._cli import at_least
from bench.stats import summarize


def time_each(fn: Callable[[int], object], seeds: list[int]) -> list[float]:
    """Milliseconds of ``fn(seed)`` for each seed, in order."""
    out = []
    for seed in seeds:
        t0 = time.perf_counter()
        fn(seed)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def main(argv: list[str] | None = None) -> int:
    from model_core.data.cars import SPLIT_SEED_BASE, CarDataConfig, generate_car
    from model_core.data.scenes import SceneDataConfig, generate_scene
    from model_core.synth.vehicles import make_vehicle

    p = argparse.ArgumentParser(prog="python -m bench.synth", description=__doc__.splitlines()[0])
    p.add_argument("--cars", type=int, default=10, help="seeds timed for the vehicle steps")
    p.add_argument("--scenes", type=int, default=3, help="seeds timed for the room")
    a = p.parse_args(argv)
    at_least(p, a, cars=1, scenes=1)
    base = SPLIT_SEED_BASE["val"]
    cars = [base + i for i in range(a.cars)]
    steps = {
        "vehicle mesh (make_vehicle)": (make_vehicle, cars),
        "car example (generate_car: mesh, GT, 4 LiDAR scans, 8 depth views)":
            (lambda s: generate_car(s, CarDataConfig()), cars),
        "room (generate_scene: furniture, 6 RGB-D poses)":
            (lambda s: generate_scene(s, SceneDataConfig()), [base + i for i in range(a.scenes)]),
    }
    print("| step | seeds | median ms | min ms | max ms |\n|---|---|---|---|---|")
    for name, (fn, seeds) in steps.items():
        s = summarize(time_each(fn, seeds))
        print(f"| {name} | {s['n']} | {s['p50']:.0f} | {s['min']:.0f} | {s['max']:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
