"""The car dataset builder: shards read back, splits are disjoint, partials and ground truth share a frame."""

from __future__ import annotations

import numpy as np
import pytest

from model_core.data.cars import SPLIT_SEED_BASE, CarDataConfig, CarShards, build_cars, generate_car
from tests.synth.test_synth_vehicles import distance_to_mesh  # exact point-to-surface distance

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
    assert len(a["partials"]) == len(b["partials"]) >= 2
    for p, q in zip(a["partials"], b["partials"], strict=True):  # the points themselves, noise included
        np.testing.assert_array_equal(p, q)
    assert a["src"] == b["src"] and a["range"] == b["range"] and a["body_type"] == b["body_type"]
    c = generate_car(12, CFG)  # and another seed is another car
    assert not np.array_equal(a["gt"], c["gt"])


def test_sampler_covers_sparse_inputs(dataset):
    data = CarShards(dataset, "train")
    rng = np.random.default_rng(0)
    sizes = [len(data.sample(rng)[0]) for _ in range(300)]
    assert min(sizes) <= 10 and max(sizes) >= 200


def test_bad_arguments_are_value_errors(dataset, tmp_path):
    # anchored: the tests run as root, so "root" alone also matches the temp folder /tmp/pytest-of-root/...
    with pytest.raises(ValueError, match=r"^split: 'val' has no shards"):
        CarShards(dataset, "val")
    with pytest.raises(ValueError, match=r"^root: no manifest\.json in "):
        CarShards(tmp_path, "train")
    with pytest.raises(ValueError, match=r"^counts: unknown split 'holdout'"):
        build_cars(tmp_path, {"holdout": 1}, CFG)


@pytest.mark.parametrize(("counts", "match"), [
    ({"train": 1.5}, r"counts\['train'\]: expected an int >= 0"),  # was a TypeError from range(), after mkdir
    ({"train": "2"}, r"counts\['train'\]: expected an int >= 0"),
    ({"train": True}, r"counts\['train'\]: expected an int >= 0"),  # was built as one car
    ({"train": 5_000_001}, r"counts\['train'\]: expected at most 4000000"),  # its seeds ran into val's
    ([1, 2], "counts: expected a dict"),
])
def test_bad_counts_are_value_errors_before_any_file(tmp_path, counts, match):
    out = tmp_path / "cars"
    with pytest.raises(ValueError, match=match):
        build_cars(out, counts, CFG)
    assert not out.exists()


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"lidar_scans": -1}, "lidar_scans: expected an int >= 0"),  # was accepted as 0
    ({"lidar_scans": 1.5}, "lidar_scans: expected an int >= 0"),
    ({"shard_size": 0}, "shard_size: expected an int >= 1"),  # was range()'s "arg 3 must not be zero"
    ({"range_min": 0.0}, "range_min: expected a positive number"),
    ({"range_min": 30.0, "range_max": 20.0}, "range_max: expected a number > range_min"),
    ({"range_max": float("nan")}, "range_max: expected a positive number"),
    ({"lidar_scans": 0, "depth_views": 0}, "expected at least one partial per car"),
])
def test_bad_config_is_a_value_error_at_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CarDataConfig(**kwargs)


def test_bad_workers_and_out_are_value_errors_before_any_file(tmp_path):
    out = tmp_path / "cars"
    with pytest.raises(ValueError, match="workers: expected an int >= 1"):  # the folder was made first
        build_cars(out, {"train": 1}, CFG, workers=0)
    assert not out.exists()
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="out: .* exists and is not a folder"):  # was a FileExistsError
        build_cars(tmp_path / "file", {"train": 1}, CFG)


def test_depth_views_zero_builds_lidar_only(tmp_path):
    """depth_views=0 used to fail inside depth_camera_views (n_views >= 1) after the folder was made."""
    cfg = CarDataConfig(lidar_scans=1, depth_views=0, range_max=12.0, shard_size=1)
    data = CarShards(build_cars(tmp_path / "cars", {"train": 1}, cfg).parent, "train")
    assert set(data.partial_src.tolist()) <= {0}


def test_a_shard_without_partials_is_written(tmp_path):
    from model_core.data.cars import _write_shard

    car = generate_car(0, CFG) | {"partials": [], "src": [], "range": []}
    _write_shard(tmp_path / "s.npz", [car])  # np.concatenate([]) raised before
    with np.load(tmp_path / "s.npz") as z:
        assert z["partial_xyz"].shape == (0, 3) and z["partial_ptr"].tolist() == [0]


def test_manifest_matches_the_shards(dataset):
    import json

    m = json.loads((dataset / "manifest.json").read_text())
    assert m["counts"] == {"train": 3, "test": 1}
    for split, n in m["counts"].items():
        seeds = np.concatenate([np.load(dataset / f)["car_seed"] for f in m["shards"][split]])
        assert seeds.tolist() == list(range(m["seed_base"][split], m["seed_base"][split] + n))
    assert sorted(p.name for p in dataset.iterdir()) == sorted(["manifest.json", *sum(m["shards"].values(), [])])


def test_a_folder_that_holds_a_dataset_is_refused(dataset):
    """Building into it used to overwrite its shards and manifest and leave the old extra shards beside them."""
    before = {p.name: p.stat().st_mtime_ns for p in dataset.iterdir()}
    with pytest.raises(ValueError, match=r"out: .* already holds a dataset \(manifest.json\)"):
        build_cars(dataset, {"train": 1}, CFG)
    from model_core.data.scenes import build_scenes

    with pytest.raises(ValueError, match=r"out: .* already holds a dataset"):
        build_scenes(dataset, {"val": 1})
    assert {p.name: p.stat().st_mtime_ns for p in dataset.iterdir()} == before


def test_an_interrupted_build_never_looks_complete(tmp_path, monkeypatch):
    """A failure half-way leaves shards but no manifest, and the folder is not silently built over again."""
    import model_core.data.cars as cars_mod
    from model_core.train.checks import check_dataset

    written = []
    real = cars_mod._write_shard

    def fail_on_second(path, cars):
        if written:
            raise RuntimeError("simulated crash")
        written.append(path)
        real(path, cars)

    monkeypatch.setattr(cars_mod, "_write_shard", fail_on_second)
    out = tmp_path / "cars"
    with pytest.raises(RuntimeError, match="simulated"):
        build_cars(out, {"train": 2}, CarDataConfig(lidar_scans=1, depth_views=1, range_max=20.0, shard_size=1))
    assert sorted(p.name for p in out.iterdir()) == ["train-000.npz"]
    with pytest.raises(ValueError, match="no manifest.json"):
        check_dataset(out, ("train",), "cars")
    with pytest.raises(ValueError, match="root: no manifest.json"):
        CarShards(out, "train")
    monkeypatch.setattr(cars_mod, "_write_shard", real)
    with pytest.raises(ValueError, match="out: .* already holds an unfinished build"):
        build_cars(out, {"train": 2}, CFG)


@pytest.mark.parametrize(("argv", "message"), [
    (["--count", "0"], "--count: expected an int >= 1 (training cars), got 0"),  # built an empty dataset before
    (["--count", "-1"], "--count: expected an int >= 1"),  # a traceback before
    (["--count", "1", "--val", "-2"], "--val: expected an int >= 0, got -2"),
    (["--count", "1", "--workers", "0"], "--workers: expected an int >= 1, got 0"),
    (["--count", "1", "--workers", "100000"], "--workers: expected an int in [1, "),  # tried 100000 processes
    (["--count", "5000001"], "--count: expected at most 4000000 cars"),  # started 5 M cars into val's seeds
])
def test_cli_bad_arguments_are_one_line_errors(tmp_path, capsys, argv, message):
    from model_core.data.__main__ import main

    out = tmp_path / "cars"
    with pytest.raises(SystemExit) as e:
        main(["cars", *argv, "--out", str(out)])
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert e.value.code == 2 and last.startswith(f"python -m model_core.data cars: error: {message}")
    assert not out.exists()


def test_cli_refuses_an_existing_dataset(dataset, capsys):
    from model_core.data.__main__ import main

    with pytest.raises(SystemExit) as e:
        main(["cars", "--count", "1", "--out", str(dataset)])
    assert e.value.code == 2 and "error: --out: " in capsys.readouterr().err


@pytest.mark.parametrize(("seed", "cfg", "match"), [
    (-1, CFG, "seed: expected an integer >= 0"),  # was numpy's "expected non-negative integer", naming nothing
    (1.5, CFG, "seed: expected an integer >= 0"),  # was a TypeError from default_rng
    (True, CFG, "seed: expected an integer >= 0"),
    (0, {"lidar_scans": 1}, "cfg: expected a CarDataConfig"),  # was an AttributeError
    (0, None, "cfg: expected a CarDataConfig"),
])
def test_generate_car_rejects_bad_arguments(seed, cfg, match):
    with pytest.raises(ValueError, match=match):
        generate_car(seed, cfg)


def test_ground_truth_and_partials_are_in_the_canonical_frame():
    """docs/conventions.md: x forward (length 1), y up, z left, of the car's true box. The other builder tests
    compare the partials with the ground truth, so they passed with both stored in a wrong frame (y and z not
    swapped, say); these compare both with the car's mesh."""
    from model_core.geometry.boxes import Box3D
    from model_core.geometry.frames import from_canonical
    from model_core.synth.scanners import LidarConfig
    from model_core.synth.vehicles import make_vehicle

    seed = 3
    car = generate_car(seed, CFG)
    mesh, _ = make_vehicle(seed)
    l, w, h = size = np.asarray(mesh.extents)
    np.testing.assert_allclose(car["size"], size, rtol=1e-6)
    own = Box3D(center=np.zeros(3), size=size, yaw=0.0)
    gt = car["gt"].astype(np.float64)
    # extents: 1 along x, h / l along y (up), w / l along z (left)
    np.testing.assert_allclose(np.ptp(gt, axis=0), [1.0, h / l, w / l], atol=0.01)
    # mapped back, the ground truth lies on the mesh (which is in the box frame): wheels down, nose at +x
    back = from_canonical(gt[::16], own)
    d = distance_to_mesh(mesh, back, pad=0.02)
    assert d.max() < 1e-5
    src = np.asarray(car["src"])
    for p, s in zip(car["partials"], src, strict=True):
        p = p.astype(np.float64)
        if s == 0:  # LiDAR: cropped by the box, less its bottom crop_floor, which is canonical -y
            assert np.abs(p[:, 0]).max() <= 0.5 + 1e-6 and np.abs(p[:, 2]).max() <= w / l / 2 + 1e-6
            assert p[:, 1].min() >= (-h / 2 + LidarConfig().crop_floor) / l - 1e-6
            assert p[:, 1].max() <= h / l / 2 + 1e-6
        else:  # depth views: back on the mesh within the 2 mm noise
            assert np.quantile(distance_to_mesh(mesh, from_canonical(p[::40], own), pad=0.02), 0.99) < 5 * 0.002
    assert set(src.tolist()) == {0, 1}
