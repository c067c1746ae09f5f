"""The hub's settings: one record, from `hmw hub`'s options or from the file `hmw run`
writes for it (link.records). Kept apart from link.wire.hub so that a launcher can build
it without importing python-can."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from link.errors import SettingsError
from link.records import Record
from link.wire.protocol import DEFAULT_HUB_PORT

DEFAULT_TRANSPORT = "remote"
TRANSPORTS = ("remote", "ipc")
# `hmw hub` alone: nodes started by hand find it with no configuration; `hmw run` uses the topology's bus
DEFAULT_TRANSPORT = "remote"
TRANSPORTS = ("remote", "ipc")


@dataclass
class HubSettings(Record):
    """The hub's settings (`hmw hub`'s options, or the file `hmw run` writes for it).

    ``sim_rate_hz``: lockstep, the log stamped in simulated time at this control rate (None:
    the monotonic clock); ``append`` and ``sim_start_s``: a hub restarted during a flight,
    appending to the same log at the simulated time the bus is at; ``bitrate``: CAN's timing
    on the hmw_ipc bus (0: none); ``rt``: SCHED_FIFO at the hub's place in
    link/data/topology.toml (applied by the command that starts it)."""

    transport: str = DEFAULT_TRANSPORT
    port: int = DEFAULT_HUB_PORT            # TCP port on 127.0.0.1 (remote); 0 picks a free one
    channel: str = "hmw"                    # the virtual channel, or the hmw_ipc channel folder
    log: Path | None = None                 # every frame, python-can .log format
    stats: Path | None = None               # frame counts (JSON), written on exit
    ready_file: Path | None = None
    sim_rate_hz: float | None = None
    append: bool = False
    sim_start_s: float = 0.0
    bitrate: float = 0.0
    rt: bool = False

    def check(self) -> HubSettings:
        if self.transport not in TRANSPORTS:
            raise SettingsError(f"transport: expected one of {', '.join(TRANSPORTS)}, got {self.transport!r}")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 <= self.port < 65536:
            raise SettingsError(f"port: expected 0-65535, got {self.port!r}")
        if self.sim_rate_hz is not None and not _positive_number(self.sim_rate_hz):
            raise SettingsError(f"sim_rate_hz: expected a positive number or None, got {self.sim_rate_hz!r}")
        if not (_positive_number(self.sim_start_s) or self.sim_start_s == 0):
            raise SettingsError(f"sim_start_s: expected 0 or more, got {self.sim_start_s!r}")
        if not (self.bitrate == 0 or (_positive_number(self.bitrate) and 1e4 <= self.bitrate <= 1e7)):
            raise SettingsError(
                f"bitrate: expected 0 (no bus timing) or 10000 to 1e7 bit/s, got {self.bitrate!r}"
            )
        if self.bitrate and self.transport != "ipc":
            raise SettingsError("bitrate: CAN's timing is modelled on the hmw_ipc bus only (transport ipc)")
        for name in ("append", "rt"):
            if not isinstance(getattr(self, name), bool):
                raise SettingsError(f"{name}: expected true or false, got {getattr(self, name)!r}")
        return self


def _positive_number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) and v > 0
