"""The CAN FD variant of the DBC (link/data/hmw_fd.dbc): a tick's plant frames in one FD frame.

``hmw run --fd --dbc fd`` flies it. Its packed frame, PLANT_SENSORS_FD, is a container of
the classic frames SIM_TICK, PLANT_AIR_DATA, PLANT_INERTIAL and PLANT_ACTUATORS: after a
4-bit ``present`` mask (bit i: section i is in this frame) each is a section holding the
classic frame's bytes as they are, its rolling counter and its checksum (over its classic
id) included, so each device keeps its own health on the bus (a dropped or corrupted air
data sample is seen as on the classic bus) and both nodes keep their frame tables: the
plant's TxFrames encode into their sections (``Packer``, a bus to them), the FSW's RxTable
takes each present section as the classic frame it is (``Unpacker``).

The layout is generated from the FD DBC: a section is every signal named
``FRAME__signal``; ``layout()`` checks that each sits where the classic frame has it,
shifted by whole bytes, with the same length, scaling, range and saturation flag.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import can

from link.wire.can_db import database, fd_database
from link.wire.frames import put_on_bus

PACKED = "PLANT_SENSORS_FD"
PRESENT = "present"


@dataclass(frozen=True)
class Section:
    frame: str  # the classic frame it holds
    frame_id: int  # its classic id
    bit: int  # its bit of ``present``
    offset: int  # its first byte in the packed frame
    length: int  # its classic DLC


def _same(a, b) -> bool:
    keys = ("length", "is_signed", "scale", "offset", "minimum", "maximum", "byte_order")
    attr = lambda s: s.dbc.attributes.get("HmwSaturates") if s.dbc else None  # noqa: E731
    va, vb = attr(a), attr(b)
    return all(getattr(a, k) == getattr(b, k) for k in keys) and (va and va.value) == (vb and vb.value)


@lru_cache(maxsize=1)
def layout() -> tuple[int, int, tuple[Section, ...]]:
    """(id, length, sections) of the packed frame, from the FD DBC, checked against the classic."""
    m = fd_database().get_message_by_name(PACKED)
    present = m.get_signal_by_name(PRESENT)
    groups: dict[str, list] = {}
    for s in m.signals:
        if s.name != PRESENT:
            frame, _, name = s.name.partition("__")
            groups.setdefault(frame, []).append((name, s))
    sections = []
    for i, (frame, sigs) in enumerate(groups.items()):
        classic = database().get_message_by_name(frame)
        offset = min(s.start for _, s in sigs) // 8
        if {n for n, _ in sigs} != {s.name for s in classic.signals}:
            raise ValueError(f"{PACKED}: section {frame} lacks signals of the classic frame")
        for name, s in sigs:
            c = classic.get_signal_by_name(name)
            if s.start != c.start + 8 * offset or not _same(s, c):
                raise ValueError(f"{PACKED}.{s.name}: not where or as {frame}.{name} is")
        sections.append(Section(frame, classic.frame_id, 1 << i, offset, classic.length))
    if present.start != 0 or present.length != len(sections):
        raise ValueError(f"{PACKED}: needs a {len(sections)}-bit '{PRESENT}' at bit 0")
    return m.frame_id, m.length, tuple(sections)


class Packer:
    """The plant's side: a bus for the packed frames' TxFrames (``send`` copies a frame into
    its section), then ``flush(bus)`` sends the tick's packed frame, absent sections zero."""

    def __init__(self):
        frame_id, length, sections = layout()
        self.msg = can.Message(arbitration_id=frame_id, is_extended_id=False, is_fd=True,
                               bitrate_switch=True, data=bytearray(length))
        self.sections = {s.frame_id: s for s in sections}
        self._zero = {s.frame_id: bytes(s.length) for s in sections}
        self.present = 0

    def send(self, msg: can.Message, timeout=None) -> None:
        s = self.sections[msg.arbitration_id]
        self.msg.data[s.offset : s.offset + s.length] = msg.data
        self.present |= s.bit

    def flush(self, bus: can.BusABC) -> bool:
        """The packed frame on ``bus`` (nothing when no section is present)."""
        if not self.present:
            return True
        data = self.msg.data
        for s in self.sections.values():
            if not self.present & s.bit:
                data[s.offset : s.offset + s.length] = self._zero[s.frame_id]
        data[0] = self.present
        self.present = 0
        return put_on_bus(bus, self.msg, PACKED)


class Unpacker:
    """The FSW's side: ``feed(msg, take)`` calls ``take`` with each present section of a
    packed frame as its classic frame (one preallocated message each); a packed frame of a
    wrong length or with an unknown present bit is refused and counted (``bad``)."""

    def __init__(self):
        self.frame_id, self.length, sections = layout()
        self.sections = tuple(
            (s.bit, s.offset, s.offset + s.length,
             can.Message(arbitration_id=s.frame_id, is_extended_id=False, data=bytearray(s.length)))
            for s in sections
        )
        self.known = sum(s.bit for s in sections)
        self.frames = self.bad = 0

    def feed(self, msg: can.Message, take) -> None:
        data = msg.data
        if len(data) != self.length or data[0] & ~self.known:
            self.bad += 1
            return
        self.frames += 1
        for bit, start, end, sub in self.sections:
            if data[0] & bit:
                sub.data[:] = data[start:end]
                sub.timestamp = msg.timestamp
                take(sub)
