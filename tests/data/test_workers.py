"""The worker pool of the data engine and the evaluation: in order, in-process for one worker, spawned for more
(a fork of a process running torch / ONNX Runtime thread pools can hang, which a test run once did)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from model_core.workers import worker_map


def test_one_worker_runs_in_process_and_keeps_order():
    with worker_map(1) as imap:
        assert imap is map
        assert list(imap(abs, [-3, 1, -2])) == [3, 1, 2]


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_bad_worker_counts_are_value_errors(bad):
    with pytest.raises(ValueError, match="workers"), worker_map(bad):
        pass


def test_spawned_workers_after_torch_threads_have_run():
    """In a fresh interpreter that has used torch's intra-op thread pool first (as the test suite does), two
    workers still answer, in order, well within the timeout."""
    code = (
        "import torch; torch.set_num_threads(2); (torch.randn(256, 256) @ torch.randn(256, 256)).sum();"
        "from model_core.workers import worker_map\n"
        "with worker_map(2) as imap: print(list(imap(abs, range(-5, 0))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180, check=True)
    assert out.stdout.strip() == "[5, 4, 3, 2, 1]"


def test_more_workers_than_cpus_is_a_value_error_before_any_process():
    """worker_map(100000) used to ask multiprocessing for 100000 spawned interpreters."""
    import os

    from model_core.workers import check_workers, max_workers

    assert max_workers() == max(8, 4 * (os.cpu_count() or 1))
    assert check_workers(max_workers()) == max_workers()
    with pytest.raises(ValueError, match=r"workers: expected an int in \[1, \d+\] \(4 per CPU of this machine\)"), \
            worker_map(max_workers() + 1):
        pass
