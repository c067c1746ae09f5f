"""The tick-limit rows of `hmw bench` (tools.studies.tick_limit, bench_tick_limits): each
node's compiled work and the datagram costs are real measurements, and a flight's tick
compute is set against their sum with the frames per tick the flight moved."""

import json
import math

from tools.studies.bench import bench_tick_limits
from tools.studies.tick_limit import datagram_costs_us, fsw_compute_us, plant_compute_us, tick_limit_us

REQUIRED = {"name", "unit", "project", "reference_name", "reference", "ratio"}


def test_the_compiled_work_and_the_system_calls_are_measured():
    fsw, plant = fsw_compute_us(2000), plant_compute_us(200)
    assert 0 < fsw < plant  # the plant's tick is ten RK4 steps, the FSW's one law step
    costs = datagram_costs_us(2000)
    assert 0 < costs["sendto"] < 1000 and 0 < costs["recv_into"] < 1000
    assert (
        tick_limit_us(1.0, {"sendto": 2.0, "recv_into": 3.0}, 1.5, 2.0, 2) == 1.0 + 1.5 * 2 * 2.0 + 2.0 * 3.0
    )


def test_the_rows_set_a_flights_tick_against_its_limit(tmp_path):
    for node, tx, rx in (("fsw", 1100, 2300), ("plant", 2300, 1100)):
        (tmp_path / f"{node}.json").write_text(
            json.dumps(
                {
                    "ticks": 1000,
                    "frames": {"tx": tx, "rx": rx},
                    "bus": {"bus": {"taps": 1}},
                    "tick_compute_us": {"p50": 120.0, "p99": 180.0},
                }
            )
        )
    rows = {r["name"]: r for r in bench_tick_limits(tmp_path, 1000)}
    assert set(rows) == {
        "fsw_tick_vs_limit",
        "fsw_tick_p99_vs_limit",
        "plant_tick_vs_limit",
        "plant_tick_p99_vs_limit",
        "fsw_tick_floor_vs_limit",
        "plant_tick_floor_vs_limit",
    }
    for name, r in rows.items():
        assert REQUIRED <= set(r)
        assert r["reference"] > 0 and math.isclose(r["ratio"], r["project"] / r["reference"])
        if "floor" in name:  # the frames through a do-nothing python-can bus: measured, not the flight's
            assert 0 < r["project"] != 120.0 and "do-nothing can.BusABC" in r["note"]
        else:
            assert r["project"] == (180.0 if "p99" in name else 120.0)
    # one limit per node: the floor is set against the same limit as the flight's tick
    assert rows["fsw_tick_floor_vs_limit"]["reference"] == rows["fsw_tick_vs_limit"]["reference"]
    assert (
        "2 receivers" in rows["fsw_tick_vs_limit"]["note"]
        and "1.10 frames sent" in rows["fsw_tick_vs_limit"]["note"]
    )
    assert (
        rows["plant_tick_vs_limit"]["reference"] > rows["fsw_tick_vs_limit"]["reference"]
    )  # more work, more frames out
