"""Facts about the scene dataset builder: files and manifest agree, splits are disjoint, output is deterministic."""

from __future__ import annotations

import json

import numpy as np
import pytest

from model_core.data.scenes import SPLIT_SEED_BASE, VERSION, SceneDataConfig, SceneShards, build_scenes
from model_core.synth.furniture import CLASSES

CFG = SceneDataConfig(max_points=3000, n_poses=2)
COUNTS = {"train": 1, "val": 1, "test": 1}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    return root, build_scenes(root, COUNTS, cfg=CFG)


def test_manifest_and_files(built):
    root, manifest_path = built
    m = json.loads(manifest_path.read_text())
    assert m["version"] == VERSION
    assert m["counts"] == COUNTS
    assert m["seed_base"] == SPLIT_SEED_BASE
    for split, n in COUNTS.items():
        assert len(m["files"][split]) == n
        assert all((root / f).exists() for f in m["files"][split])
    total = {c: sum(m["class_counts"][s][c] for s in COUNTS) for c in CLASSES}
    assert sum(total.values()) == sum(s["n_objects"] for split in COUNTS for s in m["scenes"][split])


def test_read_back(built):
    root, _ = built
    for split in COUNTS:
        ds = SceneShards(root, split)
        assert len(ds) == 1
        vert, boxes, ins, sem = ds[0]
        assert vert.shape == (CFG.max_points, 6) and vert.dtype == np.float32
        assert boxes.ndim == 2 and boxes.shape[1] == 8 and 4 <= len(boxes) <= 15
        assert ins.shape == sem.shape == (len(vert),)
        fg = ins >= 0
        assert np.all(sem[~fg] == -1)
        np.testing.assert_array_equal(sem[fg], boxes[ins[fg], 7].astype(np.int64))  # labels agree with boxes
        assert np.all((vert[:, 3:] >= 0) & (vert[:, 3:] <= 255))
        lx, ly, h = ds.room_size(0)
        assert np.all(np.abs(vert[:, 0]) <= lx / 2 + 0.2) and np.all(np.abs(vert[:, 1]) <= ly / 2 + 0.2)


def test_splits_disjoint(built):
    root, _ = built
    seeds = {split: set(SceneShards(root, split).seeds.tolist()) for split in COUNTS}
    assert not seeds["train"] & seeds["val"] and not seeds["train"] & seeds["test"] and not seeds["val"] & seeds["test"]
    bases = sorted(SPLIT_SEED_BASE.values())
    assert all(b - a >= 4_000_000 for a, b in zip(bases[:-1], bases[1:], strict=True))


def test_deterministic(built, tmp_path):
    root, _ = built
    build_scenes(tmp_path, {"val": 1}, cfg=CFG)
    a, b = SceneShards(root, "val")[0], SceneShards(tmp_path, "val")[0]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match="counts: unknown split 'dev'"):
        build_scenes(tmp_path, {"dev": 1})
    with pytest.raises(ValueError, match=r"counts\['train'\]: expected an int >= 0"):
        build_scenes(tmp_path, {"train": -1})
    with pytest.raises(ValueError, match="workers: expected an int >= 1"):
        build_scenes(tmp_path, {"train": 0}, workers=0)
    with pytest.raises(ValueError, match="max_points: expected an int >= 1 or None"):
        SceneDataConfig(max_points=0)
    with pytest.raises(ValueError, match="root: no manifest.json"):
        SceneShards(tmp_path / "nothing", "train")
    build_scenes(tmp_path, {"train": 0}, cfg=CFG)
    with pytest.raises(ValueError, match="split: 'val' is not in"):
        SceneShards(tmp_path, "val")


def test_a_folder_that_holds_files_is_refused(built, tmp_path):
    """Building into a dataset folder used to overwrite its manifest and mix the old scene files with the new."""
    root, manifest_path = built
    before = manifest_path.read_bytes()
    with pytest.raises(ValueError, match=r"out: .* already holds a dataset \(manifest.json\)"):
        build_scenes(root, {"train": 1}, cfg=CFG)
    assert manifest_path.read_bytes() == before
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="out: .* already holds an unfinished build or other files: notes.txt"):
        build_scenes(tmp_path, {"train": 1}, cfg=CFG)
    with pytest.raises(ValueError, match="out: .* exists and is not a folder"):  # was a NotADirectoryError
        build_scenes(tmp_path / "notes.txt", {"train": 1}, cfg=CFG)


def test_bad_arguments_are_checked_before_any_file(tmp_path):
    out = tmp_path / "scenes"
    with pytest.raises(ValueError, match="workers: expected an int in"):
        build_scenes(out, {"train": 1}, workers=10**5)
    with pytest.raises(ValueError, match="cfg: expected a SceneDataConfig"):
        build_scenes(out, {"train": 1}, cfg={"max_points": 10})
    with pytest.raises(ValueError, match=r"n_poses: expected an int in \[1, 128\]"):  # ~1e11 rays before
        SceneDataConfig(n_poses=10**6)
    assert not out.exists()


def test_cli_bad_arguments_are_one_line_errors(tmp_path, capsys):
    from model_core.data.__main__ import main

    out = tmp_path / "scenes"
    for argv, message in ((["--count", "-1"], "--count: expected an int >= 1 (training scenes), got -1"),
                          (["--count", "1", "--test", "4000001"], "--test: expected at most 4000000 scenes")):
        with pytest.raises(SystemExit) as e:
            main(["scenes", *argv, "--out", str(out)])
        last = capsys.readouterr().err.strip().splitlines()[-1]
        assert e.value.code == 2 and last.startswith(f"python -m model_core.data scenes: error: {message}")
    assert not out.exists()


@pytest.mark.parametrize(("seed", "cfg", "match"), [
    (-1, CFG, "seed: expected an integer >= 0"),  # was numpy's "expected non-negative integer", naming nothing
    (2.0, CFG, "seed: expected an integer >= 0"),
    (0, None, "cfg: expected a SceneDataConfig"),  # was an AttributeError
    (0, {"n_poses": 2}, "cfg: expected a SceneDataConfig"),
])
def test_generate_scene_rejects_bad_arguments(seed, cfg, match):
    from model_core.data.scenes import generate_scene

    with pytest.raises(ValueError, match=match):
        generate_scene(seed, cfg)
