"""Run a job in a forked child process while this process goes on with other work.

The export traces its graphs in Python on one core (the dynamo export holds the GIL and
does no arithmetic), while its PyTorch references (the eager model on the parity frames,
the official inference of the full model, the FLOP count) are arithmetic on the models it
already holds. :class:`Beside` forks (the child shares the parent's models copy-on-write, so
nothing is pickled on the way in), runs the job on one thread in the child and sends the
result back through a pipe; :meth:`Beside.result` waits for it. A thread would not do:
``torch.export`` switches oneDNN off process-wide while it traces.

The child dies with its parent (``PR_SET_PDEATHSIG``): a killed export leaves no process
behind. Where ``fork`` or ``prctl`` is missing (not Linux), the job runs in this process
when its result is asked for.
"""
from __future__ import annotations

import ctypes
import os
import pickle
import signal
import sys
import traceback
from collections.abc import Callable

from admap.deploy.memory import peak_rss_mb

_PR_SET_PDEATHSIG = 1


class BesideError(RuntimeError):
    """The job failed in the child (message: its error), or the child died."""


def _die_with_parent() -> bool:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


class Beside:
    """``job()`` run in a forked child from construction on; :meth:`result` is its return value
    (picklable). ``peak_rss_mb``: the child's peak resident set size once it is done."""

    def __init__(self, job: Callable[[], object]):
        self._job, self._pid, self._read = job, None, None
        self.peak_rss_mb = 0.0
        self.forked = sys.platform.startswith("linux") and hasattr(os, "fork")
        if not self.forked:
            return
        read, write = os.pipe()
        parent = os.getpid()
        pid = os.fork()
        if pid == 0:  # the child: run, send, exit without the parent's cleanup
            code = 0
            try:
                os.close(read)
                if not _die_with_parent() or os.getppid() != parent:
                    raise BesideError("cannot tie the reference process to the export")
                import torch

                torch.set_num_threads(1)  # the parent's OpenMP pool does not exist after fork
                payload = ("ok", job(), peak_rss_mb())
            except BaseException as exc:
                payload = ("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=4)}", 0.0)
                code = 1
            try:
                with os.fdopen(write, "wb") as f:
                    pickle.dump(payload, f, protocol=pickle.HIGHEST_PROTOCOL)
            finally:
                os._exit(code)
        os.close(write)
        self._pid, self._read = pid, read

    def result(self):
        if not self.forked:
            return self._job()
        if self._read is None:
            raise BesideError("result already taken")
        with os.fdopen(self._read, "rb") as f:
            data = f.read()
        self._read = None
        _, status = os.waitpid(self._pid, 0)
        if not data:
            raise BesideError(f"the reference process died (wait status {status})")
        kind, value, self.peak_rss_mb = pickle.loads(data)  # our own child's bytes
        if kind != "ok":
            raise BesideError(value)
        return value

    def cancel(self) -> None:
        """Stop the child (a failure elsewhere ends the export)."""
        if self.forked and self._pid is not None and self._read is not None:
            try:
                os.kill(self._pid, signal.SIGKILL)
                os.waitpid(self._pid, 0)
            except (ProcessLookupError, ChildProcessError):
                pass
            os.close(self._read)
            self._read = None
