"""CAN's own timing (link/wire/can_timing.py): CRC-15, stuff bits from a frame's own bits,
frame lengths, the revised response-time analysis (Davis et al. 2007) on its own example,
and `hmw bus-schedule` on the DBC."""

import math
import subprocess
import sys

import pytest

from link.wire.can_db import bus_load, schedule
from link.wire.can_timing import (
    Frame,
    crc15,
    fd_worst_case_bits,
    frame_bits,
    response_times,
    stuff_count,
    worst_case_bits,
)


def _bits(data: bytes) -> list[int]:
    return [(b >> (7 - i)) & 1 for b in data for i in range(8)]


def test_crc15_has_the_can_check_value():
    assert crc15(_bits(b"123456789")) == 0x059E          # CRC-15/CAN's published check value


def test_stuff_bits_count_the_stuff_bit_into_the_next_run():
    assert stuff_count([0] * 4) == 0 and stuff_count([0] * 5) == 1
    assert stuff_count([0] * 9) == 1 and stuff_count([0] * 10) == 2
    assert stuff_count([1] * 5 + [0] * 4) == 2          # the stuff bit (0) and four zeros make five
    assert stuff_count([0, 1] * 20) == 0


def test_frame_lengths_lie_between_no_stuffing_and_the_worst_case():
    for n in range(9):
        for data in (bytes(n), bytes([0xFF] * n), bytes([0x55] * n), bytes(range(n))):
            bits = frame_bits(0x101, data)
            assert 47 + 8 * n <= bits <= worst_case_bits(n)
    assert worst_case_bits(8) == 135 and worst_case_bits(0) == 55
    assert frame_bits(0x000, bytes(8)) > frame_bits(
        0x2AA, bytes([0x55] * 8)
    )  # zeros stuff, alternation does not
    with pytest.raises(ValueError, match="11 bits"):
        frame_bits(0x800, b"")
    nominal, data = fd_worst_case_bits(64)
    assert nominal < 50 and 64 * 8 + 21 < data < 64 * 8 * 1.35      # up to a fifth more in stuff bits


def test_response_times_find_the_late_instance_tindell_missed():
    """Davis et al.'s point: the lowest-priority frame's worst case is its second instance in
    the busy period (3.5 ms), where the original analysis took the first (3.0 ms)."""
    a, b, c = (Frame("A", 1, 2.5e-3, 1e-3, 2.5e-3), Frame("B", 2, 3.5e-3, 1e-3, 3.5e-3),
               Frame("C", 3, 3.5e-3, 1e-3, 3.5e-3))
    r = response_times([a, b, c], bit_s=1e-9)
    assert r["A"] == pytest.approx(2e-3) and r["B"] == pytest.approx(3e-3) and r["C"] == pytest.approx(3.5e-3)
    over = response_times([a, b, c, Frame("D", 4, 3.5e-3, 1e-3, 3.5e-3)], bit_s=1e-9)
    assert math.isinf(over["D"])                          # utilisation above 1: no busy period closes


def test_schedule_of_the_dbc_against_the_bus_load_budget_and_the_bitrates():
    s = schedule(1e6)
    assert s["utilisation"] == pytest.approx(bus_load(1000.0, lockstep=False)["load"])
    assert s["missing"] == [] and all(r["response_s"] >= r["c_s"] for r in s["rows"])
    assert s["sensor_offset_s"] >= s["sensor_burst_s"] == pytest.approx((125 + 135 + 135) * 1e-6)
    assert schedule(5e5)["missing"] and set(schedule(2.5e5)["missing"]) >= {
        "PLANT_AIR_DATA",
        "PLANT_INERTIAL",
    }
    assert schedule(1e6, lockstep=True)["utilisation"] > s["utilisation"]
    fd = schedule(1e6, fd=True, data_bitrate=5e6)
    assert fd["utilisation"] < 0.5 * s["utilisation"] and fd["sensor_burst_s"] < s["sensor_burst_s"]


def test_hmw_bus_schedule_prints_the_table_and_the_verdicts():
    out = subprocess.run([sys.executable, "-m", "tools.cli", "bus-schedule", "--bitrate", "500000"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "PLANT_INERTIAL" in out.stdout.splitlines()[-1] and "utilisation 82.6 %" in out.stdout
    assert "phase offset, 250 us, is TOO SHORT" in out.stdout
    bad = subprocess.run([sys.executable, "-m", "tools.cli", "bus-schedule", "--bitrate", "-1"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--bitrate" in bad.stderr
