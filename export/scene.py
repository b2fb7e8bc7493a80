"""Scene checkpoints -> three ONNX graphs + manifest entries, each checked against PyTorch in ONNX Runtime.

- ``votenet.onnx`` (task "scene-detector"): ``points (1, N, 3 + F)``, ``fps_idx (1, M1)`` int64 -> the
  :class:`VoteNetOutput` fields plus ``features (1, P, C_f)``, the proposal features the SP encoder reads. The
  one FPS stays outside the graph (``pipelines.scene_decode.fps_indices``).
- ``shape_encoder.onnx`` (task "scene-encoder"): ``points (K, N, 3)`` in the unit box frame [+ ``features
  (K, C_f)`` for the skip-propagation encoder] -> ``z (K, C)``. The served encoder is a weakly supervised one
  (``train_weak``) or, without one, the prior's own encoder.
- ``shape_decoder.onnx`` (task "scene-decoder"): ``queries (1, M, 3)``, ``z (1, C)`` -> ``value (1, M)`` in
  [-1, 1], negative inside. The class-mean embeddings travel in its manifest entry's config.

What the pipeline needs to prepare the inputs (classes, mean sizes, detector input size, encoder input size,
grouping radius, grid extent) is written into the entries' ``config``, so serving needs no checkpoint.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from export.completion import check_target, installing, set_entries
from model_core.geometry.validation import check_count
from model_core.nets.shape_prior import CBNDecoder
from model_core.nets.votenet import VoteNet, VoteNetOutput
from model_core.pipelines.manifest import sha256_file
from model_core.synth.furniture import CLASSES

OPSET = 17


class DetectorGraph(nn.Module):
    """VoteNet's outputs plus the proposal features as (B, P, C_f), in one flat tuple."""

    def __init__(self, net: VoteNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, points: torch.Tensor, fps_idx: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out, feat = self.net.forward_with_features(points, fps_idx)
        return (*out, feat.transpose(1, 2))


DETECTOR_OUTPUTS = (*VoteNetOutput._fields, "features")


class FoldedDecoder(nn.Module):
    """The shape decoder's graph: ``CBNDecoder.forward_folded`` (batch norms folded into the convs)."""

    def __init__(self, decoder: CBNDecoder) -> None:
        super().__init__()
        self.decoder = decoder

    def forward(self, queries: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.decoder.forward_folded(queries, z)


def _export(module: nn.Module, args: tuple, path: Path, inputs: list[str], outputs: list[str],
            dynamic: dict[str, dict[int, str]]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(module.eval(), args, str(path), input_names=inputs, output_names=outputs,
                      dynamic_axes=dynamic, opset_version=OPSET, dynamo=False)
    return path


def _abs_diffs(path: Path, module: nn.Module, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
    """|ONNX Runtime - PyTorch| for each output of the exported `module` on `feeds`."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(None, feeds)
    with torch.no_grad():
        ref = module.eval()(*(torch.from_numpy(v) for v in feeds.values()))
    ref = ref if isinstance(ref, tuple) else (ref,)
    return [np.abs(a - b.numpy()) for a, b in zip(got, ref, strict=True)]


def _max_diff(path: Path, module: nn.Module, feeds: dict[str, np.ndarray]) -> float:
    return max(float(d.max()) for d in _abs_diffs(path, module, feeds))


def _detector_parity(path: Path, graph: nn.Module, feeds: dict[str, np.ndarray], tol: float) -> tuple[float, int]:
    """(max |ONNX - PyTorch| over the seeds, votes and every proposal that agrees, proposals that do not).

    A vote that lies within float rounding (~1e-6) of a proposal's ball-query radius can fall inside the group in
    one runtime and outside it in the other; that proposal's whole row then differs, which is an input-dependent
    tie, not an export error. Such proposals are counted (the caller bounds the count), the rest must agree.
    """
    diffs = dict(zip(DETECTOR_OUTPUTS, _abs_diffs(path, graph, feeds), strict=True))
    per_point = ("seed_xyz", "vote_xyz")
    rows = np.stack([d.reshape(d.shape[1], -1).max(1) for k, d in diffs.items() if k not in per_point])  # (K, P)
    tied = rows.max(0) > tol  # (P,)
    worst = max(max(float(diffs[k].max()) for k in per_point), float(rows[:, ~tied].max(initial=0.0)))
    return worst, int(tied.sum())


def _scene_input(n: int, m1: int, in_features: int, seed: int) -> dict[str, np.ndarray]:
    from model_core.pipelines.scene_decode import fps_indices

    rng = np.random.default_rng(seed)
    xyz = rng.uniform([-3, -3, 0], [3, 3, 2.5], size=(n, 3))
    feats = [xyz, xyz[:, 2:3]] + ([rng.uniform(0, 1, (n, 3))] if in_features == 4 else [])
    return {"points": np.concatenate(feats, axis=1)[None].astype(np.float32),
            "fps_idx": fps_indices(xyz, m1)[None]}


def _entry(task: str, arch: str, path: Path, version: str, config: dict, inputs: dict, outputs: dict,
           parity: dict[str, float], training: dict, metrics: dict | None) -> dict[str, Any]:
    return {"task": task, "arch": arch, "version": version, "file": path.name, "sha256": sha256_file(path),
            "bytes": path.stat().st_size, "config": config, "inputs": inputs, "outputs": outputs,
            "frame": "scene frame (z up, metres); the shape networks work in each object's unit box frame",
            "training_data": training.get("data", "synthetic"), "training": training,
            "parity_max_abs_diff": parity, "metrics": metrics or {}}


def export_scene(detector_ckpt: str | Path, prior_ckpt: str | Path, weak_ckpt: str | Path | None,
                 models_dir: str | Path = "models", version: str = "1", metrics: dict | None = None,
                 tolerance: float = 1e-3, detector_points: int | None = None) -> dict[str, dict]:
    """Export the detector, the served shape encoder and the decoder into ``models_dir``; returns the entries.

    ``detector_points``: how many points of a scan the served detector reads (default: its training density); the
    manifest keeps both (``num_points`` served, ``train_num_points``).

    The three checkpoints and the manifest entries are checked before anything is written; the graphs are written
    to a folder beside the models and moved in only once every parity check has passed.
    """
    from model_core.train.scene import load_detector, load_shape_prior, load_weak

    models_dir = Path(models_dir)
    if models_dir.exists() and not models_dir.is_dir():
        raise ValueError(f"models_dir: {models_dir} is a file; expected a folder")
    for name, file, task in (("votenet", "votenet.onnx", "scene-detector"),
                             ("shape-encoder", "shape_encoder.onnx", "scene-encoder"),
                             ("shape-decoder", "shape_decoder.onnx", "scene-decoder")):
        check_target(models_dir, name, file, task)
    detector, det_ckpt = load_detector(detector_ckpt)
    det_train = det_ckpt.get("train_config", {})
    cfg = detector.cfg
    train_points = int(det_train.get("num_points", 16384))
    served_points = train_points if detector_points is None else check_count(
        detector_points, "detector_points", minimum=cfg.sa_points[0])
    prior, prior_ck = load_shape_prior(prior_ckpt)  # the decoder's training record (and, without weak, the prior)
    if weak_ckpt is not None:
        encoder, weak_prior, weak = load_weak(weak_ckpt)
        own = prior.state_dict()
        theirs = weak_prior.state_dict()
        if own.keys() != theirs.keys() or any(not torch.equal(own[k], theirs[k]) for k in own):
            raise ValueError(f"weak: {weak_ckpt} was trained on another shape prior than --prior {prior_ckpt} "
                             f"(its record: {weak['weak'].get('prior_ckpt')}); expected the prior it decodes with")
        prior = weak_prior
        variant = weak["weak"]["variant"]
        wcfg = weak.get("train_config", {})
        if float(wcfg.get("crop_scale") or 0.0) > 0:  # the served pipeline groups the ball alone
            raise ValueError(f"weak: {weak_ckpt} was trained on points cropped to each box (crop_scale = "
                             f"{wcfg['crop_scale']}); expected an encoder trained on the ball of group_radius "
                             "(crop_scale = 0), the grouping the served pipeline does")
        enc_points, radius = int(wcfg.get("object_points", 2048)), float(wcfg.get("group_radius", 1.0))
        enc_arch = {"pe": "respointnet-pe", "sp": "skip-propagation"}[variant] + f"-{weak['weak']['target']}"
        enc_training = {"steps": weak.get("step"), "config": wcfg, "weak": weak["weak"]}
    else:
        encoder, variant = prior.encoder, "prior"
        enc_points = int(prior_ck["train_config"].get("encoder_points") or prior_ck["train_config"]["n_surface"])
        radius, enc_arch, enc_training = 1.0, "respointnet-prior", {"steps": prior_ck.get("step")}
    models_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=models_dir, prefix=".export-") as staging:
        entries = _export_all(Path(staging), detector, det_ckpt, det_train, train_points, served_points, prior,
                              prior_ck, encoder, variant, enc_points, radius, enc_arch, enc_training, version,
                              metrics, tolerance)
        # the three graphs and their entries go in together: a failed manifest write puts the old files back
        with installing([(Path(staging) / e["file"], models_dir / e["file"]) for e in entries.values()]):
            set_entries(models_dir, entries)
    return entries


def _export_all(models_dir: Path, detector: VoteNet, det_ckpt: dict, det_train: dict, train_points: int,
                served_points: int, prior: Any, prior_ck: dict, encoder: nn.Module, variant: str, enc_points: int,
                radius: float, enc_arch: str, enc_training: dict, version: str, metrics: dict | None,
                tolerance: float) -> dict[str, dict]:
    """The three graphs written into ``models_dir`` (a staging folder) and their checked manifest entries."""
    cfg = detector.cfg
    entries: dict[str, dict] = {}

    # detector
    graph = DetectorGraph(detector)
    path = _export(graph, tuple(torch.from_numpy(v) for v in _scene_input(3000, cfg.sa_points[0],
                                                                          cfg.in_features, 0).values()),
                   models_dir / "votenet.onnx", ["points", "fps_idx"], list(DETECTOR_OUTPUTS),
                   {"points": {1: "N"}})
    par, tied = {}, {}
    for n in sorted({2500, train_points, served_points}):
        par[str(n)], tied[str(n)] = _detector_parity(path, graph, _scene_input(n, cfg.sa_points[0], cfg.in_features, n),
                                                     tolerance)
    if max(tied.values()) > cfg.num_proposals // 100:
        raise RuntimeError(f"parity: votenet: {tied} of {cfg.num_proposals} proposals differ (expected <= 1%)")
    p, nh, nc = cfg.num_proposals, cfg.num_heading_bins, cfg.num_classes
    shapes = {"seed_xyz": [1, cfg.sa_points[1], 3], "vote_xyz": [1, cfg.sa_points[1], 3],
              "proposal_xyz": [1, p, 3], "objectness": [1, p, 2], "center": [1, p, 3], "heading_scores": [1, p, nh],
              "heading_residuals": [1, p, nh], "size_scores": [1, p, nc], "size_residuals": [1, p, nc, 3],
              "sem_scores": [1, p, nc], "features": [1, p, cfg.agg_mlp[-1]]}
    entries["votenet"] = _entry(
        "scene-detector", "votenet", path, version,
        {**detector.config_dict(), "classes": list(CLASSES), "num_points": served_points,
         "train_num_points": train_points, "use_color": bool(det_train.get("use_color", False))},
        {"points": {"dtype": "float32", "shape": [1, "N", 3 + cfg.in_features]},
         "fps_idx": {"dtype": "int64", "shape": [1, cfg.sa_points[0]]}},
        {k: {"dtype": "float32", "shape": shapes[k]} for k in DETECTOR_OUTPUTS}, par,
        {"steps": det_ckpt.get("step"), "config": det_train}, (metrics or {}).get("detector"))
    entries["votenet"]["parity_tied_proposals"] = tied

    # encoder
    rng = np.random.default_rng(1)
    c_f = cfg.agg_mlp[-1]
    if variant == "sp":
        ex = (torch.rand(2, enc_points, 3) - 0.5, torch.randn(2, c_f))
        names, dyn = ["points", "features"], {"points": {0: "K", 1: "N"}, "features": {0: "K"}}
    else:
        ex = (torch.rand(2, enc_points, 3) - 0.5,)
        names, dyn = ["points"], {"points": {0: "K", 1: "N"}}
    path = _export(encoder, ex, models_dir / "shape_encoder.onnx", names, ["z"], dyn)
    feeds = {"points": rng.uniform(-0.6, 0.6, (3, enc_points, 3)).astype(np.float32)}
    if variant == "sp":
        feeds["features"] = rng.normal(size=(3, c_f)).astype(np.float32)
    par = {str(enc_points): _max_diff(path, encoder, feeds)}
    inputs = {"points": {"dtype": "float32", "shape": ["K", enc_points, 3], "frame": "unit box"}}
    if variant == "sp":
        inputs["features"] = {"dtype": "float32", "shape": ["K", c_f]}
    entries["shape-encoder"] = _entry(
        "scene-encoder", enc_arch, path, version,
        {"variant": variant, "num_points": enc_points, "group_radius": radius, "c_dim": prior.cfg.c_dim},
        inputs, {"z": {"dtype": "float32", "shape": ["K", prior.cfg.c_dim]}}, par, enc_training,
        (metrics or {}).get("encoder"))

    # decoder (+ class means), exported with its batch norms folded into the convs (same values, ~1.4x faster)
    dec = prior.decoder
    path = _export(FoldedDecoder(dec), (torch.rand(1, 64, 3) - 0.5, torch.randn(1, prior.cfg.c_dim)),
                   models_dir / "shape_decoder.onnx", ["queries", "z"], ["value"], {"queries": {1: "M"}})
    q = rng.uniform(-0.55, 0.55, (1, 32**3, 3)).astype(np.float32)
    par = {str(q.shape[1]): _max_diff(path, dec, {"queries": q, "z": prior.class_means[:1].numpy()})}
    entries["shape-decoder"] = _entry(
        "scene-decoder", "cbn-decoder", path, version,
        {**prior.config_dict(), "classes": list(CLASSES), "extent": 0.55,
         "class_means": prior.class_means.numpy().round(6).tolist()},
        {"queries": {"dtype": "float32", "shape": [1, "M", 3], "frame": "unit box"},
         "z": {"dtype": "float32", "shape": [1, prior.cfg.c_dim]}},
        {"value": {"dtype": "float32", "shape": [1, "M"]}}, par,
        {"steps": prior_ck.get("step"), "config": prior_ck.get("train_config")}, (metrics or {}).get("decoder"))

    for name, e in entries.items():
        worst = max(e["parity_max_abs_diff"].values())
        if worst > tolerance:
            raise RuntimeError(f"parity: {name}: ONNX Runtime and PyTorch differ by {worst:.2e} (> {tolerance})")
    return entries


def metrics_for(result: dict[str, Any], weak_ckpt: str | Path | None) -> dict[str, dict]:
    """Headline numbers for the three entries from ``docs/results/scene.json``.

    The detector gets mAP@0.25 / @0.5; the encoder the overall shape metrics of the method whose name maps to
    ``weak_ckpt`` in the evaluation (``result["weak"]``), else of the class-mean baseline.
    """
    try:
        ap25, ap50 = result["ap25"]["mAP"], result["ap50"]["mAP"]
    except (KeyError, TypeError):
        raise ValueError("metrics: expected the JSON written by `python -m model_core.evaluate scene` (with ap25 and "
                         "ap50 mAP)") from None
    src = {"source": "docs/results/scene.json", "scenes": result.get("scenes"), "split": result.get("split")}
    det = {**src, "mAP@0.25": ap25, "mAP@0.5": ap50}
    method = next((n for n, p in result.get("weak", {}).items() if weak_ckpt and Path(p) == Path(weak_ckpt)),
                  "class_mean")
    shapes = {m: v.get("overall") for m, v in result.get("shapes", {}).get(method, {}).items()}
    return {"detector": det, "encoder": {**src, "method": method, **shapes},
            "decoder": {**src, "class_mean": {m: v.get("overall") for m, v in
                                              result.get("shapes", {}).get("class_mean", {}).items()}}}
