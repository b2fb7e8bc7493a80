"""Completion pipeline over ONNX Runtime: sensor-frame scan (+ box) in, dense uniform completion out.

The same object serves HTTP requests, the CLI and the evaluation, so what is measured is what is served.
No torch here: onnxruntime, numpy and `model_core.geometry` only.

Way of a request: validate -> canonical frame (when a box is given) -> cap the model input by FPS -> ONNX
session -> FPS of the dense output to `num_points` -> fidelity (canonical frame) -> back to the sensor frame.

Shapes: N input points, M output points, P coarse points.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from model_core.geometry.boxes import Box3D
from model_core.geometry.frames import from_canonical, to_canonical
from model_core.geometry.metrics import fidelity
from model_core.geometry.sampling import farthest_point_sampling_bucket
from model_core.geometry.validation import as_points, check_within
from model_core.pipelines.manifest import MANIFEST, ModelLoadError, open_session, read_manifest, run_session

# QuickFPS KD-tree height (bucket size N / 2**h) for the FPS of the dense output (16-18k points, most of them kept):
# h = 5-6 is ~30% faster than the library default's 7 there (docs/completion.md#speed); the FPS is exact either way
OUTPUT_FPS_HEIGHT = 6
OUTPUT_POINTS = 16384  # the completion's default size (the paper's)

# Largest |coordinate| accepted in the canonical frame, where the car is about 1 long: 10 car lengths from its centre
# is far outside any crop, and keeps the network's float32 arithmetic finite (at ~1e30 it overflows to NaN)
CANONICAL_LIMIT = 10.0
# A box's centre coordinates (sensor frame) and dimensions, metres: beyond these the answer, float32 in the sensor
# frame, loses its precision (1e4 m: ~1 mm) or overflows; no vehicle is 100 m long, and none is under 1 cm (a box
# that small is degenerate: the canonical frame, in box lengths, would blow its points up by over 100x)
SENSOR_LIMIT_M = 1e4
MAX_BOX_SIZE_M = 100.0
MIN_BOX_SIZE_M = 0.01


def default_model(names, configured: str | None = None, what: str = "completion models") -> str:
    """The completion model a request that names none gets, of the model names ``names``: ``configured`` (the
    service's ``PCS_DEFAULT_MODEL``) when given, else S2U-Net when it is there, else the first by name. A
    ValueError when ``configured`` is not one of ``names`` (``what`` says what they are)."""
    if configured is not None:
        if configured not in names:
            raise ValueError(f"expected one of the {what} ({', '.join(sorted(names))}), got {configured!r}")
        return configured
    return "s2unet" if "s2unet" in names else sorted(names)[0]


@dataclass(frozen=True)
class CompletionResult:
    points: np.ndarray  # (M, 3) float32, in the caller's frame (sensor frame with a box, else canonical)
    coarse: np.ndarray  # (P, 3) float32, same frame
    frame: str  # "sensor" or "canonical"
    model: str
    version: str
    input_points: int
    fidelity: float  # mean squared input -> output distance, canonical frame
    timing_ms: dict[str, float] = field(default_factory=dict)


def check_box(box: Any) -> None:
    """ValueError unless ``box`` is a Box3D of a vehicle's size within reach of the sensor (what ``complete`` takes)."""
    if not isinstance(box, Box3D):
        raise ValueError(f"box: expected a Box3D, got {type(box).__name__}")
    if np.abs(box.center).max() > SENSOR_LIMIT_M:
        raise ValueError(f"box: expected a centre within {SENSOR_LIMIT_M:g} m of the sensor, got {box.center.tolist()}")
    if box.size.max() > MAX_BOX_SIZE_M or box.size.min() < MIN_BOX_SIZE_M:
        raise ValueError(f"box: expected a vehicle's size, each of l, w, h in [{MIN_BOX_SIZE_M:g}, {MAX_BOX_SIZE_M:g}] "
                         f"m, got {box.size.tolist()}")


class CompletionModel:
    """One ONNX completion network: points (1, N, 3) -> coarse (1, P, 3), dense (1, M_dense, 3)."""

    def __init__(self, name: str, entry: dict[str, Any], models_dir: str | Path, threads: int = 2) -> None:
        self.session = open_session(name, entry, models_dir, threads)
        self.name = name
        self.entry = entry
        self.version = str(entry.get("version", "0"))
        self.max_input_points = int(entry.get("max_input_points", 4096))  # both checked by read_manifest
        self.num_dense = int(entry["outputs"]["dense"]["shape"][1])

    def run(self, canonical: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """canonical (N, 3) -> (coarse (P, 3), dense (M_dense, 3)), float32."""
        feeds = {"points": canonical[None].astype(np.float32)}
        coarse, dense = run_session(self.name, self.session, ["coarse", "dense"], feeds)
        if not (np.isfinite(coarse).all() and np.isfinite(dense).all()):  # a fault of the model, not of the input
            raise RuntimeError(f"{self.name}: the network gave non-finite output for a valid input")
        return coarse[0], dense[0]


class CompletionPipeline:
    """All completion models of a models folder, loaded once (sha256-checked). The service warms them up after
    loading (``Runtime.load``); an offline caller's first call pays onnxruntime's first-run cost."""

    def __init__(
        self, models_dir: str | Path, threads: int = 2, names: tuple[str, ...] | None = None
    ) -> None:
        t0 = time.perf_counter()
        manifest = read_manifest(models_dir)
        entries = {k: v for k, v in manifest.get("models", {}).items() if v.get("task") == "completion"}
        if names is not None:
            missing = set(names) - set(entries)
            if missing:
                raise ModelLoadError(f"models: {sorted(missing)} not in {MANIFEST}; have {sorted(entries)}")
            entries = {k: entries[k] for k in names}
        if not entries:
            raise ModelLoadError(f"models: no completion model in {Path(models_dir) / MANIFEST}")
        self.models = {name: CompletionModel(name, e, models_dir, threads) for name, e in entries.items()}
        self.default = default_model(self.models)
        self.load_ms = (time.perf_counter() - t0) * 1e3  # reading, checking and opening the files

    def warmup(self) -> None:
        """One small completion through every model; ModelLoadError naming the model whose graph fails on it."""
        rng = np.random.default_rng(0)
        for name in self.models:
            net = self.models[name]
            try:
                self.complete(rng.normal(scale=0.2, size=(64, 3)), model=name, num_points=min(2048, net.num_dense))
            except RuntimeError as e:
                raise ModelLoadError(f"model {name!r}: the warm-up completion failed: {e}") from e

    def prepare(
        self, points: Any, box: Box3D | None = None, model: str | None = None, num_points: int = OUTPUT_POINTS
    ) -> tuple[str, np.ndarray, np.ndarray]:
        """Every argument of ``complete`` checked (ValueError) with no inference: (the model's name, the points
        as float, the points in the canonical frame). A batch checks all its clouds this way before it runs any."""
        name = self.default if model is None else model
        if not isinstance(name, str) or name not in self.models:
            raise ValueError(f"model: expected one of {sorted(self.models)} or None, got {name!r}")
        net = self.models[name]
        pts = as_points(points, "points", min_points=1)
        if box is not None:
            check_box(box)
        if isinstance(num_points, bool) or not isinstance(num_points, int | np.integer) or not (
            1 <= num_points <= net.num_dense
        ):
            raise ValueError(f"num_points: expected an integer in [1, {net.num_dense}], got {num_points!r}")
        canonical = to_canonical(pts, box) if box is not None else pts
        check_within(canonical, "points", CANONICAL_LIMIT,
                     "the car's points near its box, in box lengths from the box centre" if box is not None else
                     "points in the canonical object frame (the car is about 1 long; send sensor-frame points with "
                     "their box)")
        return name, pts, canonical

    def complete(
        self, points: Any, box: Box3D | None = None, model: str | None = None, num_points: int = OUTPUT_POINTS
    ) -> CompletionResult:
        """Complete one scan.

        points: (N, 3), N >= 1; in the sensor frame when `box` is given (then the answer is too), else in the
        canonical object frame. model: a loaded model's name, None for the default. num_points: an integer from 1
        to the model's dense output size.
        """
        t0 = time.perf_counter()
        name, pts, canonical = self.prepare(points, box, model, num_points)
        net = self.models[name]
        model_in = canonical
        if len(canonical) > net.max_input_points:
            model_in = canonical[farthest_point_sampling_bucket(canonical, net.max_input_points)]
        t1 = time.perf_counter()
        coarse, dense = net.run(model_in)
        t2 = time.perf_counter()
        if num_points < len(dense):
            dense = dense[farthest_point_sampling_bucket(dense, num_points, height=OUTPUT_FPS_HEIGHT)]
        t_fps = time.perf_counter()
        fid = fidelity(canonical, dense)
        t3 = time.perf_counter()
        if box is not None:
            dense, coarse = from_canonical(dense, box), from_canonical(coarse, box)
        t4 = time.perf_counter()
        timing = {
            "preprocess": (t1 - t0) * 1e3,
            "inference": (t2 - t1) * 1e3,
            "sampling": (t_fps - t2) * 1e3,  # the network's last stage: FPS to num_points
            "fidelity": (t3 - t_fps) * 1e3,
            "postprocess": (t4 - t3) * 1e3,
            "total": (t4 - t0) * 1e3,
        }
        return CompletionResult(
            points=np.asarray(dense, dtype=np.float32),
            coarse=np.asarray(coarse, np.float32),
            frame="sensor" if box is not None else "canonical",
            model=name,
            version=net.version,
            input_points=len(pts),
            fidelity=float(fid),
            timing_ms=timing,
        )
