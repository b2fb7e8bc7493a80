"""Figures for docs/completion.md: input / PCN / S2U-Net / ground truth side by side, and training curves.

Clouds are given in the canonical frame (x forward, y up) and drawn as 3/4-view scatters coloured by height.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from model_core.synth.render import save_figure


def _display(points: np.ndarray) -> np.ndarray:
    """canonical (x fwd, y up, z) -> display (x fwd, z, y up)."""
    return points[:, [0, 2, 1]]


def comparison_figure(rows: Sequence[tuple[str, Sequence[np.ndarray | None]]], columns: Sequence[str],
                      path: str | Path, max_points: int = 6000, seed: int = 0) -> Path:
    """A grid: one row per car (title, clouds per column; None leaves a panel empty), one column per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(seed)
    fig = plt.figure(figsize=(3.2 * len(columns), 2.4 * len(rows)))
    for i, (title, clouds) in enumerate(rows):
        for j, cloud in enumerate(clouds):
            ax = fig.add_subplot(len(rows), len(columns), i * len(columns) + j + 1, projection="3d")
            ax.set_axis_off()
            ax.view_init(elev=22, azim=-55)
            ax.set_xlim(-0.5, 0.5)
            ax.set_ylim(-0.5, 0.5)
            ax.set_zlim(-0.5, 0.5)
            ax.set_box_aspect((1, 1, 1))
            if cloud is not None and len(cloud):
                pts = _display(np.asarray(cloud))
                if len(pts) > max_points:
                    pts = pts[rng.choice(len(pts), max_points, replace=False)]
                size = 6.0 if len(pts) < 300 else 0.4
                ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=size, c=pts[:, 2], cmap="viridis", vmin=-0.25,
                           vmax=0.25, linewidths=0)
            label = columns[j] + (f" ({len(cloud)} pts)" if cloud is not None and j == 0 else "")
            ax.set_title(f"{title}\n{label}" if j == 0 else label, fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, 110)


def read_train_logs(paths: list[str | Path] | str | Path) -> list[dict[str, str]]:
    """The rows of one or more train_log.csv files of consecutive stages, as one run.

    A resumed run may repeat steps since its last checkpoint: the latest row of each step is kept. A later stage
    that started a new run at step 0 (a warm start, `TrainConfig.init_from`) is shifted to follow the one before.
    """
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    out: list[dict[str, str]] = []
    for log in paths:
        with open(log) as f:
            rows = list({int(r["step"]): r for r in csv.DictReader(f) if r["step"] != "step"}.values())
        rows.sort(key=lambda r: int(r["step"]))
        offset = int(out[-1]["step"]) if out and rows and int(rows[0]["step"]) <= int(out[-1]["step"]) else 0
        out += [{**r, "step": str(int(r["step"]) + offset)} for r in rows]
    return out


def training_curves(
    logs: dict[str, str | Path | list[str | Path]],
    path: str | Path,
    notes: dict[int, str] | None = None,
    keys: tuple[str, ...] = ("emd_coarse", "cd_fine"),
    titles: tuple[str, ...] = ("EMD(coarse, GT) (training approx.)", "CD-L1(fine, GT)"),
    log_scale: bool = True,
) -> Path:
    """Plot the ``keys`` columns (one panel each) against step for each run's train_log.csv, or the logs of its
    consecutive stages (`read_train_logs`; runs without a column are left out of its panel); `notes` marks steps
    (a change of loss, a restart) with a dashed line and a label.
    Defaults: the completion runs' EMD(coarse) and CD(fine)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if len(titles) != len(keys):
        raise ValueError(f"titles: expected {len(keys)} titles (one per key), got {len(titles)}")
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.6), squeeze=False)
    axes = axes[0]
    for name, log in logs.items():
        rows = read_train_logs(log)
        step = np.array([int(r["step"]) for r in rows])
        for ax, key in zip(axes, keys, strict=True):
            if key not in rows[0]:
                continue
            v = np.array([float(r[key]) for r in rows])
            k = max(1, len(v) // 50)  # moving average over ~2% of the run
            smooth = np.convolve(v, np.ones(k) / k, mode="valid")
            ax.plot(step[k - 1 :], smooth, label=name)
    for ax in axes:
        for step_at, text in (notes or {}).items():
            ax.axvline(step_at, color="grey", ls="--", lw=0.8)
            ax.annotate(text, (step_at, 0.98), xycoords=("data", "axes fraction"), fontsize=7, ha="left", va="top",
                        xytext=(3, 0), textcoords="offset points", color="dimgrey")
    for ax, title in zip(axes, titles, strict=True):
        ax.set_title(title)
        ax.set_xlabel("step")
        if log_scale:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    return save_figure(fig, path, 110)
