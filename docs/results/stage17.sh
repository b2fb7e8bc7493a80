#!/usr/bin/env bash
# Stage 17 (docs/completion_experiments.md): S2U-Net at C = 96 from scratch on the shipped recipe, 8800 steps in
# four parts, one thread. Safe to rerun after an interruption: each part resumes from its last checkpoint, and a
# finished part is skipped (its last.pt is at its step count). Run from the repository root:
#   nohup bash docs/results/stage17.sh > runs/stage17.log 2>&1 &
set -euo pipefail
PY=.venv/bin/python
train() {  # folder config
    $PY -m model_core.train completion --model s2unet --data data/cars-v1 --out "$1" --config "$2"
}
train runs/s2unet_c96s_v1 configs/completion_s2unet_stage17a.toml
if [ ! -d runs/s2unet_c96s_v2 ]; then cp -r runs/s2unet_c96s_v1 runs/s2unet_c96s_v2; fi
train runs/s2unet_c96s_v2 configs/completion_s2unet_stage17b.toml
train runs/s2unet_c96s_v3 configs/completion_s2unet_stage17c.toml
train runs/s2unet_c96s_v4 configs/completion_s2unet_stage17d.toml
$PY -m model_core.evaluate checkpoints runs/s2unet_c96s_v1/last.pt runs/s2unet_c96s_v2/last.pt \
    runs/s2unet_c96s_v3/last.pt runs/s2unet_c96s_v4/last.pt --data data/cars-v1 --split val --cars 60 \
    > docs/results/stage17_val_abcd.md  # part a alone, evaluated at its end: stage17_val.md
