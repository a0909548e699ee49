"""What every benchmark records about where it ran."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def cpu_model() -> str:
    """The CPU model from /proc/cpuinfo (else the platform's processor string)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def machine() -> str:
    """E.g. ``2-core CPU, Intel(R) Xeon(R) Processor``, as RESULTS.md quotes it."""
    return f"{os.cpu_count()}-core CPU, {cpu_model()}"
