"""Two strictness levels of the timing tests.

default  generous bounds for shared, noisy CI machines: the tests check structure (rates,
         counts, order, recovery) and bounds no healthy machine misses;
strict   the figures of the issue, for a quiet real-time host:
         `pytest -m timing --timing=strict` or `HMW_TIMING=strict make test`.
"""

import os

import pytest

BOUNDS = {
    "default": {
        "flight_s": 3.0,
        "misses_per_s": 100,
        "lateness_p999_us": 5000,
        "s2c_p99_us": 50000,
        "stale_per_s": 200,
        "compute_p99_us": 2000,
        "loop_elapsed_tol_s": 0.5,
        "recovered_lateness_us": 500,
        "loop_lateness_p99_us": 2000,
    },
    "strict": {
        "flight_s": 60.0,
        "misses_per_s": 0,
        "lateness_p999_us": 100,
        "s2c_p99_us": 1000,
        "stale_per_s": 0,
        "compute_p99_us": 150,
        "loop_elapsed_tol_s": 0.005,
        "recovered_lateness_us": 20,
        "loop_lateness_p99_us": 100,
    },
}


def pytest_collection_modifyitems(items):
    for item in items:
        if "tests/timing" in str(item.fspath):
            item.add_marker(pytest.mark.timing)


@pytest.fixture(scope="session")
def bounds(request):
    level = request.config.getoption("--timing") or os.environ.get("HMW_TIMING", "default")
    if level not in BOUNDS:
        raise pytest.UsageError(f"HMW_TIMING: expected one of {sorted(BOUNDS)}, got {level!r}")
    return {"level": level, **BOUNDS[level]}
