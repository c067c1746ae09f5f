"""The flight recorder's settings (`hmw record`, started by `hmw run`): one record, from the
options or from the file the launcher writes for it (link.records). Kept apart from
tools.system.recorder so that the launcher builds it without importing Rerun or numba."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from link.errors import SettingsError
from link.records import Record

RECORDER_MODES = ("save", "spawn", "connect")


@dataclass
class RecorderSettings(Record):
    """``out``: the flight's folder (the nodes' rings are found from it; flight.rrd goes
    there); ``mode``: save the recording, spawn a viewer (and save), or connect to the
    viewer at ``url``."""

    out: Path = Path(".")
    mode: str = "save"
    url: str | None = None
    ready_file: Path | None = None

    def check(self) -> RecorderSettings:
        if self.mode not in RECORDER_MODES:
            raise SettingsError(f"mode: expected one of {', '.join(RECORDER_MODES)}, got {self.mode!r}")
        if (self.mode == "connect") != (self.url is not None):
            raise SettingsError("url: a viewer's URL with mode connect, and only then")
        return self
