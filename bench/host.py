"""The machine a benchmark ran on, as its report records it."""
from __future__ import annotations

import os
import platform
from pathlib import Path


def machine() -> str:
    """The processor, as exactly as the system names it, with the core count: timings differ
    several times between hosts that all call themselves "AMD EPYC"."""
    return f"{_processor()}, {os.cpu_count()} cores, {platform.system()}"


def _processor(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    try:
        fields = dict(line.split(":", 1) for line in cpuinfo.read_text().splitlines() if ":" in line)
    except OSError:
        fields = {}
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    if "model name" not in fields:
        return platform.processor() or platform.machine()
    family = f" (family {fields['cpu family']}, model {fields['model']})" if "cpu family" in fields else ""
    return fields["model name"] + family
