"""What the benchmarks share: the machine line of their results.

Imported as `from _common import machine` (a benchmark puts its own folder on sys.path first, so that
this works when it is run as a script and when the tests load it from its file).
"""
from __future__ import annotations

import os
import platform


def machine() -> str:
    """'x86_64, 2 cores, Python 3.11.2, no GPU' ('CUDA' when torch sees a GPU)."""
    try:
        import torch
        gpu = "CUDA" if torch.cuda.is_available() else "no GPU"
    except ImportError:
        gpu = "no GPU"
    return f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, {gpu}"
