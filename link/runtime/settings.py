"""A node's settings: one record, checked once, handed to the node process as one file.

Each node has one dataclass (flightsw.settings.FswSettings, plant_sim.settings.PlantSettings)
built on ``NodeSettings``: the fields every node has, units in the names, each default
written once, here or in the node's record. The parent (`hmw run`, or `hmw fsw` / `hmw plant`
started by hand) builds the record, ``check()``s it (a SettingsError naming the field), and
a launcher writes it with ``save``; the child reads it back with ``load`` and flies it as
it is: no value crosses a process boundary as a re-parsed command-line string.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from link.errors import HmwError, SettingsError
from link.model.scenarios import DURATION_S
from link.records import Record
from link.wire.protocol import DBCS, DEFAULT_HUB_PORT, DEFAULT_RATE_HZ, MODES, period_steps


@dataclass
class NodeSettings(Record):
    scenario: int = 2
    case: str | None = None  # the scenario's case: 1-based index or name; None: the first
    mode: str = "lockstep"  # lockstep | realtime
    rate_hz: float = DEFAULT_RATE_HZ
    duration_s: float = DURATION_S  # 0: until stopped
    out: Path = Path(".")
    can_interface: str | None = None  # None: python-can's configuration, else the hub
    can_channel: str | None = None
    bus_log_required: bool = (
        False  # every frame logged or not sent (lockstep under hmw run; link.wire.transport)
    )
    hub_port: int = DEFAULT_HUB_PORT
    bus_bitrate: float = 0.0  # CAN's timing on the bus, bit/s (0: none; hmw_ipc; link.wire.bus_model)
    can_dbc: str = "classic"  # classic: link/data/hmw.dbc; fd: link/data/hmw_fd.dbc (link.wire.packed)
    realtime_priority: int | None = None  # SCHED_FIFO priority (realtime mode), None: default scheduler
    cpus: list[int] | None = None
    ready_file: Path | None = None  # the launcher's start gate
    start_file: Path | None = None
    dispersion: dict | None = None  # a campaign run's dispersions
    inject: list[str] = field(default_factory=list)  # link.runtime.faults specs

    # --- checks ---------------------------------------------------------------------------
    def check(self) -> "NodeSettings":
        """Every field checked, once; SettingsError names the first bad one."""
        from link.model.scenarios import resolve_case
        from link.runtime.faults import parse_fault

        if self.mode not in MODES:
            raise SettingsError(f"mode: expected one of {', '.join(MODES)}, got {self.mode!r}")
        _positive("rate_hz", self.rate_hz)
        try:
            period_steps(self.rate_hz)
        except ValueError as exc:
            raise SettingsError(f"rate_hz: {str(exc).removeprefix('--rate: ')}") from None
        if not (self.duration_s == 0 or (math.isfinite(self.duration_s) and self.duration_s > 0)):
            raise SettingsError(
                f"duration_s: expected 0 (until stopped) or a positive number, got {self.duration_s!r}"
            )
        try:
            resolve_case(self.scenario, self.case)
        except HmwError as exc:
            raise SettingsError(f"scenario/case: {exc}") from None
        if not (isinstance(self.hub_port, int) and 0 <= self.hub_port < 65536):
            raise SettingsError(f"hub_port: expected 0-65535, got {self.hub_port!r}")
        if not isinstance(self.bus_log_required, bool):
            raise SettingsError(f"bus_log_required: expected true or false, got {self.bus_log_required!r}")
        if (
            isinstance(self.bus_bitrate, bool)
            or not isinstance(self.bus_bitrate, (int, float))
            or not (self.bus_bitrate == 0 or 1e4 <= self.bus_bitrate <= 1e7)
        ):
            raise SettingsError(
                f"bus_bitrate: expected 0 (no bus timing) or 10000 to 1e7 bit/s, got {self.bus_bitrate!r}"
            )
        if self.can_dbc not in DBCS:
            raise SettingsError(f"can_dbc: expected one of {', '.join(DBCS)}, got {self.can_dbc!r}")
        if self.realtime_priority is not None and not 1 <= self.realtime_priority <= 99:
            raise SettingsError(f"realtime_priority: expected 1-99 or None, got {self.realtime_priority!r}")
        for spec in self.inject:
            try:
                parse_fault(spec)
            except HmwError as exc:
                raise SettingsError(f"inject: {exc}") from None
        return self


def _positive(name: str, v) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise SettingsError(f"{name}: expected a positive number, got {v!r}")
