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


@pytest.mark.parametrize("threshold", [np.float32(0.5), np.float64(0.5), np.int64(1)])
def test_numpy_scalars_are_numbers_for_score_threshold(pipe, threshold):
    # np.float32(0.5) was refused as "expected a number in [0, 1]"
    objects = pipe.reconstruct(_room(), score_threshold=threshold, max_objects=4, mesh_resolution=8).objects
    assert all(o.score > threshold for o in objects)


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
