"""The CPU as the backends see it: its feature flags and the thread count they run with."""
from __future__ import annotations

import os


def num_threads(threads: int | None = None) -> int:
    """``threads``, else ``$ADMAP_THREADS``, else every core."""
    return threads or int(os.environ.get("ADMAP_THREADS", 0)) or (os.cpu_count() or 1)


def cpu_flags() -> set[str]:
    """The CPU's feature flags (``/proc/cpuinfo``); empty where unknown."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()
