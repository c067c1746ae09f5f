"""Each frame's signals by name, generated from the DBC: ``PLANT_AIR_DATA.alpha`` is the
position of PLANT_AIR_DATA's ``alpha`` in the frame's values (``TxFrame.values``,
``RxFrame.values``, a row of ``link.wire.frame_table``'s tables): the order of
``link.wire.codec.codec(name).signals``, counter and checksum excluded. A node names a
signal, never its position, so a signal added to or moved in the DBC moves with it.

One namespace per frame of the DBC, named as the DBC names it, built at import.
"""

from __future__ import annotations

from link.wire.can_db import database
from link.wire.codec import codec


class FrameSignals:
    """The positions of one frame's data signals, as attributes (``names`` in order)."""

    def __init__(self, frame: str):
        self.frame = frame
        self.names = codec(frame).signals
        for i, n in enumerate(self.names):
            setattr(self, n, i)

    def __repr__(self) -> str:
        return f"{self.frame}({', '.join(f'{n}={i}' for i, n in enumerate(self.names))})"


FRAMES = {m.name: FrameSignals(m.name) for m in database().messages}

FSW_ELEVATOR_CMD = FRAMES["FSW_ELEVATOR_CMD"]
FSW_MORPH_CMD = FRAMES["FSW_MORPH_CMD"]
FSW_STATUS = FRAMES["FSW_STATUS"]
SIM_TICK = FRAMES["SIM_TICK"]
PLANT_AIR_DATA = FRAMES["PLANT_AIR_DATA"]
PLANT_INERTIAL = FRAMES["PLANT_INERTIAL"]
PLANT_ACTUATORS = FRAMES["PLANT_ACTUATORS"]
PLANT_STATUS = FRAMES["PLANT_STATUS"]
