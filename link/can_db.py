"""The CAN database (link/data/hmw.dbc): the single source of truth for every frame."""

from functools import lru_cache
from importlib import resources
from pathlib import Path

import cantools

DBC_FILE = Path(str(resources.files("link") / "data" / "hmw.dbc"))


@lru_cache(maxsize=1)
def database() -> cantools.database.can.Database:
    return cantools.database.load_file(str(DBC_FILE))


def signal_resolution(frame: str, signal: str) -> float:
    """Scale (one LSB, in the signal's unit) of a signal of the DBC."""
    return float(database().get_message_by_name(frame).get_signal_by_name(signal).scale)


def cycle_time_s(frame: str) -> float:
    """The frame's GenMsgCycleTime, in seconds."""
    return database().get_message_by_name(frame).cycle_time * 1e-3
