"""Peak memory of the running process, as the reports give it per worker and for the driver."""
from __future__ import annotations

import resource
import sys


def peak_rss_mb() -> float:
    """Peak resident set of this process in MB: Linux's ``VmHWM`` (that of this program;
    ``ru_maxrss`` keeps the high-water mark of the process that exec'd it), else ``ru_maxrss``."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024
