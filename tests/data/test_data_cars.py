"""The car dataset builder: shards read back, splits are disjoint, partials and ground truth share a frame."""

from __future__ import annotations

import numpy as np
import pytest

from model_core.data.cars import SPLIT_SEED_BASE, CarDataConfig, CarShards, build_cars, generate_car

CFG = CarDataConfig(lidar_scans=2, depth_views=2, range_max=20.0, shard_size=2)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("cars")
    build_cars(root, {"train": 3, "test": 1}, CFG, workers=1)
    return root


def test_shards_read_back_with_every_partial(dataset):
    train = CarShards(dataset, "train")
    assert train.gt.shape == (3, 16384, 3)
    assert len(train) == len(train.partial_car) == len(train.partial_src)
    assert set(train.partial_car.tolist()) <= {0, 1, 2}
    assert all(len(p) >= 1 for p in train.partials)
    assert train.manifest["shards"]["train"] == ["train-000.npz", "train-001.npz"]


def test_splits_use_disjoint_seeds(dataset):
    train, test = CarShards(dataset, "train"), CarShards(dataset, "test")
    assert not set(train.car_seed.tolist()) & set(test.car_seed.tolist())
    assert test.car_seed[0] == SPLIT_SEED_BASE["test"]


def test_partials_lie_near_their_ground_truth(dataset):
    """Both are in the canonical frame of the car's box: every scanned point is close to the GT surface."""
    from scipy.spatial import cKDTree

    data = CarShards(dataset, "train")
    for car, partial, _src in data.iter_partials():
        d, _ = cKDTree(data.gt[car]).query(partial)
        assert np.median(d) < 0.01  # canonical units (car length 1); noise is ~2 cm / 4 m
        assert np.abs(partial[:, 0]).max() <= 0.52


def test_generation_is_deterministic():
    a, b = generate_car(11, CFG), generate_car(11, CFG)
    np.testing.assert_array_equal(a["gt"], b["gt"])
    assert [len(p) for p in a["partials"]] == [len(p) for p in b["partials"]]


def test_sampler_covers_sparse_inputs(dataset):
    data = CarShards(dataset, "train")
    rng = np.random.default_rng(0)
    sizes = [len(data.sample(rng)[0]) for _ in range(300)]
    assert min(sizes) <= 10 and max(sizes) >= 200


def test_bad_arguments_are_value_errors(dataset, tmp_path):
    with pytest.raises(ValueError, match="split"):
        CarShards(dataset, "val")
    with pytest.raises(ValueError, match="root"):
        CarShards(tmp_path, "train")
    with pytest.raises(ValueError, match="counts"):
        build_cars(tmp_path, {"holdout": 1}, CFG)
