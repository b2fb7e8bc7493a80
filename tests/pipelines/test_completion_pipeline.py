"""The ONNX completion pipeline: frames round-trip, output sizes, validation before onnxruntime."""

from __future__ import annotations

import re

import numpy as np
import pytest

from model_core.geometry.boxes import Box3D
from model_core.geometry.frames import from_canonical, to_canonical
from model_core.pipelines.completion import CompletionPipeline
from model_core.pipelines.manifest import ModelLoadError


@pytest.fixture(scope="module")
def pipe(tiny_models_dir):
    p = CompletionPipeline(tiny_models_dir, threads=1)
    p.warmup()
    return p


BOX = Box3D(center=[12.0, -3.0, -0.98], size=[4.2, 1.7, 1.5], yaw=0.7)
TINY_BOX = Box3D(center=[12.0, -3.0, -0.98], size=[1e-6, 1e-6, 1e-6], yaw=0.0)  # under a centimetre: no vehicle
SMALL_BOX = Box3D(center=[12.0, -3.0, -0.98], size=[0.02, 0.02, 0.02], yaw=0.0)  # 0.5 m away is 25 box lengths


def test_sensor_frame_answer_is_the_canonical_answer_mapped_back(pipe):
    rng = np.random.default_rng(0)
    pts = BOX.center + rng.normal(scale=[1.0, 0.4, 0.3], size=(200, 3))
    sensor = pipe.complete(pts, BOX, num_points=512)
    canonical = pipe.complete(to_canonical(pts, BOX), None, num_points=512)
    assert sensor.frame == "sensor" and canonical.frame == "canonical"
    np.testing.assert_allclose(to_canonical(sensor.points, BOX), canonical.points, atol=1e-5)
    np.testing.assert_allclose(to_canonical(sensor.coarse, BOX), canonical.coarse, atol=1e-5)  # both clouds mapped
    assert not np.allclose(sensor.coarse, canonical.coarse, atol=1e-2)  # and really moved to the sensor frame
    assert sensor.fidelity == pytest.approx(canonical.fidelity, rel=1e-4)  # fidelity is a canonical-frame number


@pytest.mark.parametrize("n", [1, 2, 37, 5000])
@pytest.mark.parametrize("model", ["s2unet", "pcn"])
def test_any_input_size_gives_the_requested_output(pipe, n, model):
    pts = np.random.default_rng(n).normal(scale=0.2, size=(n, 3))
    out = pipe.complete(pts, None, model=model, num_points=700)
    assert out.points.shape == (700, 3) and out.input_points == n
    assert np.isfinite(out.points).all()
    assert len(np.unique(out.points, axis=0)) == 700  # FPS picks distinct points


def test_more_points_than_the_model_reads_are_thinned_by_fps_and_still_counted(pipe, monkeypatch):
    """Above the manifest's max_input_points the network gets an FPS subset of exactly that size, spread over the
    whole input; the answer still counts, and its fidelity still uses, every point."""
    net = pipe.models["s2unet"]
    seen = []
    run = net.run
    monkeypatch.setattr(net, "run", lambda x: seen.append(x) or run(x))
    n = net.max_input_points + 904
    pts = np.random.default_rng(4).normal(scale=0.2, size=(n, 3))
    out = pipe.complete(pts, None, model="s2unet", num_points=64)
    assert [len(x) for x in seen] == [net.max_input_points] and out.input_points == n
    subset = seen[0].astype(np.float64)
    assert len(np.unique(subset, axis=0)) == len(subset)  # distinct input points, not repeats
    # FPS, not the first rows: every input point is near the subset (within its spacing, not the cloud's extent)
    from scipy.spatial import cKDTree

    assert cKDTree(subset).query(pts)[0].max() < 0.5 * cKDTree(pts[: len(subset)]).query(pts)[0].max()
    seen.clear()
    pipe.complete(pts[:100], None, model="s2unet", num_points=64)
    assert [len(x) for x in seen] == [100]  # under the cap: every point


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        # num_points within the tiny models' range, and anchored patterns: "points" alone also matches the
        # num_points message, which the default 16384 would raise with these models
        ({"points": np.zeros((0, 3)), "num_points": 64}, r"^points: expected an \(N, 3\) array with N >= 1"),
        ({"points": np.full((4, 3), np.nan), "num_points": 64}, r"^points: expected finite values"),
        ({"points": np.zeros((4, 2)), "num_points": 64}, r"^points: expected an \(N, 3\) array"),
        ({"points": np.zeros((0, 3))}, r"^points: expected an \(N, 3\)"),  # checked before num_points
        ({"points": [[0, 0, 0]], "num_points": 0}, "num_points"),
        ({"points": [[0, 0, 0]], "num_points": 10**6}, "num_points"),
        ({"points": [[0, 0, 0]], "num_points": True}, "num_points"),  # not read as 1
        ({"points": [[0, 0, 0]], "num_points": 64.0}, "num_points"),
        ({"points": [[0, 0, 0]], "model": "x"}, "model"),
        ({"points": [[0, 0, 0]], "model": ["s2unet"]}, "model"),  # unhashable: was a TypeError
        ({"points": [[0, 0, 0]], "model": 0}, "model"),  # falsy: was the default model
        ({"points": [[0, 0, 0]], "model": ""}, "model"),
        ({"points": [[0, 0, 0]], "box": "box"}, "box"),
        ({"points": [[1e30, 0, 0], [0, 0, 0]], "num_points": 64}, "canonical object frame"),  # float32 overflow
        ({"points": [[30.0, 2.0, -1.0]], "num_points": 64}, "canonical object frame"),  # metres, no box
        ({"points": BOX.center + [[500.0, 0, 0]], "box": BOX, "num_points": 64}, "near its box"),
        ({"points": [[12.0, -3.0, -0.98], [12.5, -3.0, -1.0]], "box": TINY_BOX, "num_points": 64}, "vehicle's size"),
        ({"points": [[12.0, -3.0, -0.98], [12.5, -3.0, -1.0]], "box": SMALL_BOX, "num_points": 64}, "near its box"),
        ({"points": [[0, 0, 0]], "box": Box3D([0, 0, 0], [1e300, 1, 1], 0.0)}, "vehicle's size"),  # inf on the way back
        ({"points": [[1e6, 0, 0]], "box": Box3D([1e6, 0, 0], [4, 2, 1.5], 0.0)}, "centre within"),
    ],
)
def test_bad_input_is_a_value_error_before_onnxruntime(pipe, kwargs, match, monkeypatch):
    def no_inference(*args, **kwargs):
        raise AssertionError("inference ran on an input that should have been refused before it")

    for model in pipe.models.values():
        monkeypatch.setattr(model, "run", no_inference)
    with pytest.raises(ValueError, match=match):
        pipe.complete(**kwargs)
    with pytest.raises(ValueError, match=match):  # the checks a batch runs on every cloud before it runs any
        pipe.prepare(**kwargs)


def test_prepare_gives_the_model_and_the_canonical_points_without_inference(pipe, monkeypatch):
    pts = BOX.center + np.random.default_rng(0).normal(scale=0.5, size=(20, 3))
    monkeypatch.setattr(pipe.models["pcn"], "run", None)  # any inference would fail
    name, points, canonical = pipe.prepare(pts, box=BOX, model="pcn", num_points=64)
    assert name == "pcn" and np.array_equal(points, pts)
    np.testing.assert_allclose(from_canonical(canonical, BOX), pts, atol=1e-9)
    assert pipe.prepare((pts - BOX.center) / 10, num_points=64)[0] == pipe.default


def test_the_coordinate_limit_is_ten_car_lengths_in_either_frame(pipe):
    inside = np.array([[9.9, 0.0, 0.0], [0.0, -9.9, 0.0], [0.1, 0.0, 0.0]])
    assert np.isfinite(pipe.complete(inside, None, num_points=64).points).all()
    sensor = BOX.center + np.array([[9.9 * BOX.size[0], 0, 0], [0, 0, 0]])  # 9.9 box lengths along x
    assert np.isfinite(pipe.complete(sensor, BOX, num_points=64).points).all()
    with pytest.raises(ValueError, match=r"1 point\(s\) beyond it"):
        pipe.complete(inside * [1.02, 1.0, 1.0], None, num_points=64)


def test_degenerate_box_is_rejected():
    with pytest.raises(ValueError, match="size"):
        Box3D(center=[0, 0, 0], size=[4, 0, 1.5], yaw=0)


def test_corrupt_or_missing_model_fails_loading(tiny_models_dir, tmp_path):
    import shutil

    bad = tmp_path / "models"
    shutil.copytree(tiny_models_dir, bad)
    data = bytearray((bad / "s2unet.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / "s2unet.onnx").write_bytes(bytes(data))
    with pytest.raises(ModelLoadError, match="sha256"):
        CompletionPipeline(bad)
    (bad / "pcn.onnx").unlink()
    with pytest.raises(ModelLoadError, match="missing"):
        CompletionPipeline(bad, names=("pcn",))
    (bad / "pcn.onnx").mkdir()  # was a bare "[Errno 21] Is a directory", naming no model
    with pytest.raises(ModelLoadError, match=r"model 'pcn': .*pcn\.onnx is not a file"):
        CompletionPipeline(bad, names=("pcn",))
    with pytest.raises(ModelLoadError, match="manifest"):
        CompletionPipeline(tmp_path / "nowhere")


@pytest.mark.parametrize("text, word", [
    (b"[1, 2]", '"models" object'),
    (b'{"models": {"s2unet": "x"}}', "not an object"),
    (b'{"models": {"s2unet": {"task": "completion", "sha256": "0"}}}', '"file"'),
    (b'{"models": {"s2unet": {"task": "completion", "file": "a.onnx", "sha256": "0"}}}', "outputs.dense.shape"),
    # a missing or misspelled task left the model out without a word; a scene entry without its config was a KeyError
    (b'{"models": {"pcn": {"file": "a.onnx", "sha256": "0"}}}', "model 'pcn' has task None; expected one of"),
    (b'{"models": {"pcn": {"task": "complete", "file": "a.onnx", "sha256": "0"}}}', "has task 'complete'"),
    (b'{"models": {"v": {"task": "scene-detector", "file": "a.onnx", "sha256": "0"}}}', 'no "config" object'),
    (b"\xff\xfe", "UTF-8"),
])
def test_a_malformed_manifest_is_a_model_load_error(tmp_path, text, word):
    from model_core.pipelines.manifest import ModelLoadError, read_manifest

    (tmp_path / "manifest.json").write_bytes(text)
    with pytest.raises(ModelLoadError, match=re.escape(word)):
        read_manifest(tmp_path)
    with pytest.raises(ModelLoadError, match=re.escape(word)):  # the server's start-up reads it the same way
        CompletionPipeline(tmp_path)
