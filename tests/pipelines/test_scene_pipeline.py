"""The ONNX scene pipeline over the repository's models: every argument is checked before any work, and a network
that gives NaN is a RuntimeError (a model fault), not a fallback mesh."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model_core.pipelines.scene import ScenePipeline

MODELS = Path(__file__).resolve().parents[2] / "models"


@pytest.fixture(scope="module")
def pipe() -> ScenePipeline:
    if not (MODELS / "shape_decoder.onnx").exists():
        pytest.skip(f"no scene models in {MODELS}")
    return ScenePipeline(MODELS, threads=1)


def _room() -> np.ndarray:
    return np.random.default_rng(0).uniform([-2, -2, 0], [2, 2, 2], size=(2000, 3))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"seed": 1.5}, "seed"),
        ({"seed": "a"}, "seed"),
        ({"seed": -1}, "seed"),
        ({"seed": True}, "seed"),
        ({"stop": 5}, "stop"),
        ({"points": [["1", "2", "3"]]}, "points: expected a numeric array"),  # numeric strings
        ({"points": [[True, False, True]]}, "points: expected a numeric array"),
        ({"points": np.array([[1.0, 2.0, 3.0]], dtype=object)}, "points: expected a numeric array"),
        ({"points": [[1 + 2j, 0, 0]]}, "points: expected a real-valued array"),  # was: imaginary part dropped
    ],
)
def test_reconstruct_checks_every_argument_before_any_work(pipe, monkeypatch, kwargs, match):
    def detect(*args, **kw):
        raise AssertionError("detection ran before the arguments were checked")

    monkeypatch.setattr(pipe, "detect", detect)
    args = {"points": _room(), **kwargs}
    with pytest.raises(ValueError, match=match):
        pipe.reconstruct(args.pop("points"), score_threshold=0.0, max_objects=1, mesh_resolution=8, **args)


@pytest.mark.parametrize("kind", [np.float32, np.float64, np.int64])
def test_numpy_scalars_are_numbers_for_score_threshold(pipe, kind):
    # np.float32(0.5) was refused as "expected a number in [0, 1]"; the threshold must also take effect: a
    # threshold between the scan's detection scores keeps some of them and not all, the same as the plain float
    room = _room()
    scores = pipe.detect(room, score_threshold=0.0, max_objects=64)["scores"]
    # an integer threshold can only be 0 (every detection kept) or 1 (none): 0, so that the answer is not empty
    threshold = kind(np.median(scores)) if kind is not np.int64 else kind(0)
    want = pipe.detect(room, score_threshold=float(threshold), max_objects=64)["scores"]
    if kind is not np.int64:
        assert 0 < len(want) < len(scores)
    else:
        assert len(want) == len(scores) > 0
    got = pipe.reconstruct(room, score_threshold=threshold, max_objects=64, mesh_resolution=8).objects
    assert len(got) == len(want)
    np.testing.assert_allclose(sorted(o.score for o in got), sorted(want), rtol=1e-6)
    assert all(o.score > threshold for o in got)


@pytest.mark.parametrize("value", [0, -5, 1.5, True, None])
def test_max_input_points_is_checked_at_construction(value):
    with pytest.raises(ValueError, match="max_input_points"):
        ScenePipeline(MODELS, threads=1, max_input_points=value)


class _NaNSession:
    """An ONNX session whose every output is NaN."""

    def __init__(self, session) -> None:
        self.session = session

    def run(self, names, feeds):
        return [np.full_like(o, np.nan) for o in self.session.run(names, feeds)]


@pytest.mark.parametrize("role", ["detector", "encoder", "decoder"])
def test_non_finite_network_output_is_a_runtime_error_not_a_fallback_mesh(pipe, monkeypatch, role):
    assert len(pipe.reconstruct(_room(), score_threshold=0.0, max_objects=1, mesh_resolution=8).objects) == 1
    session = getattr(pipe, role)
    monkeypatch.setattr(session, "session", _NaNSession(session.session))
    with pytest.raises(RuntimeError, match="non-finite output"):
        pipe.reconstruct(_room(), score_threshold=0.0, max_objects=1, mesh_resolution=8)


def _scene_models(tmp_path: Path, edit) -> Path:
    """A models folder with the scene models and a manifest of their entries after ``edit(entries)``."""
    import json
    import shutil

    entries = {k: e for k, e in json.loads((MODELS / "manifest.json").read_text())["models"].items()
               if e["task"].startswith("scene-")}
    for e in entries.values():
        shutil.copy(MODELS / e["file"], tmp_path / e["file"])
    edit(entries)
    (tmp_path / "manifest.json").write_text(json.dumps({"models": entries}, indent=2))
    return tmp_path


def test_detector_outputs_are_read_by_the_graphs_names_not_the_manifests_order(pipe, tmp_path):
    """JSON objects are unordered: a manifest rewritten with sorted keys (``jq -S``, ``json.dump(sort_keys=True)``)
    must give the same detections. The outputs were zipped with the manifest's "outputs" keys in their order."""
    def sort_outputs(entries):
        for e in entries.values():
            e["outputs"] = dict(sorted(e["outputs"].items()))

    other = ScenePipeline(_scene_models(tmp_path, sort_outputs), threads=1)
    want = pipe.detect(_room(), score_threshold=0.0, max_objects=16)
    got = other.detect(_room(), score_threshold=0.0, max_objects=16)
    assert len(want["boxes"]) > 0
    for k in ("boxes", "labels", "scores", "features"):
        np.testing.assert_array_equal(got[k], want[k])


@pytest.mark.parametrize("edit", ["reorder", "drop"])
def test_decoder_class_means_must_follow_the_detectors_classes(tmp_path, edit):
    """A detector label indexes the decoder's class means (the fallback shape): another class order, or fewer
    rows, gave chairs a table's mean shape (or an IndexError mid-request); it is refused at load."""
    from model_core.pipelines.manifest import ModelLoadError

    def change(entries):
        dec = next(e for e in entries.values() if e["task"] == "scene-decoder")["config"]
        if edit == "reorder":
            dec["classes"] = dec["classes"][::-1]
            dec["class_means"] = dec["class_means"][::-1]
        else:
            dec["classes"], dec["class_means"] = dec["classes"][:-1], dec["class_means"][:-1]

    with pytest.raises(ModelLoadError, match="same classes in the same order"):
        ScenePipeline(_scene_models(tmp_path, change), threads=1)


@pytest.mark.parametrize("empty_calls", [1, 2])
def test_an_object_whose_shape_has_no_surface_falls_back_to_its_class_mean_then_its_box(pipe, monkeypatch,
                                                                                       empty_calls):
    """The decoder's grid has no zero crossing for an object's code (1: its own embedding) or for that and its
    class mean (2): its mesh is then the class mean's shape, or the box itself, and it says so."""
    from model_core.pipelines.scene_objects import box_mesh, mesh_from_grid

    real_decode, calls = pipe.decode, []

    def decode(z, resolution):
        calls.append(1)
        if len(calls) <= empty_calls:
            return np.ones(resolution**3, dtype=np.float32)  # positive everywhere: outside, no surface
        return real_decode(z, resolution)

    monkeypatch.setattr(pipe, "decode", decode)
    first = pipe.reconstruct(_room(), score_threshold=0.0, max_objects=1, mesh_resolution=16).objects[0]
    assert first.mesh_source == ("class_mean" if empty_calls == 1 else "box")
    assert len(calls) == empty_calls + (1 if empty_calls == 1 else 0)
    if empty_calls == 1:  # the class mean's own mesh, placed in this object's box
        expected = mesh_from_grid(real_decode(pipe.class_means[first.label_id], 16), first.box, pipe.extent)
        np.testing.assert_allclose(first.mesh.vertices, expected.vertices)
    else:
        np.testing.assert_allclose(first.mesh.vertices, box_mesh(first.box).vertices)


def test_the_warm_up_fits_any_scene_point_limit():
    # it sent 2000 points whatever the limit: PCS_MAX_SCENE_POINTS=1000 stopped the service from starting
    if not (MODELS / "shape_decoder.onnx").exists():
        pytest.skip(f"no scene models in {MODELS}")
    ScenePipeline(MODELS, threads=1, max_input_points=500).warmup()
