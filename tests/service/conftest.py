"""Fixtures of the service tests: the real app over the real (exported) models in ``models/``.

One pipeline is loaded per session and shared by the apps the tests build (``make_client``), so each extra app
with other settings costs no model loading. Tests pass small ``num_points`` where 16384 is not the point.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from model_core.pipelines.completion import CompletionPipeline
from model_core.pipelines.scene import ScenePipeline
from service.app import create_app
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
MODELS = ROOT / "models"
REAL_DATA = Path(os.environ.get("PCS_REAL_DATA", ROOT.parent / "shared" / "real-data"))

ClientFactory = Callable[..., AbstractContextManager[TestClient]]


@pytest.fixture(scope="session")
def pipeline() -> CompletionPipeline:
    p = CompletionPipeline(MODELS, threads=1)
    p.warmup()
    return p


@pytest.fixture(scope="session")
def scene_pipeline() -> ScenePipeline:
    p = ScenePipeline(MODELS, threads=1)
    p.warmup()
    return p


def settings(**overrides) -> Settings:
    values = {"model_dir": MODELS, "threads": 1, "max_concurrency": 2, "queue_size": 4, "log_level": "WARNING",
              "warmup": False}
    values.update(overrides)
    return Settings(**values)


@pytest.fixture(scope="session")
def make_settings() -> Callable[..., Settings]:
    """``make_settings(**overrides)``: test settings over the repository's models."""
    return settings


@pytest.fixture(scope="session")
def make_client(pipeline: CompletionPipeline, scene_pipeline: ScenePipeline) -> ClientFactory:
    """``with make_client(max_points=10, wrap=fn) as client:`` an app with other settings over the shared
    pipeline (``wrap(pipeline)`` may put a test double around it)."""

    @contextmanager
    def factory(wrap: Callable | None = None, **overrides) -> Iterator[TestClient]:
        def build(_: Settings):
            return wrap(pipeline) if wrap is not None else pipeline

        with TestClient(create_app(settings(**overrides), pipeline_factory=build,
                                   scene_factory=lambda _: scene_pipeline)) as client:
            yield client

    return factory


@pytest.fixture(scope="module")
def client(make_client: ClientFactory) -> Iterator[TestClient]:
    with make_client() as c:
        yield c


@pytest.fixture
def car_scan() -> tuple[np.ndarray, list[float]]:
    """A partial "car" in the sensor frame: points on two visible sides of a box, and that box
    ``[cx, cy, cz, l, w, h, yaw]`` about 15 m ahead."""
    rng = np.random.default_rng(0)
    box = [15.0, 4.0, -0.98, 4.2, 1.8, 1.5, 0.4]
    l, w, h = box[3:6]
    n = 300
    side = np.stack([rng.uniform(-l / 2, l / 2, n), np.full(n, -w / 2), rng.uniform(-h / 2, h / 2, n)], 1)
    back = np.stack([np.full(n, -l / 2), rng.uniform(-w / 2, w / 2, n), rng.uniform(-h / 2, h / 2, n)], 1)
    local = np.concatenate([side, back])  # (N, 3) box frame
    c, s = np.cos(box[6]), np.sin(box[6])
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (local @ rot.T + np.array(box[:3])).astype(np.float32), box
