"""The `python -m` commands of model_core and export (model_core/cli.py): a bad argument or file is one line on
stderr and a non-zero exit, never a traceback, and is found before any long work."""

from __future__ import annotations

import pytest

from model_core.cli import check_writable_folder, one_line_errors, write_report


def _fails(capsys, main, argv: list[str], code: int, *words: str) -> str:
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == code, (argv, err)
    last = err.strip().splitlines()[-1]  # argparse's errors come after its usage lines
    assert "Traceback" not in err and "error: " in last, err
    for word in words:
        assert word in last, (word, err)
    return err


def test_expected_errors_are_one_line_and_bugs_keep_their_traceback(capsys, monkeypatch):
    def main(argv):
        raise {"value": ValueError("steps: expected an int >= 1, got 0"), "os": FileNotFoundError("x.pt: no such "
               "file"), "bug": KeyError("a bug")}[argv[0]]

    run = one_line_errors("prog")(main)
    assert _fails(capsys, run, ["value"], 1).strip() == "prog: error: steps: expected an int >= 1, got 0"
    _fails(capsys, run, ["os"], 1, "prog: error: x.pt: no such file")
    with pytest.raises(KeyError):
        run(["bug"])
    monkeypatch.setenv("PCS_LOG_LEVEL", "debug")
    with pytest.raises(ValueError):  # the traceback, for whoever asks for it
        run(["value"])


def test_check_writable_folder(tmp_path, monkeypatch):
    assert check_writable_folder(tmp_path / "new" / "deeper", "--out") == tmp_path / "new" / "deeper"
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match=r"^--out: .*file/sub: .*file is a file; expected a folder"):
        check_writable_folder(tmp_path / "file" / "sub", "--out")
    monkeypatch.setattr("model_core.cli.os.access", lambda path, mode: False)
    with pytest.raises(ValueError, match=r"^--out: .*: cannot write in .* \(permission denied\)"):
        check_writable_folder(tmp_path / "new", "--out")


def test_train_export_evaluate_synth_and_data_commands_name_what_is_wrong(tmp_path, capsys):
    from export.__main__ import main as export_main
    from model_core.data.__main__ import main as data_main
    from model_core.evaluate.__main__ import main as evaluate_main
    from model_core.synth.__main__ import main as synth_main
    from model_core.train.__main__ import main as train_main

    (tmp_path / "file").write_text("x")
    under_a_file = str(tmp_path / "file" / "sub")
    # each was a traceback, or (evaluate, synth, data) found only once the work was done or under way
    _fails(capsys, train_main, ["completion", "--model", "pcn", "--data", str(tmp_path / "nope"), "--out",
                                str(tmp_path / "run")], 1, "python -m model_core.train: error: ", "nope")
    _fails(capsys, train_main, ["completion", "--model", "pcn", "--data", str(tmp_path), "--out", under_a_file],
           1, "--out: ", "is a file; expected a folder")
    _fails(capsys, export_main, ["completion", "--checkpoint", str(tmp_path / "nope.pt"), "--out",
                                 str(tmp_path / "x.onnx")], 1, "python -m export: error: ", "nope.pt")
    _fails(capsys, evaluate_main, ["completion", "--parts", "registration", "--models-dir", str(tmp_path / "nope")],
           1, "python -m model_core.evaluate: error: ", "models: no manifest.json in ", "nope")
    _fails(capsys, evaluate_main, ["completion", "--parts", "registration", "--out", under_a_file + "/r"], 2,
           "--out: ", "is a file")
    _fails(capsys, evaluate_main, ["completion", "--parts", "real", "--real", str(tmp_path / "nope")], 2,
           "--real ", "no such folder")
    _fails(capsys, synth_main, ["gallery", "--out", under_a_file], 2, "--out: ", "is a file")
    _fails(capsys, data_main, ["cars", "--count", "1", "--out", under_a_file], 2, "--out: ", "is a file")
    assert not (tmp_path / "run").exists()


def test_an_interrupted_report_write_keeps_the_previous_report(tmp_path, request):
    """A run killed or out of disk while writing its results leaves the last complete report, not half of one."""
    import json

    out = tmp_path / "results" / "completion"
    write_report(out, {"cd_l1": 10.5}, "# old\n", indent=1)
    assert json.loads(out.with_suffix(".json").read_text()) == {"cd_l1": 10.5}

    full_disk = request.getfixturevalue("full_disk")
    with pytest.raises(OSError, match="No space"):
        write_report(out, {"cd_l1": 9.9}, "# new\n", indent=1)
    full_disk.undo()
    assert json.loads(out.with_suffix(".json").read_text()) == {"cd_l1": 10.5}
    assert out.with_suffix(".md").read_text() == "# old\n"
    assert sorted(p.name for p in out.parent.iterdir()) == ["completion.json", "completion.md"]

    with pytest.raises(TypeError):  # not JSON: nothing is written, the old pair stays consistent
        write_report(out, {"cd_l1": object()}, "# newer\n")
    assert out.with_suffix(".md").read_text() == "# old\n"
    write_report(out, {"cd_l1": 9.9}, "# new\n", indent=1)
    assert (json.loads(out.with_suffix(".json").read_text()), out.with_suffix(".md").read_text()) == \
        ({"cd_l1": 9.9}, "# new\n")


def test_each_atomic_write_has_a_temporary_file_of_its_own_with_the_usual_permissions(tmp_path, monkeypatch):
    """Two runs writing one file at once must not write into one temporary file (it was always `.name.tmp`, so one
    run could rename the other's half-written file into place); the result has the permissions any new file gets
    (0o666 less the umask), not a private temporary file's 0o600."""
    import os

    from model_core.cli import write_atomic

    renamed = []
    real_replace = os.replace
    monkeypatch.setattr(os, "replace", lambda src, dst: renamed.append(str(src)) or real_replace(src, dst))
    old_mask = os.umask(0o022)
    try:
        write_atomic(tmp_path / "manifest.json", "{}")
        write_atomic(tmp_path / "manifest.json", "{}\n")
    finally:
        os.umask(old_mask)
    assert len(set(renamed)) == 2 and all(os.path.dirname(r) == str(tmp_path) for r in renamed)
    assert (tmp_path / "manifest.json").read_text() == "{}\n"
    assert (tmp_path / "manifest.json").stat().st_mode & 0o777 == 0o644
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json"]


def test_a_killed_writers_temporary_file_is_removed_by_the_next_write_and_a_live_writers_is_kept(tmp_path):
    """A run killed inside write_atomic leaves ``.name.<pid>.<hex>.tmp`` behind; the next write of the same file
    removes it once that process is gone, and leaves alone the file of a writer that is still running."""
    import subprocess
    import sys

    from model_core.cli import write_atomic

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        stale = tmp_path / f".manifest.json.{dead_pid}.0badc0de.tmp"
        running = tmp_path / f".manifest.json.{live.pid}.0badc0de.tmp"
        other = tmp_path / f".other.json.{dead_pid}.0badc0de.tmp"  # another file's: not this write's business
        for p in (stale, running, other):
            p.write_text("{half")
        write_atomic(tmp_path / "manifest.json", "{}\n")
        names = sorted(p.name for p in tmp_path.iterdir())
        assert names == sorted(["manifest.json", running.name, other.name]), names
    finally:
        live.kill()
        live.wait()
