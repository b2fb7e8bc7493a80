"""The docs gallery command: pictures are written, and the points-vs-range plot works without real data."""

from __future__ import annotations

import numpy as np
import pytest

from model_core.synth.__main__ import RANGE_EDGES, _zbuffer, gallery, lidar_examples, points_vs_range


def test_points_vs_range_without_real_data(tmp_path):
    rows = points_vs_range(tmp_path / "pvr.png", n_cars=6, seed=1, real_index=tmp_path / "absent.json")
    assert (tmp_path / "pvr.png").stat().st_size > 10_000
    assert len(rows) == len(RANGE_EDGES) - 1
    assert sum(r[2] for r in rows) == 6 and all(r[4] == 0 for r in rows)


def test_lidar_examples_png(tmp_path):
    assert lidar_examples(tmp_path / "lidar.png").stat().st_size > 10_000


def test_zbuffer_keeps_the_nearest_sample():
    rot = np.eye(3)  # looking down -z: larger z is nearer
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    img = _zbuffer(pts, np.array([0.1, 0.9]), rot, (1.0, 1.0), px=4.0)
    assert img.shape == (8, 8) and np.nanmax(img) == 0.9 and np.nanmin(img) == 0.9


def test_gallery_rejects_bad_count(tmp_path):
    with pytest.raises(ValueError, match="sim_cars: expected an int >= 1"):
        gallery(tmp_path, sim_cars=0)


def test_gallery_checks_the_seed_before_drawing(tmp_path):
    """A negative seed used to fail inside make_vehicle after the output folder was made."""
    out = tmp_path / "img"
    with pytest.raises(ValueError, match="seed: expected an int >= 0"):
        gallery(out, sim_cars=1, seed=-1)
    assert not out.exists()


def test_gallery_command_gives_a_one_line_error(tmp_path, capsys):
    from model_core.synth.__main__ import main

    out = tmp_path / "img"
    with pytest.raises(SystemExit) as e:
        main(["gallery", "--out", str(out), "--seed", "-1"])
    assert e.value.code == 2 and "error: --seed: expected an int >= 0, got -1" in capsys.readouterr().err
    assert not out.exists()
