"""hmw bench: rows have the documented shape, and the cheap stages measure real work."""

import math

from tools.bench import _row, bench_codecs, bench_steps

REQUIRED = {"name", "unit", "project", "reference_name", "reference", "ratio"}


def test_row_ratio_is_project_over_reference():
    r = _row("x", "us", 3.0, "ref", 1.5)
    assert REQUIRED <= set(r) and r["ratio"] == 2.0
    assert _row("x", "us", 3.0, "ref", None)["ratio"] is None


def test_step_and_codec_rows():
    rows = {r["name"]: r for r in bench_steps(500) + bench_codecs(300)}
    for name in ("control_step", "plant_step", "encode_vs_cantools", "decode_vs_cantools"):
        r = rows[name]
        assert REQUIRED <= set(r)
        assert r["project"] > 0 and r["reference"] > 0
        assert math.isclose(r["ratio"], r["project"] / r["reference"])
    # the compiled limit is below the call from Python, which pays numba's dispatch
    assert rows["control_step"]["reference"] < rows["control_step"]["project"]
    assert rows["plant_step"]["reference"] < rows["plant_step"]["project"]


def test_soak_growth_is_the_slope_after_the_first_minute():
    import numpy as np

    from tools.soak import WARM_UP_S, growth_per_hour

    t = np.arange(0.0, 1800.0, 5.0)
    mb = np.where(t < WARM_UP_S, 100.0 + t, 200.0 + 10.0 * t / 3600.0)   # warm-up jump, then 10 MB/h
    assert math.isclose(growth_per_hour(t, mb), 10.0, rel_tol=1e-9)
    assert growth_per_hour(t[:10], mb[:10]) is None                      # nothing after the first minute


def test_lockstep_rtf_is_put_against_the_limit_its_parts_imply():
    """lockstep_rtf_vs_limit: the flight's RTF over period / (raw Unix-socket round trip on
    lockstep's CPU + the offline loop's compute per tick), both measured in the call."""
    from tools.bench import bench_lockstep_limit

    r = bench_lockstep_limit({"real_time_factor": 2.5}, 200, 1.0)
    assert REQUIRED <= set(r) and r["name"] == "lockstep_rtf_vs_limit" and r["project"] == 2.5
    assert r["reference"] > 1.0 and math.isclose(r["ratio"], 2.5 / r["reference"])
    assert "raw round trip p50" in r["note"] and "offline compute" in r["note"]
