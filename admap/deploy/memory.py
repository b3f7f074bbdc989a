"""Process memory readings (Linux ``/proc``), shared by the exporter and the benchmarks.

``ru_maxrss`` is not used: Linux carries it over from the parent across ``exec``, so a
fresh child process would report its parent's peak.
"""
from __future__ import annotations

import os


def _status_kib(key: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def rss_mb() -> float:
    """Current resident set size (MiB)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mb() -> float:
    """This process's peak resident set size (MiB): Linux's ``VmHWM``; without ``/proc``,
    ``ru_maxrss`` (where the carry-over across ``exec`` above does not arise)."""
    kib = _status_kib("VmHWM")
    if kib is not None:
        return kib / 1024
    import resource
    import sys

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024


class PeakRSS:
    """Peak resident-memory growth (MiB) over a ``with`` region: the high-water mark is reset
    through ``/proc/self/clear_refs`` on entry and read on exit; ``mib`` is None where that
    is not possible."""

    def __enter__(self):
        self.base = None
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            self.base = _status_kib("VmRSS")
        except OSError:
            pass
        return self

    def __exit__(self, *exc):
        hwm = _status_kib("VmHWM")
        self.mib = None if self.base is None or hwm is None else (hwm - self.base) / 1024
