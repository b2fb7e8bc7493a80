"""Scene reconstruction pipeline over ONNX Runtime: an indoor scan in, detected objects with boxes and meshes out.

The same object serves ``POST /reconstruct-scene``, the real-scan evaluation and the benchmark. No torch here:
onnxruntime, numpy, scipy, fpsample, scikit-image and trimesh only.

Way of a request (REFERENCES.md §2, ``docs/scene.md``):

1. validate; a random subset of ``detector.num_points`` points (seeded, so an answer is reproducible) is what
   the detector sees: the density chosen at export (``--detector-points``, on validation rooms; 4x the 8,192
   points it was trained on, docs/scene.md); scans of up to ``max_input_points`` are accepted;
2. height above the floor as the extra feature, the one FPS outside the graph (``scene_decode``);
3. the VoteNet graph; boxes decoded, each scored by objectness x class probability, class-agnostic 3D NMS at
   ``SERVED_NMS_IOU``, score > ``score_threshold``, at most ``max_objects`` (docs/scene.md, "Served detections");
4. for each box, the full-resolution scan points within ``group_radius`` of its centre, in its unit box frame
   (``scene_objects.group_object_points``), resampled to the encoder's input size;
5. the shape encoder (the weakly-supervised one) gives each object an embedding; the decoder is evaluated on a
   ``mesh_resolution``^3 grid (densely only near the surface, found on a half-resolution grid first); marching
   cubes at 0 and the mesh is placed in the box. An object whose decoded
   field has no 0 crossing falls back to the class-mean embedding, then to the box itself (``mesh_source``).
   A network that gives NaN or Inf (a fault of the model, not of the request) raises ``RuntimeError``, never a
   fallback mesh.

Models: three manifest entries with ``task`` "scene-detector", "scene-encoder" and "scene-decoder" (written by
``python -m export scene``), each sha256-checked. Shapes: N points, K objects, R grid resolution.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from model_core.geometry.validation import as_points, check_count, check_within
from model_core.pipelines.manifest import (
    MANIFEST,
    SCENE_TASKS,
    ModelLoadError,
    open_session,
    read_manifest,
    run_session,
)
from model_core.pipelines.scene_decode import (
    VOTENET_NMS_IOU,
    DecodedBoxes,
    decode_boxes,
    detector_input,
    select_detections,
    subsample_indices,
)
from model_core.pipelines.scene_objects import box_mesh, coarse_to_fine_values, group_object_points, mesh_from_grid

TASKS = SCENE_TASKS  # the manifest's scene tasks, in the pipeline's order: detector, encoder, decoder
# what the pipeline reads of the detector graph (``export.scene.DETECTOR_OUTPUTS`` has these and the votes)
DETECTOR_OUTPUTS = ("center", "heading_scores", "heading_residuals", "size_scores", "size_residuals", "sem_scores",
                    "objectness", "features")
MAX_MESH_RESOLUTION = 64  # 64^3 = 262,144 decoder queries per object
MIN_MESH_RESOLUTION = 8
MAX_OBJECTS = 128
# Largest |coordinate| (metres) of a scene point: float32, which the detector computes in, still resolves ~1 mm there
SCENE_LIMIT_M = 1e4
# The largest extent of one scan along x, y or z. The detector's ball queries compute squared distances in float32
# as |a|^2 - 2 a.b + |b|^2 about the scan's mean (model_core/nets/pointnet2.py), whose rounding grows as the
# square of the distance from it (about 1e-7 |p|^2): within 100 m (at most 173 m from the mean) it stays under 8%
# of the smallest search radius squared (0.2 m), under 1% within 50 m of the mean, while two rooms 1.4 km apart
# got 5 x 15 m "tables" and a room with a few points
# near a far corner of the 1e4 m range made onnxruntime index past the scan (a 500; a review on 2026-12-25).
# Indoor scans span 5-30 m (ScanNet, SUN RGB-D, the synthetic rooms); a scan in millimetres is refused here too.
SCENE_EXTENT_M = 100.0
# Chosen on 20 validation rooms (docs/scene.md, "Served detections"): with objectness alone and NMS at 0.25 the
# answer held 21.7 boxes for 10.5 objects a room (precision 0.41, recall 0.84); objectness x class probability with
# class-agnostic NMS at 0.1 holds 11.8 (precision 0.71, recall 0.80), half the objects to mesh.
SERVED_NMS_IOU = 0.1


@dataclass(frozen=True)
class SceneObject:
    label: str
    label_id: int
    score: float  # objectness probability x class_prob (what score_threshold applies to)
    class_prob: float  # probability of the label
    box: np.ndarray  # (7,) [cx, cy, cz, l, w, h, heading] in the caller's frame
    mesh: trimesh.Trimesh  # in the caller's frame
    mesh_source: str  # "encoder" | "class_mean" | "box"


@dataclass(frozen=True)
class SceneResult:
    objects: list[SceneObject]
    num_points: int  # points received
    detector_points: int  # points the detector saw
    model: dict[str, str]  # role -> "name:version"
    timing_ms: dict[str, float] = field(default_factory=dict)


class _Session:
    """One sha256-checked ONNX Runtime session of a manifest entry."""

    def __init__(self, name: str, entry: dict[str, Any], models_dir: Path, threads: int) -> None:
        self.session = open_session(name, entry, models_dir, threads)
        self.name = name
        self.entry = entry
        self.version = str(entry.get("version", "0"))
        self.inputs = [i.name for i in self.session.get_inputs()]
        self.outputs = [o.name for o in self.session.get_outputs()]  # the graph's order, whatever the manifest's

    def run(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        out = run_session(self.name, self.session, None, feeds)
        if not all(np.isfinite(o).all() for o in out):  # a fault of the model, not of the input
            raise RuntimeError(f"{self.name}: the network gave non-finite output for a valid input")
        return out


def _check_int(value: Any, name: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not lo <= value <= hi:
        raise ValueError(f"{name}: expected an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


def check_scene_points(points: Any, max_points: int) -> np.ndarray:
    """(N, 3) or (N, 6) float64 scene points: real numbers, finite (``as_points``), with room-scale coordinates."""
    try:
        arr = np.asarray(points)
    except (TypeError, ValueError) as e:
        raise ValueError(f"points: expected an (N, 3) or (N, 6) array of numbers ({e})") from None
    if arr.ndim != 2 or arr.shape[1] not in (3, 6):
        raise ValueError(f"points: expected shape (N, 3) xyz or (N, 6) xyz rgb, got {arr.shape}")
    if not 1 <= len(arr) <= max_points:
        raise ValueError(f"points: expected 1 to {max_points} points, got {len(arr)}")
    pts = as_points(arr, "points", dims=arr.shape[1])
    check_within(pts[:, :3], "points", SCENE_LIMIT_M, "room-scale coordinates in metres (subtract a local "
                 "origin from georeferenced scans)")
    extent = pts[:, :3].max(axis=0) - pts[:, :3].min(axis=0)  # (3,)
    if extent.max() > SCENE_EXTENT_M:
        axis = "xyz"[int(extent.argmax())]
        raise ValueError(f"points: the scan spans {extent.max():.6g} m along {axis}; expected an indoor scene in "
                         f"metres at most {SCENE_EXTENT_M:g} m across (crop it into rooms, remove far outliers, or "
                         "convert millimetres to metres)")
    return pts


class ScenePipeline:
    """Detector + shape encoder + decoder of a models folder, loaded once (sha256-checked)."""

    def __init__(self, models_dir: str | Path, threads: int = 2, max_input_points: int = 500_000) -> None:
        t0 = time.perf_counter()
        self.max_input_points = check_count(max_input_points, "max_input_points")
        models_dir = Path(models_dir)
        manifest = read_manifest(models_dir)
        found: dict[str, tuple[str, dict]] = {}
        for name, entry in manifest.get("models", {}).items():
            if entry.get("task") in TASKS:
                if entry["task"] in found:
                    raise ModelLoadError(f"models: two {entry['task']} entries in {MANIFEST} "
                                         f"({found[entry['task']][0]!r}, {name!r})")
                found[entry["task"]] = (name, entry)
        missing = [t for t in TASKS if t not in found]
        if missing:
            raise ModelLoadError(f"models: no {', '.join(missing)} entry in {models_dir / MANIFEST}")
        self.detector, self.encoder, self.decoder = (_Session(*found[t], models_dir, threads) for t in TASKS)
        lacking = [k for k in DETECTOR_OUTPUTS if k not in self.detector.outputs]
        if lacking:
            raise ModelLoadError(f"model {self.detector.name!r}: the graph has no output {', '.join(lacking)} "
                                 f"(it has {', '.join(self.detector.outputs)})")
        det = self.detector.entry["config"]
        self.classes: list[str] = list(det["classes"])
        self.mean_sizes = np.asarray(det["mean_sizes"], dtype=np.float64)
        self.num_points = int(det["num_points"])  # detector input (served density; training: train_num_points)
        self.fps_points = int(det["sa_points"][0])
        self.use_color = bool(det.get("use_color", False))
        enc = self.encoder.entry["config"]
        self.encoder_points = int(enc["num_points"])
        self.group_radius = float(enc.get("group_radius", 1.0))
        self.uses_features = "features" in self.encoder.inputs
        dec = self.decoder.entry["config"]
        self.class_means = np.asarray(dec["class_means"], dtype=np.float32)  # (NC, C)
        # a detector label indexes the class means: both must list the same classes, in the same order
        if list(dec.get("classes", self.classes)) != self.classes or len(self.class_means) != len(self.classes):
            raise ModelLoadError(f"models: the {self.decoder.name!r} class means are for {dec.get('classes')} "
                                 f"({len(self.class_means)} rows), the {self.detector.name!r} detector's classes "
                                 f"are {self.classes}; expected the same classes in the same order")
        self.extent = float(dec.get("extent", 0.55))
        self.load_ms = (time.perf_counter() - t0) * 1e3  # reading, checking and opening the files

    @property
    def model_versions(self) -> dict[str, str]:
        return {s.entry["task"]: f"{s.name}:{s.version}" for s in (self.detector, self.encoder, self.decoder)}

    def warmup(self) -> None:
        """One small room through the three models (at most ``max_input_points`` points, whatever the limit is);
        ModelLoadError when a graph fails on it."""
        rng = np.random.default_rng(0)
        pts = rng.uniform([-2, -2, 0], [2, 2, 2], size=(min(2000, self.max_input_points), 3))
        try:
            self.reconstruct(pts, score_threshold=0.0, max_objects=1, mesh_resolution=16)
        except RuntimeError as e:
            raise ModelLoadError(f"scene models: the warm-up reconstruction failed: {e}") from e

    def detector_points(self, pts: np.ndarray, seed: int = 0) -> np.ndarray:
        """The random subset of ``pts (N, 3 or 6)`` the detector reads for ``seed`` (``num_points`` rows)."""
        return pts[subsample_indices(len(pts), self.num_points, np.random.default_rng(seed))]

    def proposals(self, pts: np.ndarray, seed: int = 0) -> tuple[DecodedBoxes, np.ndarray]:
        """Every decoded proposal of one scan (before NMS or a threshold) and its feature (P, C_f)."""
        return self.proposals_of_subset(self.detector_points(pts, seed))

    def proposals_of_subset(self, sub: np.ndarray) -> tuple[DecodedBoxes, np.ndarray]:
        """`proposals` of points already drawn (``sub`` (M, 3 or 6), what the detector reads, in this order): an
        evaluation's own draw of a room's points goes through the served graph and decoding unchanged."""
        xyz = sub[:, :3]
        rgb = sub[:, 3:6] if (self.use_color and sub.shape[1] == 6) else None
        if self.use_color and rgb is None:
            rgb = np.full((len(xyz), 3), 127.5)
        model_in, fps_idx = detector_input(xyz, rgb, self.fps_points)
        # by the graph's own output names: JSON objects are unordered, and the manifest's "outputs" may come back
        # in another order (sorted keys) from any tool that rewrites it
        out = dict(zip(self.detector.outputs, self.detector.run(
            {"points": model_in[None].astype(np.float32), "fps_idx": fps_idx[None]}), strict=True))
        o = {k: v[0] for k, v in out.items()}
        dec = decode_boxes(o["center"], o["heading_scores"], o["heading_residuals"], o["size_scores"],
                           o["size_residuals"], o["sem_scores"], o["objectness"], self.mean_sizes)
        return dec, o["features"]

    def detect(self, pts: np.ndarray, score_threshold: float, max_objects: int, nms_iou: float | None = None,
               seed: int = 0, per_class_nms: bool = False) -> dict[str, np.ndarray]:
        """Detections of one scan: boxes (K, 7), labels, scores, objectness, class_prob, class_probs (K, NC), features
        (K, C_f) (``select_detections``).

        Served (default): score = objectness x class probability, class-agnostic NMS (one answer per physical
        object: a proposal labelled chair and one labelled sofa on the same seat are duplicates to a user).
        ``per_class_nms`` gives VoteNet's evaluation protocol instead (NMS within each class, ranked by objectness,
        score = objectness), which the AP numbers use with ``score * class_prob`` as the ranking. ``nms_iou``
        defaults to ``SERVED_NMS_IOU`` served and to VoteNet's 0.25 per class.
        """
        if nms_iou is None:
            nms_iou = VOTENET_NMS_IOU if per_class_nms else SERVED_NMS_IOU
        dec, features = self.proposals(pts, seed)
        return select_detections(dec, features, score_threshold, max_objects, nms_iou,
                                 score="objectness" if per_class_nms else "objectness_x_class",
                                 per_class_nms=per_class_nms)

    def embed(self, xyz: np.ndarray, boxes: np.ndarray, features: np.ndarray, seed: int = 0) -> np.ndarray:
        """(K, C) embeddings of the grouped, aligned points of each box."""
        if len(boxes) == 0:
            return np.zeros((0, self.class_means.shape[1]), dtype=np.float32)
        rng = np.random.default_rng(seed)
        groups = np.stack([group_object_points(xyz, b, self.encoder_points, self.group_radius, rng) for b in boxes])
        feeds = {"points": groups.astype(np.float32)}
        if self.uses_features:
            feeds["features"] = features.astype(np.float32)
        return self.encoder.run(feeds)[0]

    def decode(self, z: np.ndarray, resolution: int) -> np.ndarray:
        """(R^3,) decoder values of one embedding on the grid (negative inside): exact in the cells of the
        half-resolution grid the surface crosses, grown along the fine surface wherever it leaves them, and
        interpolated elsewhere (``scene_objects.coarse_to_fine_values``; fragments the half-resolution grid never
        touches can be lost, see docs/scene.md)."""
        zz = z[None].astype(np.float32)

        def field(q: np.ndarray) -> np.ndarray:
            return self.decoder.run({"queries": q[None].astype(np.float32), "z": zz})[0][0]

        # below 24^3 the coarse cells (> 1/10 of the box) would miss thin parts, and dense is cheap there anyway
        coarse = None if resolution >= 24 else resolution
        return coarse_to_fine_values(field, resolution, self.extent, coarse, dilate=0, grow=True)[0]

    def reconstruct(
        self,
        points: Any,
        score_threshold: float = 0.5,
        max_objects: int = 64,
        mesh_resolution: int = 32,
        seed: int = 0,
        stop: Callable[[], bool] | None = None,
    ) -> SceneResult:
        """Detect and mesh every object of one scan: points (N, 3) xyz or (N, 6) xyz rgb (0-255), z up, metres.

        score_threshold in [0, 1]; max_objects 1..``MAX_OBJECTS``; mesh_resolution
        ``MIN_MESH_RESOLUTION``..``MAX_MESH_RESOLUTION``; seed: an integer >= 0 (the detector's subset and the
        objects' resampling). stop: None or a callable, polled before the shape codes and before each object's
        mesh; when it returns True the work ends with ``TimeoutError`` (a server's deadline: the largest request,
        128 objects at 64^3, takes over a minute).
        Every argument is checked (``ValueError``) before any work.
        """
        t0 = time.perf_counter()
        pts = check_scene_points(points, self.max_input_points)
        number = int | float | np.integer | np.floating
        if isinstance(score_threshold, bool) or not isinstance(score_threshold, number) or not (
            0.0 <= score_threshold <= 1.0
        ):
            raise ValueError(f"score_threshold: expected a number in [0, 1], got {score_threshold!r}")
        max_objects = _check_int(max_objects, "max_objects", 1, MAX_OBJECTS)
        mesh_resolution = _check_int(mesh_resolution, "mesh_resolution", MIN_MESH_RESOLUTION, MAX_MESH_RESOLUTION)
        seed = check_count(seed, "seed", minimum=0)
        if stop is not None and not callable(stop):
            raise ValueError(f"stop: expected a callable or None, got {type(stop).__name__}")
        det = self.detect(pts, float(score_threshold), max_objects, seed=seed)
        t1 = time.perf_counter()
        n = len(det["boxes"])

        def check_stop(done: int) -> None:
            if stop is not None and stop():
                raise TimeoutError(f"reconstruct: stopped after {done} of {n} objects")

        check_stop(0)
        xyz = pts[:, :3]
        z = self.embed(xyz, det["boxes"], det["features"], seed=seed)
        t2 = time.perf_counter()
        objects = []
        for k in range(n):
            check_stop(k)
            box, label = det["boxes"][k], int(det["labels"][k])
            mesh, source = mesh_from_grid(self.decode(z[k], mesh_resolution), box, self.extent), "encoder"
            if len(mesh.faces) == 0:
                mesh, source = mesh_from_grid(self.decode(self.class_means[label], mesh_resolution), box,
                                              self.extent), "class_mean"
            if len(mesh.faces) == 0:
                mesh, source = box_mesh(box), "box"
            objects.append(SceneObject(self.classes[label], label, float(det["scores"][k]),
                                       float(det["class_prob"][k]), box.astype(np.float64), mesh, source))
        t3 = time.perf_counter()
        timing = {"detect": (t1 - t0) * 1e3, "encode": (t2 - t1) * 1e3, "mesh": (t3 - t2) * 1e3,
                  "total": (t3 - t0) * 1e3}
        return SceneResult(objects, len(pts), min(len(pts), self.num_points), self.model_versions, timing)
