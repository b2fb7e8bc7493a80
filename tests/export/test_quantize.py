"""Static int8 quantisation (export/quantize.py): a real int8 graph, fp32 output coordinates, close to its source,
loadable by the pipeline, and clear errors for a wrong source."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from export.completion import export_onnx, manifest_entry, parity, update_manifest
from export.quantize import coordinate_nodes, float_for_speed, quantize_completion
from model_core.nets.s2unet import S2UNet, S2UNetConfig
from model_core.pipelines.completion import CompletionPipeline
from model_core.pipelines.manifest import read_manifest, sha256_file

CFG = S2UNetConfig(num_coarse=64, up_ratio=18, latent=128, channels=32, refine=64, head_context=32, fold_head=24,
                    local_input=16, thickness=0.02)


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory):
    torch.manual_seed(0)
    net = S2UNet(CFG).eval()
    for branch in (net.refine.out, net.context.out, net.fold.out, net.local.to_feat, net.local.to_head,
                   net.thick.scale):  # trained branches, not their all-zero start
        torch.nn.init.normal_(branch.weight, std=0.05)
    root = tmp_path_factory.mktemp("models")
    path = export_onnx(net, root / "s2unet.onnx")
    entry = manifest_entry("s2unet", net, path, {"step": 0}, "7", None, parity(net, path, (37,)))
    update_manifest(root, "s2unet", entry)
    rng = np.random.default_rng(0)
    clouds = [rng.normal(scale=[0.25, 0.1, 0.1], size=(n, 3)) for n in (5, 60, 256, 900)]
    quantize_completion(root, clouds)
    return root


def test_the_result_is_an_int8_graph_recorded_in_the_manifest(models_dir):
    entries = read_manifest(models_dir)["models"]
    entry, src = entries["s2unet_int8"], entries["s2unet"]
    assert sha256_file(models_dir / entry["file"]) == entry["sha256"]
    assert entry["quantized_from"]["sha256"] == src["sha256"] and entry["version"] == "7"
    ops = {n.op_type for n in onnx.load(str(models_dir / entry["file"])).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops


def test_output_coordinates_stay_float(models_dir):
    """The nodes regressing the outputs are not quantised: no DequantizeLinear produces an output, and the dense
    cloud is not on a uint8 lattice."""
    model = onnx.load(str(models_dir / "s2unet_int8.onnx"))
    producer = {o: n for n in model.graph.node for o in n.output}
    assert all(producer[o.name].op_type != "DequantizeLinear" for o in model.graph.output)
    pipe = CompletionPipeline(models_dir, threads=1, names=("s2unet_int8",))
    x = np.random.default_rng(1).normal(scale=[0.25, 0.1, 0.1], size=(300, 3))
    dense = pipe.complete(x, num_points=1000).points
    assert len(np.unique(dense[:, 0])) > 512


def test_close_to_the_fp32_source_for_any_input_size(models_dir):
    both = CompletionPipeline(models_dir, threads=1)
    rng = np.random.default_rng(2)
    for n in (1, 37, 2048):
        x = rng.normal(scale=[0.25, 0.1, 0.1], size=(n, 3))
        a = both.models["s2unet"].run(x.astype(np.float32))[1]
        b = both.models["s2unet_int8"].run(x.astype(np.float32))[1]
        assert a.shape == b.shape
        assert np.abs(a - b).mean() < 0.05 * a.std(), n


def _preprocessed(models_dir, tmp_path):
    """The fp32 graph as quantize_completion walks it: shape-inferred, constants folded by ONNX Runtime."""
    from onnxruntime.quantization.shape_inference import quant_pre_process

    pre = tmp_path / "pre.onnx"
    quant_pre_process(str(models_dir / "s2unet.onnx"), str(pre), skip_symbolic_shape=True)
    return onnx.load(str(pre))


def test_coordinate_nodes_walk_back_to_the_regressing_layers(models_dir, tmp_path):
    names = coordinate_nodes(_preprocessed(models_dir, tmp_path))
    assert any("head.2" in n for n in names) and any("coarse/fc" in n for n in names)
    assert not any("expand/" in n for n in names)  # the expansion itself is quantised
    graph = _preprocessed(models_dir, tmp_path)
    producer = {out: n.name for n in graph.graph.node for out in n.output}
    topk = [n for n in graph.graph.node if n.op_type == "TopK"]
    assert len(topk) == 2 and all(producer[n.input[0]] in names for n in topk)  # both neighbour searches in fp32


def test_float_for_speed_keeps_attention_products_and_broadcast_adds(models_dir, tmp_path):
    pre = _preprocessed(models_dir, tmp_path)
    kind = {n.name: n.op_type for n in pre.graph.node}
    names = float_for_speed(pre)
    assert [kind[n] for n in names].count("Softmax") == 2  # one per up-feature operator
    assert [kind[n] for n in names].count("MatMul") == 4  # g^T f and h beta^T, twice
    assert {kind[n] for n in names} == {"Softmax", "MatMul", "Add", "Mul"}
    assert "/expand/up0/Add" in names  # per-point + per-copy codes, (B, C, P, 1) + (1, C, 1, r)
    assert not any("encoder" in n or "down" in n for n in names)  # 3-D and 2-D tensors: int8
    # recorded, and really fp32 in the int8 graph: no QuantizeLinear reads a Softmax
    entry = read_manifest(models_dir)["models"]["s2unet_int8"]
    assert set(names) <= set(entry["kept_float"])
    model = onnx.load(str(models_dir / "s2unet_int8.onnx"))
    softmax_out = {o for n in model.graph.node if n.op_type == "Softmax" for o in n.output}
    assert len(softmax_out) == 2
    assert not any(n.op_type == "QuantizeLinear" and n.input[0] in softmax_out for n in model.graph.node)
    assert sum(n.op_type == "Conv" for n in model.graph.node) > 10  # the layers stay quantised (QDQ around them)


def test_wrong_source_is_a_value_error(models_dir):
    with pytest.raises(ValueError, match="source: expected a completion model"):
        quantize_completion(models_dir, [np.zeros((3, 3))], source="votenet")  # not in the folder
    with pytest.raises(ValueError, match="is already quantised"):  # in the folder, but int8 already
        quantize_completion(models_dir, [np.zeros((3, 3))], source="s2unet_int8")
    with pytest.raises(ValueError, match="calibration"):
        quantize_completion(models_dir, [], source="s2unet")



def test_a_quantisation_whose_manifest_write_fails_leaves_the_old_int8_model(models_dir, tmp_path, request):
    """The new int8 graph replaces the old one only together with its entry: when the manifest write fails (a full
    disk), the old file is put back and still matches the manifest's sha256."""
    import shutil

    folder = shutil.copytree(models_dir, tmp_path / "models")
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    clouds = [np.random.default_rng(5).normal(scale=[0.25, 0.1, 0.1], size=(n, 3)) for n in (40, 400)]
    full_disk = request.getfixturevalue("full_disk")
    with pytest.raises(OSError, match="No space"):
        quantize_completion(folder, clouds, checks={})
    full_disk.undo()
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    entry = read_manifest(folder)["models"]["s2unet_int8"]
    assert sha256_file(folder / entry["file"]) == entry["sha256"]
