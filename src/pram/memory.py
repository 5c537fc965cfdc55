"""This process's memory, for the summaries of long stages."""
from __future__ import annotations

from pathlib import Path


def peak_rss_mb() -> float:
    """This process's peak resident set so far (VmHWM; ru_maxrss where /proc is absent), MiB."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
