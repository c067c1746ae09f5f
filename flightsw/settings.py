"""The flight software's settings record (link.runtime.settings): what `hmw fsw` flies with.
Each default is written here once; `hmw run` and `hmw fsw` fill it and check it once."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from link.errors import HmwError, SettingsError
from link.model.scenarios import CONTROLLERS
from link.records import Record
from link.runtime.settings import NodeSettings

LAWS = ("flight", "paper")


def parse_url(url: str) -> tuple[str, int]:
    """The ground station's ``udpout:HOST:PORT`` (HOST must be the loopback) -> (host, port)."""
    parts = url.split(":")
    if len(parts) != 3 or parts[0] != "udpout":
        raise HmwError(f"--mavlink: expected udpout:127.0.0.1:PORT or 'off', got {url!r}")
    host, port = parts[1], parts[2]
    if host not in ("127.0.0.1", "localhost"):
        raise HmwError(f"--mavlink: the ground station must be on 127.0.0.1, got {host!r}")
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise HmwError(f"--mavlink: bad port {port!r}")
    return "127.0.0.1", int(port)


@dataclass
class FswSettings(NodeSettings):
    controller: str = "fixed-time"
    law: str = "flight"             # flight | paper (CTL_MODE)
    phase_us: float = 250.0         # realtime: the control tick's offset after the plant's
    sensor_wait_us: float = 500.0  # realtime: the longest wait for the tick's own sample
    spin_us: float = 300.0  # realtime: the last part of the wait for a deadline, spun rather than slept
    params: dict | None = None      # law parameters by name (flightsw.params), e.g. {"FLT_K1": 5}
    mavlink: str = "udpout:127.0.0.1:14550"     # or "off"
    sysid: int = 1                  # MAVLink system id
    stale_periods: int = 3          # an input older than this many of its frame's periods is stale
    failsafe_s: float = 0.010       # stale this long -> FAILSAFE
    recover_ticks: int = 20         # every input fresh for this many ticks -> back to RUN
    stuck_samples: int = 25  # alpha bit-identical in this many air-data frames in a row -> stuck
    actuator_residual_deg: float = (
        0.1  # |measured - onboard servo model| above this plus ... (0: monitor off)
    )
    actuator_lag_s: float = 0.008   # ... this many seconds of the model's rate (the servos' spread of lag)
    actuator_samples: int = 2       # ... in this many actuator frames in a row -> elevator failed
    # The travel the elevator is sure to reach (the campaign's dispersed travel: 15-20 deg): a
    # deflection at or beyond it, short of the model on the model's side, is at its stop, not
    # jammed (the model saturates at the vehicle file's travel, which a vehicle may not reach).
    actuator_stop_deg: float = 15.0
    # After the law is re-initialised (back to RUN from FAILSAFE) the servo is still on its way
    # to the failsafe's trim while the model restarts at rest at the measured deflection, and
    # after stale inputs the plant flew the commands late: the actuator monitor re-arms this
    # long after either (some 4 of the servo's time constants at 80 rad/s).
    actuator_rearm_s: float = 0.1

    def check(self) -> "FswSettings":
        super().check()
        if self.controller not in CONTROLLERS:
            raise SettingsError(
                f"controller: expected one of {', '.join(CONTROLLERS)}, got {self.controller!r}"
            )
        if self.law not in LAWS:
            raise SettingsError(f"law: expected one of {', '.join(LAWS)}, got {self.law!r}")
        if not (0 <= self.phase_us < 1e6 / self.rate_hz):
            raise SettingsError(
                f"phase_us: expected 0 to one period ({1e6 / self.rate_hz:g} us), got {self.phase_us!r}"
            )
        for name in ("sensor_wait_us", "spin_us"):
            if not (0 <= getattr(self, name) <= 1e6 / self.rate_hz):
                raise SettingsError(f"{name}: expected 0 to one period, got {getattr(self, name)!r}")
        if not (isinstance(self.sysid, int) and 1 <= self.sysid <= 255):
            raise SettingsError(f"sysid: expected 1-255, got {self.sysid!r}")
        for name in ("stale_periods", "recover_ticks", "stuck_samples", "actuator_samples"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "stuck_samples" else 1):
                raise SettingsError(
                    f"{name}: expected a whole number >= {0 if name == 'stuck_samples' else 1}, got {v!r}"
                )
        if not (0 <= self.actuator_residual_deg < 1e3):
            raise SettingsError(
                f"actuator_residual_deg: expected 0 (off) to 1000 deg, got {self.actuator_residual_deg!r}"
            )
        if not (0 < self.actuator_stop_deg <= 90):
            raise SettingsError(f"actuator_stop_deg: expected 0 to 90 deg, got {self.actuator_stop_deg!r}")
        if not (0 <= self.actuator_rearm_s <= 10):
            raise SettingsError(f"actuator_rearm_s: expected 0 to 10 s, got {self.actuator_rearm_s!r}")
        if not (0 <= self.actuator_lag_s <= 1):
            raise SettingsError(f"actuator_lag_s: expected 0 to 1 s, got {self.actuator_lag_s!r}")
        if not self.failsafe_s > 0:
            raise SettingsError(f"failsafe_s: expected a positive number, got {self.failsafe_s!r}")
        if self.mavlink != "off":
            parse_url(self.mavlink)
        if self.params:
            from flightsw.params import ParameterSet

            ParameterSet.for_variant(self.controller, dict(self.params))     # a bad name or value: named
        return self


@dataclass
class TelemetrySettings(Record):
    """The telemetry process's settings (flightsw.telemetry), derived from the FSW's own
    (``of``) and handed over as DIR/telemetry.settings.json: the flight's folder (its rings),
    the ground station's URL, the control rate, the MAVLink system id, the ready file the FSW
    waits for, and the FSW's CPUs, which the process keeps off."""

    out: Path = Path(".")
    url: str = FswSettings.mavlink
    rate_hz: float = FswSettings.rate_hz
    sysid: int = FswSettings.sysid
    ready_file: Path | None = None
    node_cpus: list[int] = field(default_factory=list)

    @classmethod
    def of(cls, fsw: FswSettings, ready_file: Path | None, node_cpus) -> TelemetrySettings:
        return cls(fsw.out, fsw.mavlink, fsw.rate_hz, fsw.sysid, ready_file, sorted(node_cpus or ())).check()

    def check(self) -> TelemetrySettings:
        try:
            parse_url(self.url)
        except HmwError as exc:
            raise SettingsError(f"url: {str(exc).removeprefix('--mavlink: ')}") from None
        rate = self.rate_hz
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not rate > 0:
            raise SettingsError(f"rate_hz: expected a positive number, got {self.rate_hz!r}")
        if not (isinstance(self.sysid, int) and 1 <= self.sysid <= 255):
            raise SettingsError(f"sysid: expected 1-255, got {self.sysid!r}")
        if not all(isinstance(c, int) and c >= 0 for c in self.node_cpus):
            raise SettingsError(f"node_cpus: expected CPU numbers, got {self.node_cpus!r}")
        return self

