"""Frame signals by name (link.wire.signals): every frame of the DBC, each signal at its
codec's position, and the nodes never index a frame's values by a bare number."""

import math
import re
from pathlib import Path

import can

from link.model import vehicle as vehicle_module
from link.model.vehicle import load_vehicle
from link.wire import signals
from link.wire.can_db import database
from link.wire.codec import codec
from link.wire.frames import TxFrame

ROOT = Path(__file__).resolve().parents[1]


def test_every_frame_names_its_signals_in_codec_order():
    assert set(signals.FRAMES) == {m.name for m in database().messages}
    for name, f in signals.FRAMES.items():
        assert getattr(signals, name) is f
        assert [getattr(f, s) for s in codec(name).signals] == list(range(len(codec(name).signals)))
        assert "counter" not in f.names and "checksum" not in f.names


def test_the_nodes_name_every_signal_they_read_or_write():
    positional = re.compile(r"\.values\[\d")
    found = [
        f"{p.relative_to(ROOT)}:{i}"
        for pkg in ("flightsw", "plant_sim")
        for p in sorted((ROOT / pkg).rglob("*.py"))
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if positional.search(line)
    ]
    assert found == []


def test_the_dbc_range_covers_the_elevator_limit_with_margin():
    """The elevator's limit is the vehicle file's, clamped once by the law: the DBC ranges
    of the command and of the measured deflection cover it with margin (1.5 times the
    shipped vehicle's, and above the largest travel a vehicle file may declare), so the
    encoder's saturation at a range end is a counted codec event, never a flight limit."""
    veh = load_vehicle()
    limit_deg = math.degrees(veh.elevator_limit_rad)
    largest_deg = vehicle_module._SCALARS[("elevator", "limit_deg")][2]
    for frame, name in (("FSW_ELEVATOR_CMD", "delta_cmd"), ("PLANT_ACTUATORS", "delta")):
        s = database().get_message_by_name(frame).get_signal_by_name(name)
        assert s.unit == "deg" and s.minimum == -s.maximum, (frame, s)
        assert s.maximum >= 1.5 * limit_deg and s.maximum > largest_deg, (frame, s.maximum, limit_deg)
    tx = TxFrame("FSW_ELEVATOR_CMD")
    with can.Bus(interface="virtual", channel="t-dbc-range") as bus:
        for value, saturated in ((limit_deg, 0), (-largest_deg, 0), (1e3, 1)):
            tx.values[signals.FSW_ELEVATOR_CMD.delta_cmd] = value
            tx.send(bus)
            assert tx.saturated == saturated, value
