"""The CAN FD DBC (link/data/hmw_fd.dbc, link.wire.packed): a tick's plant frames in one FD frame.

The packed frame's sections are the classic frames byte for byte (their counters and
checksums included), so the FSW's frame table takes them as it takes the classic frames.
"""

import json
import random
import subprocess
import sys

import cantools
import pytest

from link.errors import SettingsError
from link.runtime.frames import tx_frames
from link.runtime.settings import NodeSettings
from link.wire.can_db import DBC_FILE, FD_DBC_FILE, schedule
from link.wire.frames import RxTable
from link.wire.packed import PACKED, Packer, Unpacker, layout

PLANT_TICK = ("SIM_TICK", "PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS")


class _Bus:
    def __init__(self):
        self.sent = []

    def send(self, msg, timeout=None):
        self.sent.append((msg.arbitration_id, bytes(msg.data), msg.is_fd, msg.bitrate_switch))


def _random_values(f, rng):
    c = f.codec
    for j, f_ in enumerate(c._fields):
        f.values[j] = rng.uniform(f_.minimum, f_.maximum)


def test_the_fd_dbc_loads_with_cantools_and_holds_every_classic_signal_with_its_scaling():
    classic, fd = cantools.database.load_file(str(DBC_FILE)), cantools.database.load_file(str(FD_DBC_FILE))
    packed = fd.get_message_by_name(PACKED)
    assert packed.length == 32 and packed.senders == ["PLANT"] and packed.cycle_time == 1
    names = {s.name for s in packed.signals}
    for frame in PLANT_TICK:
        for c in classic.get_message_by_name(frame).signals:
            s = packed.get_signal_by_name(f"{frame}__{c.name}")  # KeyError if absent
            assert (s.length, s.is_signed, s.scale, s.offset, s.minimum, s.maximum, s.unit) == (
                c.length, c.is_signed, c.scale, c.offset, c.minimum, c.maximum, c.unit), s.name
            assert (s.start - c.start) % 8 == 0 and s.start > c.start
            names.discard(s.name)
        with pytest.raises(KeyError):
            fd.get_message_by_name(frame)  # packed, not sent on its own
    assert names == {"present"}
    for m in fd.messages:  # every other frame as the classic DBC has it
        if m.name != PACKED:
            c = classic.get_message_by_name(m.name)
            assert (m.frame_id, m.length, [(s.name, s.start, s.length, s.scale) for s in m.signals]) == (
                c.frame_id, c.length, [(s.name, s.start, s.length, s.scale) for s in c.signals])
    ids = [s.frame_id for s in layout()[2]]
    assert [s.frame for s in layout()[2]] == list(PLANT_TICK) and len(set(ids)) == 4


def test_packed_sections_are_the_classic_frames_and_the_fsw_table_takes_them_as_such():
    """Random values through the plant's frames into the packed frame and out through the FSW's
    RxTable: the same values, counters and checksums as the classic frames sent one by one;
    cantools decodes the packed frame with the FD DBC to the same values; an absent section
    is zero and not taken; a corrupted section is refused by its checksum, a dropped one is a
    counter gap, a packed frame of a wrong length or with an unknown present bit is refused."""
    rng = random.Random(5)
    fd = cantools.database.load_file(str(FD_DBC_FILE))
    tx = dict(zip(PLANT_TICK, tx_frames(PLANT_TICK)))
    pack, unpack = Packer(), Unpacker()
    rx_packed, rx_classic = RxTable(list(PLANT_TICK)), RxTable(list(PLANT_TICK))
    bus, classic = _Bus(), _Bus()
    for k in range(40):
        present = [n for n in PLANT_TICK if n != "PLANT_ACTUATORS" or k % 4 == 0]
        for n in present:
            _random_values(tx[n], rng)
            tx[n].send(pack)
            classic.send(tx[n].msg)
            rx_classic.feed(tx[n].msg)
        pack.flush(bus)
        fid, data, is_fd, brs = bus.sent[-1]
        assert (fid, len(data), is_fd, brs) == (layout()[0], 32, True, True)
        sections = {s.frame: s for s in layout()[2]}
        for n in PLANT_TICK:
            s = sections[n]
            got = data[s.offset : s.offset + s.length]
            want = classic.sent[-len(present) + present.index(n)][1] if n in present else bytes(s.length)
            assert got == want, n
        assert data[0] == sum(sections[n].bit for n in present)
        decoded = fd.decode_message(fid, data, decode_choices=False)
        unpack.feed(pack.msg, rx_packed.feed)
        for n in present:
            for name, v in zip(tx[n].codec.signals, rx_packed.by_name[n].values):
                assert decoded[f"{n}__{name}"] == pytest.approx(v, abs=1e-9)
    assert rx_packed.counts() == rx_classic.counts()
    assert rx_packed.by_name["PLANT_ACTUATORS"].received == 10 and unpack.frames == 40

    tx["PLANT_AIR_DATA"].send(pack, corrupt=True)  # the section's first byte flipped
    tx["PLANT_INERTIAL"].counter = (tx["PLANT_INERTIAL"].counter + 1) & 15  # one sample dropped
    tx["PLANT_INERTIAL"].send(pack)
    pack.flush(bus)
    unpack.feed(pack.msg, rx_packed.feed)
    assert rx_packed.invalid["checksum"] == 1 and rx_packed.lost() == 1
    pack.msg.data[0] |= 0x10
    unpack.feed(pack.msg, rx_packed.feed)
    short = type(pack.msg)(arbitration_id=layout()[0], data=bytes(20), is_fd=True)
    unpack.feed(short, rx_packed.feed)
    assert unpack.bad == 2 and unpack.frames == 41


def test_the_fd_dbc_is_asked_for_by_name_and_needs_can_fd():
    with pytest.raises(SettingsError, match="can_dbc"):
        NodeSettings(can_dbc="fd64").check()
    assert NodeSettings(can_dbc="fd").check().can_dbc == "fd"
    r = subprocess.run([sys.executable, "-m", "tools.cli", "run", "--dbc", "fd", "--duration", "1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--dbc fd" in r.stderr and "--fd" in r.stderr
    classic = schedule(1e6, True, 5e6, lockstep=True)
    packed = schedule(1e6, True, 5e6, lockstep=True, dbc="fd")
    assert [r["name"] for r in packed["rows"]] == [
        "FSW_ELEVATOR_CMD", "FSW_MORPH_CMD", PACKED, "FSW_STATUS", "PLANT_STATUS"]
    assert packed["utilisation"] < classic["utilisation"] and not packed["missing"]
    assert packed["sensor_offset_s"] < classic["sensor_offset_s"]


def _fly(out):
    r = subprocess.run(
        [sys.executable, "-m", "tools.cli", "run", "--quiet", "--rerun", "off", "--mavlink", "off",
         "--duration", "3", "--bitrate", "1e6", "--fd", "--dbc", "fd", "--out", str(out)],
        capture_output=True, text=True, timeout=900,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads((out / "summary.json").read_text())


def test_a_lockstep_flight_on_the_fd_dbc_meets_the_targets_and_reruns_byte_identical(tmp_path):
    """Scenario 2, 3 s lockstep on the packed frames (at 2 s the start's transient: rms 0.059):
    completed, rms <= 0.05 and max <= 0.2 deg, one packed frame a tick on the bus with every
    section taken by the FSW, none refused; a rerun's can.log byte-identical."""
    a, b = _fly(tmp_path / "a"), _fly(tmp_path / "b")
    assert a["completed"] and a["metrics"]["rms_err_deg"] <= 0.05 and a["metrics"]["max_abs_err_deg"] <= 0.2
    assert (tmp_path / "a" / "can.log").read_bytes() == (tmp_path / "b" / "can.log").read_bytes()
    assert a["metrics"] == b["metrics"]
    bt = a["bus_timing"]
    assert bt["dbc"] == "fd" and PACKED in bt["frames"] and "PLANT_AIR_DATA" not in bt["frames"]
    n = bt["frames"][PACKED]["model_us"]["n"]
    assert n == a["ticks"]
    fsw = json.loads((tmp_path / "a" / "fsw.json").read_text())["frames"]
    assert fsw["packed"] == {"frames": n, "refused": 0}
    assert fsw["per_frame"]["PLANT_AIR_DATA"] == fsw["per_frame"]["SIM_TICK"] == n
    assert fsw["lost"] == 0 and sum(fsw["invalid"].values()) == 0 and fsw["unknown"] == 0
