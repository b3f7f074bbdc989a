"""admap.deploy.beside: a job in a forked child, its result or its error back, and no child
left when the parent is SIGKILLed."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from admap.deploy.beside import Beside, BesideError
from tests import REPO

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="fork + prctl: Linux")


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_the_job_runs_in_a_child_on_one_thread_and_its_result_comes_back():
    import torch

    data = np.arange(12, dtype=np.float32).reshape(3, 4)  # shared with the child, not sent

    def job():
        return os.getpid(), torch.get_num_threads(), float(torch.from_numpy(data).sum()), {"a": data * 2}

    b = Beside(job)
    assert b.forked
    pid, threads, total, arrays = b.result()
    assert pid != os.getpid()
    assert threads == 1
    assert total == 66.0
    np.testing.assert_array_equal(arrays["a"], data * 2)
    assert b.peak_rss_mb > 0
    assert not _alive(pid)


def test_an_error_in_the_child_comes_back_as_its_message():
    def job():
        raise ValueError("frame 3 has no cameras")

    with pytest.raises(BesideError, match="ValueError: frame 3 has no cameras"):
        Beside(job).result()


def test_cancel_stops_the_child():
    b = Beside(lambda: time.sleep(120))
    pid = b._pid
    assert _alive(pid)
    b.cancel()
    assert not _alive(pid)


_PARENT = """
import sys, time
from admap.deploy.beside import Beside
b = Beside(lambda: time.sleep(120))
print(b._pid, flush=True)
time.sleep(120)
"""


def test_the_child_dies_with_a_killed_parent():
    proc = subprocess.Popen([sys.executable, "-c", _PARENT], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        child = int(proc.stdout.readline())
        assert _alive(child)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
        deadline = time.monotonic() + 10
        while _alive(child):
            assert time.monotonic() < deadline, "the child outlived its SIGKILLed parent"
            time.sleep(0.05)
    finally:
        proc.kill()
        proc.wait(30)
