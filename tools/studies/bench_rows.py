"""What every `hmw bench` row is made of (tools.studies.bench and the benchmarks it calls build
theirs with these; a module of its own, so a benchmark never imports the bench)."""

from __future__ import annotations

import platform
import time

import numpy as np


def per_call(fn, n: int) -> np.ndarray:
    """Microseconds of each of ``n`` calls of ``fn``."""
    ts = np.empty(n)
    clock = time.perf_counter_ns
    for k in range(n):
        t0 = clock()
        fn()
        ts[k] = clock() - t0
    return ts / 1e3


def row(name, unit, project, reference_name, reference, note=""):
    """One row: the project's figure, its reference measured in the same run, their ratio."""
    ratio = project / reference if reference not in (None, 0) and project is not None else None
    return {"name": name, "unit": unit, "project": project, "reference_name": reference_name,
            "reference": reference, "ratio": ratio, "note": note}


def machine() -> str:
    import os

    cpu = "unknown CPU"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    system = f"{platform.system()} {platform.release()}"
    return f"{system}, {os.cpu_count()} CPUs ({cpu}), Python {platform.python_version()}"
