"""Static int8 quantisation of an exported completion model (ONNX Runtime QDQ), recorded as its own manifest entry.

    python -m export quantize --model s2unet --data data/cars-v1            # -> models/s2unet_int8.onnx

The fp32 graph in the models folder is quantised after the fact (no retraining): weights to int8 per tensor,
activations to uint8 with ranges calibrated (min / max) on partials drawn by the *training* sampler of the cars
dataset (never the validation or test split). Every op ONNX Runtime can run in int8 is quantised, so that the dense
(1024 x 18 copies x 64 channels) tensors stay in int8 from one layer to the next, except the nodes that compute
output coordinates (`coordinate_nodes`): a uint8 coordinate would put the points on a ~4 mm lattice, which PU-GAN
uniformity at 0.4 % sees at once; and the nodes whose int8 kernels are slower than fp32 ones (`float_for_speed`:
broadcasting adds onto the dense tensor, the group attention's small batched products). It runs about 2x faster
than the fp32 graph with AVX-512 VNNI / AMX, 1.6-1.8x on AVX2-only AMD EPYC hosts and only ~1.2x on a Zen 2 one
(README, docs/performance.md); its held-out quality is in docs/completion.md.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from onnxruntime.quantization import CalibrationDataReader

from export.completion import check_target, installing, metrics_for, update_manifest
from model_core.pipelines.manifest import read_manifest, sha256_file

# ops quantised in QDQ form (ONNX Runtime fuses each DQ -> op -> Q into one int8 kernel, or drops Q/DQ pairs
# around data-movement ops)
QUANTIZED_OPS = ("Conv", "MatMul", "Gemm", "Add", "Mul", "Relu", "Transpose", "Softmax", "Concat", "Expand",
                 "Unsqueeze", "Squeeze", "Reshape", "Max", "GatherElements")
# layers whose output is a learned quantity in its own right: the walk back from an output stops after them
LAYER_OPS = frozenset({"Conv", "Gemm", "MatMul"})


def _walk(tensors: list[str], nodes_of, onward, seen: set[str]) -> list[str]:
    """Names of the nodes reached from `tensors`: `nodes_of(tensor)` gives a tensor's next nodes, `onward(node)` the
    tensors to go on from; the walk stops after a Conv / Gemm / MatMul. `seen` is shared between walks."""
    out: list[str] = []
    while tensors:
        for node in nodes_of(tensors.pop()):
            if node.name in seen:
                continue
            seen.add(node.name)
            out.append(node.name)
            if node.op_type not in LAYER_OPS:
                tensors.extend(onward(node))
    return out


def coordinate_nodes(model: Any) -> list[str]:
    """Names of the nodes that must stay fp32 so that coordinates do: the nodes that compute the graph's outputs
    (walking back from every output through element-wise and shape nodes, up to and including the first Conv /
    Gemm / MatMul on each path, the layer that regresses them); the non-layer nodes that read those coordinates
    (the coarse cloud's kNN distances, gathers and transposes: a quantised reader would put a QuantizeLinear /
    DequantizeLinear pair on the coordinate tensor itself, which every reader then shares); and the nodes that
    read the input points, up to and including the first layer; and the distances a TopK ranks to find neighbours."""
    producer = {out: node for node in model.graph.node for out in node.output}
    readers: dict[str, list[Any]] = {}
    for node in model.graph.node:
        for name in node.input:
            readers.setdefault(name, []).append(node)
    seen: set[str] = set()
    # back from the outputs to the layers that regress them
    keep = _walk([o.name for o in model.graph.output], lambda t: [producer[t]] if t in producer else [],
                 lambda n: list(n.input), seen)
    coords = {out for node in model.graph.node if node.name in seen for out in node.output}
    keep += [n.name for n in model.graph.node
             if n.name not in seen and n.op_type not in LAYER_OPS and set(n.input) & coords]
    # the input coordinates, forward to the first layer on each path (a uint8 input would be clipped to the
    # calibrated range and put on the same ~4 mm lattice)
    keep += _walk([i.name for i in model.graph.input], lambda t: readers.get(t, []), lambda n: list(n.output), seen)
    # the neighbour searches: the distances each TopK ranks, back to the coordinates they are computed from (a
    # uint8 distance ties neighbours on its lattice, and a search padded with a large penalty would share one
    # range between the penalty and the real distances); the walk stops at weight layers and at kept nodes
    params = {i.name for i in model.graph.initializer}
    todo = [n.input[0] for n in model.graph.node if n.op_type == "TopK"]
    while todo:
        node = producer.get(todo.pop())
        if node is None or node.name in seen or (node.op_type in LAYER_OPS and set(node.input) & params):
            continue
        seen.add(node.name)
        keep.append(node.name)
        todo.extend(node.input)
    return keep


def _shapes(model: Any) -> dict[str, list]:
    """Tensor name -> inferred shape (ints, or names for symbolic dimensions) of a shape-inferred model."""
    out = {i.name: list(i.dims) for i in model.graph.initializer}
    for v in [*model.graph.value_info, *model.graph.input, *model.graph.output]:
        out[v.name] = [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
    return out


def float_for_speed(model: Any) -> list[str]:
    """Names of the nodes of a shape-inferred graph that stay fp32 because ONNX Runtime's int8 kernels for them are
    slower than fp32 ones on the dense (B, C, P, r) tensors (docs/ort_vs_eager.md, measured variants):
    the group attention's products of two activations (MatMul of rank 4: 1024 (r x r) maps per sample) and its
    Softmax; element-wise Add / Mul producing a 4-D tensor that broadcast one input onto it (QLinearAdd /
    QLinearMul with a broadcast run element by element; in fp32 they are vectorised) or that read an fp32 node's
    output (quantising it would only add a QuantizeLinear / DequantizeLinear pair)."""
    shapes = _shapes(model)
    params = {i.name for i in model.graph.initializer}
    producer = {out: node for node in model.graph.node for out in node.output}
    keep: list[str] = []

    def rank(name: str) -> int:
        return len(shapes.get(name, []))

    def reads_float(node: Any) -> bool:
        for name in node.input:
            src = producer.get(name)
            while src is not None and src.op_type in ("Transpose", "Reshape", "Unsqueeze", "Squeeze"):
                src = producer.get(src.input[0])
            if src is not None and src.name in keep:
                return True
        return False

    for node in model.graph.node:  # graph order: a node's producers come before it
        out_rank = rank(node.output[0])
        if node.op_type == "Softmax" or (node.op_type == "MatMul" and out_rank == 4
                                         and not set(node.input) & params):
            keep.append(node.name)
        elif node.op_type in ("Add", "Mul") and out_rank == 4:
            broadcast = any(shapes.get(i) != shapes.get(node.output[0]) for i in node.input)
            if broadcast or reads_float(node):
                keep.append(node.name)
    return keep


def calibration_inputs(data_dir: str | Path, count: int = 64, seed: int = 0) -> list[np.ndarray]:
    """`count` partials (N, 3) from the training sampler of the cars dataset (LiDAR and depth, thinned alike)."""
    from model_core.data.cars import CarShards

    if count < 1:
        raise ValueError(f"count: expected >= 1 calibration inputs, got {count}")
    data = CarShards(data_dir, split="train")
    rng = np.random.default_rng(seed)
    return [np.asarray(data.sample(rng)[0], np.float32) for _ in range(count)]


class _Reader(CalibrationDataReader):
    """A calibration data reader over a list of (N, 3) clouds."""

    def __init__(self, clouds: list[np.ndarray]) -> None:
        self._it = iter([{"points": np.asarray(c, np.float32)[None]} for c in clouds])

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)


def parity_clouds(data_dir: str | Path | None = None, count: int = 8, seed: int = 0) -> dict[str, np.ndarray]:
    """Inputs on which int8 is compared with fp32: `count` validation partials (the data the model is for; never
    used for calibration) and, as the export parity check does, Gaussian clouds of 37 and 2048 points, which reach
    beyond the canonical box and so show what happens outside the calibrated ranges."""
    rng = np.random.default_rng(seed)
    clouds = {f"gaussian {n}": (rng.normal(size=(n, 3)) * [0.25, 0.1, 0.1]).astype(np.float32) for n in (37, 2048)}
    if data_dir is not None:
        from model_core.data.cars import CarShards

        val = CarShards(data_dir, split="val")
        for q in np.linspace(0, len(val) - 1, count).astype(int):
            clouds[f"validation partial {q}"] = np.asarray(val.partials[q], np.float32)
    return clouds


def parity_vs_float(fp32_path: Path, int8_path: Path, clouds: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Per input: the input size, mean and max |int8 - fp32| of the dense output (canonical units, point by point:
    dense point m is copy j of coarse point p in both) and the Chamfer-L1 distance between the two dense clouds."""
    import onnxruntime as ort

    from model_core.geometry.metrics import chamfer_l1

    ref, quant = (ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]) for p in (fp32_path, int8_path))
    out = {}
    for key, x in clouds.items():
        a, b = (s.run(["dense"], {"points": x[None].astype(np.float32)})[0][0] for s in (ref, quant))
        out[key] = {"points": int(len(x)), "mean_abs": float(np.abs(a - b).mean()),
                    "max_abs": float(np.abs(a - b).max()),
                    "chamfer_l1": float(chamfer_l1(a.astype(np.float64), b.astype(np.float64)))}
    return out


def quantize_completion(models_dir: str | Path, calibration: list[np.ndarray], source: str = "s2unet",
                        name: str | None = None, version: str | None = None,
                        metrics: dict[str, Any] | None = None,
                        checks: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """Quantise manifest entry `source` of `models_dir` into `<name>.onnx` (default `<source>_int8`) and record it."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    models_dir = Path(models_dir)
    src, name = check_source(models_dir, source, name)
    if not calibration:
        raise ValueError("calibration: expected at least one (N, 3) cloud")
    fp32_path, out = models_dir / src["file"], models_dir / f"{name}.onnx"
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=True)
        graph = onnx.load(str(pre))
        keep_float = coordinate_nodes(graph)
        keep_float += [n for n in float_for_speed(graph) if n not in keep_float]
        staged = Path(tmp) / out.name  # moved into the models folder only once it is complete
        quantize_static(str(pre), str(staged), _Reader(calibration), quant_format=QuantFormat.QDQ,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=False,
                        op_types_to_quantize=list(QUANTIZED_OPS), nodes_to_exclude=keep_float,
                        calibrate_method=CalibrationMethod.MinMax)
        parity_int8 = parity_vs_float(fp32_path, staged, checks if checks is not None else parity_clouds())
        tmp_out = out.with_name(f".{out.stem}.tmp.onnx")
        try:
            tmp_out.write_bytes(staged.read_bytes())
            with installing([(tmp_out, out)]):  # the old file comes back if the manifest cannot be written
                entry = _entry(src, source, out, version, calibration, keep_float, parity_int8, metrics)
                update_manifest(models_dir, name, entry)
        finally:
            tmp_out.unlink(missing_ok=True)
    return entry


def _entry(src: dict[str, Any], source: str, out: Path, version: str | None,
           calibration: list[np.ndarray], keep_float: list[str], parity_int8: dict[str, dict[str, float]],
           metrics: dict[str, Any] | None) -> dict[str, Any]:
    """The manifest entry of the int8 model ``out`` quantised from entry ``source`` (``src``)."""
    entry = {k: v for k, v in src.items() if k not in ("parity_max_abs_diff", "metrics")}
    entry.update({
        "version": version or src.get("version", "1"),
        "file": out.name,
        "sha256": sha256_file(out),
        "bytes": out.stat().st_size,
        "precision": ("int8 weights, uint8 activations (static QDQ, min-max calibration); output coordinates and "
                      "the nodes listed in kept_float fp32"),
        "quantized_from": {"name": source, "file": src["file"], "sha256": src["sha256"],
                           "version": src.get("version")},
        "calibration": {"inputs": len(calibration), "points": [int(len(c)) for c in calibration],
                        "source": "training sampler of the cars dataset (train split)"},
        "kept_float": keep_float,
        "parity_vs_fp32": parity_int8,
        "metrics": metrics or {},
    })
    return entry


def check_source(models_dir: Path, source: str, name: str | None) -> tuple[dict[str, Any], str]:
    """(manifest entry of `source`, the result's name) after checking, from the manifest alone, that `source` is an
    fp32 completion model whose file is there and that `name` does not overwrite it or another kind of entry."""
    from model_core.pipelines.manifest import ModelLoadError

    try:
        entries = read_manifest(models_dir).get("models", {})
    except ModelLoadError as e:
        raise ValueError(f"{e}; expected the models folder of `python -m export completion` (--models-dir)") from None
    have = sorted(k for k, v in entries.items() if v.get("task") == "completion" and "quantized_from" not in v)
    src = entries.get(source, {})
    if src.get("task") != "completion":
        raise ValueError(f"source: expected a completion model of {models_dir / 'manifest.json'} ({have}), "
                         f"got {source!r}")
    if "quantized_from" in src:
        raise ValueError(f"source: {source!r} is already quantised (from {src['quantized_from'].get('name')!r}); "
                         f"expected an fp32 model ({have})")
    if not (models_dir / src.get("file", "")).is_file():
        raise ValueError(f"source: {models_dir / src.get('file', '?')} (the file of {source!r}) does not exist; "
                         "expected the exported fp32 model (`python -m export completion`)")
    name = name or f"{source}_int8"
    if name == source:
        raise ValueError(f"name: expected a name other than the source's {source!r} (it would overwrite the fp32 "
                         f"model), e.g. {source}_int8")
    check_target(models_dir, name, f"{name}.onnx", "completion", src.get("arch"))
    return src, name


def quantize_cli(models_dir: str, model: str, data: str, name: str | None, count: int, version: str | None,
                 metrics_file: str | None) -> dict[str, Any]:
    from model_core.train.checks import check_dataset, read_json

    # everything is checked before the calibration data are read
    _, name = check_source(Path(models_dir), model, name)
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"calibration: expected an integer >= 1 calibration inputs, got {count!r}")
    check_dataset(data, ("train", "val"), "cars")
    metrics = metrics_for(read_json(metrics_file, "metrics"), name, metrics_file) if metrics_file else None
    return quantize_completion(models_dir, calibration_inputs(data, count), model, name, version, metrics,
                               parity_clouds(data))
