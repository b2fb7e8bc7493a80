"""The memorisation probe (docs/completion_experiments.md, "Training cars against validation cars"): can each
network's fine stage fit cars it is trained on over and over, or does S2U-Net stay behind PCN even then?

Builds ``data/cars-mem16`` from ``data/cars-v1``: the first 16 training cars with all their partials, as both the
``train`` and the ``val`` split. Nothing of the validation or test cars is read. Then (the commands in the page):

    .venv/bin/python docs/results/memorise.py                   # writes data/cars-mem16 (a few seconds)
    for m in s2unet pcn; do                                     # the shipped weights as checkpoints (seconds)
        .venv/bin/python -m model_core.train completion --model $m --data data/cars-mem16 \
            --out runs/${m}_mem16_start --config configs/completion_${m}_mem16_start.toml; done
    .venv/bin/python -m model_core.train completion --model s2unet --data data/cars-mem16 \
        --out runs/s2unet_mem16 --config configs/completion_s2unet_mem16.toml &
    .venv/bin/python -m model_core.train completion --model pcn --data data/cars-mem16 \
        --out runs/pcn_mem16 --config configs/completion_pcn_mem16.toml; wait
    .venv/bin/python -m model_core.train completion --model s2unet --data data/cars-mem16 \
        --out runs/s2unet_mem16b --config configs/completion_s2unet_mem16b.toml &
    .venv/bin/python -m model_core.train completion --model pcn --data data/cars-mem16 \
        --out runs/pcn_mem16b --config configs/completion_pcn_mem16b.toml; wait
    .venv/bin/python -m model_core.evaluate checkpoints runs/s2unet_mem16_start/last.pt runs/pcn_mem16_start/last.pt \
        runs/s2unet_mem16/last.pt runs/pcn_mem16/last.pt --data data/cars-mem16 --split val --cars 16
    .venv/bin/python -m model_core.evaluate checkpoints runs/s2unet_mem16b/last.pt runs/pcn_mem16b/last.pt \
        --data data/cars-mem16 --split val --cars 16

The results and what they say: docs/results/memorise16.md.

(``*_mem16_start``: one step at lr 1e-12, which leaves the shipped weights as they are.)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

SOURCE, OUT, CARS = Path("data/cars-v1"), Path("data/cars-mem16"), 16


def main() -> None:
    manifest = json.loads((SOURCE / "manifest.json").read_text())
    shard = dict(np.load(SOURCE / manifest["shards"]["train"][0], allow_pickle=False))
    keep = shard["partial_car"] < CARS  # partials are stored car by car
    first, last = np.flatnonzero(keep)[[0, -1]]
    ptr = shard["partial_ptr"][first:last + 2]
    small = {key: shard[key][:CARS] for key in ("gt", "size", "area", "car_seed", "body_type")}
    small["partial_xyz"] = shard["partial_xyz"][ptr[0]:ptr[-1]]
    small["partial_ptr"] = ptr - ptr[0]
    for key in ("partial_car", "partial_src", "partial_range"):
        small[key] = shard[key][keep]
    OUT.mkdir(parents=True, exist_ok=True)
    np.savez(OUT / "mem-000.npz", **small)
    manifest.update(version="cars-v1-mem16", counts={"train": CARS, "val": CARS},
                    shards={"train": ["mem-000.npz"], "val": ["mem-000.npz"]},
                    note=f"the first {CARS} training cars of cars-v1 as both splits (docs/results/memorise.py)")
    (OUT / "manifest.json").write_text(json.dumps(manifest, indent=2))
    print(f"{OUT}: {CARS} cars, {int(keep.sum())} partials")


if __name__ == "__main__":
    main()
