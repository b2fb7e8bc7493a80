"""Training logs of consecutive stages read as one run, and plotted."""

from __future__ import annotations

from model_core.evaluate.figures import read_train_logs, training_curves


def _log(path, steps, value):
    path.write_text("step,emd_coarse,cd_fine\n" + "".join(f"{s},{value},{value}\n" for s in steps))
    return path


def test_a_resumed_log_keeps_the_latest_row_of_each_step(tmp_path):
    log = tmp_path / "a.csv"
    log.write_text("step,emd_coarse,cd_fine\n10,1,1\n20,2,2\n10,3,3\n20,4,4\n30,5,5\n")
    rows = read_train_logs(log)
    assert [(r["step"], r["emd_coarse"]) for r in rows] == [("10", "3"), ("20", "4"), ("30", "5")]


def test_a_warm_started_stage_follows_the_stage_before(tmp_path):
    first = _log(tmp_path / "1.csv", [10, 20, 30], 1)
    restart = _log(tmp_path / "2.csv", [10, 20], 2)  # a new run counting from 0 again
    resumed = _log(tmp_path / "3.csv", [40, 50], 3)  # a resumed run counting on: no shift
    # the steps shifted onto the first stage's, and each row still the row of its own file
    rows = [(int(r["step"]), r["emd_coarse"]) for r in read_train_logs([first, restart])]
    assert rows == [(10, "1"), (20, "1"), (30, "1"), (40, "2"), (50, "2")]
    rows = [(int(r["step"]), r["cd_fine"]) for r in read_train_logs([first, resumed])]
    assert rows == [(10, "1"), (20, "1"), (30, "1"), (40, "3"), (50, "3")]
    png = training_curves({"net": [first, restart]}, tmp_path / "curves.png")
    assert png.exists() and png.stat().st_size > 1000
