"""The plant simulator's settings record (link.runtime.settings): what `hmw plant` flies
with. Each default is written here once; `hmw run` and `hmw plant` fill it and check it once."""

from __future__ import annotations

import math
from dataclasses import dataclass

from link.errors import SettingsError
from link.runtime.settings import NodeSettings


@dataclass
class PlantSettings(NodeSettings):
    uncertainty: float | None = None     # None: the scenario's positive value
    seed: int = 1                        # sensor-noise seed
    servo_wn_rad_s: float | None = None  # None: the vehicle file's
    servo_rate_deg_s: float | None = None
    fsw_hold_s: float = 0.1              # realtime: FSW silent this long -> hold, then safe state
    fsw_safe_s: float = 0.3
    command_max_age_periods: float = (
        3.0  # realtime: a command older than this (sample to actuator) is refused
    )

    def check(self) -> "PlantSettings":
        super().check()
        if self.uncertainty is not None and not (
            math.isfinite(self.uncertainty) and -0.9 <= self.uncertainty <= 0.9
        ):
            raise SettingsError(
                f"uncertainty: expected a number between -0.9 and 0.9, got {self.uncertainty!r}"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise SettingsError(f"seed: expected a whole number, got {self.seed!r}")
        for name in ("servo_wn_rad_s", "servo_rate_deg_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise SettingsError(f"{name}: expected a positive number or None, got {v!r}")
        if isinstance(self.command_max_age_periods, bool) or not (
            isinstance(self.command_max_age_periods, (int, float))
            and 1.0 <= self.command_max_age_periods <= 100.0
        ):
            raise SettingsError(f"command_max_age_periods: expected a number of periods from 1 to 100, "
                                f"got {self.command_max_age_periods!r}")
        if not 0 < self.fsw_hold_s <= self.fsw_safe_s:
            raise SettingsError(f"fsw_hold_s: expected 0 < fsw_hold_s <= fsw_safe_s ({self.fsw_safe_s!r}), "
                                 f"got {self.fsw_hold_s!r}")
        return self
