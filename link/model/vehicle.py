"""Vehicle data: the one TOML file that holds every number of the HMW, and its loader.

Both sides of the interface read the same nominal file: the plant simulator turns it into
the truth (with the scenario's uncertainty), the flight software into its onboard model.
The loader checks every field (present, the right unit, finite, in range) and names the
field in its error. ``vehicle_record`` packs the numbers into a numpy record that the
compiled kernels of both sides read (``link.model.aero`` evaluates the coefficient matrices).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from importlib import metadata, resources
from pathlib import Path

import numpy as np

from link.errors import DataFileError
from link.model.toml_file import load_toml

DEFAULT_VEHICLE_FILE = Path(str(resources.files("link") / "data" / "vehicle.toml"))

# (section, key) -> (unit, minimum, maximum). Ranges are physical plausibility bounds.
_SCALARS: dict[tuple[str, str], tuple[str, float, float]] = {
    ("flight", "altitude_m"): ("m", 0.0, 80_000.0),  # ambiance covers -5 km .. 80 km
    ("flight", "velocity0_m_s"): ("m/s", 100.0, 8000.0),
    ("flight", "alpha0_deg"): ("deg", -20.0, 30.0),
    ("flight", "gravity_m_s2"): ("m/s^2", 9.0, 10.0),
    ("mass", "total_kg"): ("kg", 1.0, 1.0e6),
    ("mass", "fuselage_inertia_kg_m2"): ("kg m^2", 1.0e-3, 1.0e8),
    ("reference", "s0_m2"): ("m^2", 1.0e-3, 1.0e4),
    ("reference", "l0_m"): ("m", 1.0e-3, 100.0),
    ("wing", "mass_each_kg"): ("kg", 0.0, 1.0e5),
    ("wing", "span_min_m"): ("m", 0.0, 200.0),
    ("wing", "span_max_m"): ("m", 0.0, 200.0),
    ("wing", "sweep_deg"): ("deg", 0.0, 80.0),
    ("wing", "centroid_x_stowed_m"): ("m", -50.0, 50.0),
    ("wing", "centroid_z_stowed_m"): ("m", 0.0, 100.0),
    ("wing", "area_gain"): ("1", 0.0, 5.0),
    ("wing", "aero_centre_x_m"): ("m", -50.0, 50.0),
    ("elevator", "limit_deg"): ("deg", 1.0, 30.0),   # inside the DBC range of delta_cmd (32.767 deg)
    ("elevator", "rate_limit_deg_s"): ("deg/s", 1.0, 2000.0),
    ("elevator", "natural_frequency_rad_s"): ("rad/s", 1.0, 2000.0),
    ("elevator", "damping_ratio"): ("1", 0.1, 5.0),
    ("wing_actuator", "time_constant_s"): ("s", 1.0e-4, 10.0),
    ("wing_actuator", "rate_limit_per_s"): ("1/s", 1.0e-3, 100.0),
}
_MATRICES = ("cl_alpha", "cl_delta", "cd_alpha", "cd_delta", "mz_alpha", "mz_delta")
_MATRIX_BOUND = 100.0  # |coefficient| above this is a typo, not a vehicle


@dataclass(frozen=True)
class VehicleData:
    """Every number of the vehicle, SI units (angles in rad)."""

    altitude_m: float
    velocity0_m_s: float
    alpha0_rad: float
    gravity_m_s2: float
    density_kg_m3: float
    mass_kg: float
    fuselage_inertia_kg_m2: float
    s0_m2: float
    l0_m: float
    wing_mass_kg: float
    span_min_m: float
    span_max_m: float
    sweep_rad: float
    wing_x_stowed_m: float
    wing_z_stowed_m: float
    area_gain: float
    aero_centre_x_m: float
    elevator_limit_rad: float
    elevator_rate_limit_rad_s: float
    elevator_wn_rad_s: float
    elevator_zeta: float
    wing_tau_s: float
    wing_rate_limit_per_s: float
    cl_alpha: np.ndarray
    cl_delta: np.ndarray
    cd_alpha: np.ndarray
    cd_delta: np.ndarray
    mz_alpha: np.ndarray
    mz_delta: np.ndarray

    @property
    def wing_extension_m(self) -> float:
        """Travel of one telescoping panel from chi = 0 to chi = 1."""
        return 0.5 * (self.span_max_m - self.span_min_m)

    @property
    def wing_x_travel_m(self) -> float:
        """Aft travel of a panel centroid from chi = 0 to chi = 1 (swept telescoping axis)."""
        return self.wing_extension_m * math.tan(self.sweep_rad)


def _entry(doc: dict, section: str, key: str, source: str) -> dict:
    if section not in doc or not isinstance(doc[section], dict):
        raise DataFileError(source, section, "section is missing")
    if key not in doc[section]:
        raise DataFileError(source, f"{section}.{key}", "field is missing")
    entry = doc[section][key]
    if not isinstance(entry, dict) or "value" not in entry or "unit" not in entry:
        raise DataFileError(
            source, f"{section}.{key}", "expected a table {value = ..., unit = ..., source = ...}"
        )
    if not isinstance(entry.get("source", ""), str) or not entry.get("source"):
        raise DataFileError(source, f"{section}.{key}", "every number needs a non-empty 'source'")
    return entry


def _scalar(doc: dict, section: str, key: str, source: str) -> float:
    unit, lo, hi = _SCALARS[(section, key)]
    entry = _entry(doc, section, key, source)
    name = f"{section}.{key}"
    if entry["unit"] != unit:
        raise DataFileError(source, name, f"unit is {entry['unit']!r}, expected {unit!r}")
    value = entry["value"]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DataFileError(source, name, f"expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise DataFileError(source, name, f"value {value} is not finite")
    if not lo <= value <= hi:
        raise DataFileError(source, name, f"value {value} {unit} outside [{lo}, {hi}]")
    return value


def _matrix(doc: dict, key: str, source: str) -> np.ndarray:
    entry = _entry(doc, "aero", key, source)
    name = f"aero.{key}"
    try:
        m = np.array(entry["value"], dtype=float)
    except (TypeError, ValueError):
        raise DataFileError(source, name, "expected a 2x3 matrix of numbers") from None
    if m.shape != (2, 3):
        raise DataFileError(source, name, f"expected a 2x3 matrix (rows [1, chi]), got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise DataFileError(source, name, "matrix holds a non-finite value")
    if np.any(np.abs(m) > _MATRIX_BOUND):
        raise DataFileError(source, name, f"a coefficient exceeds {_MATRIX_BOUND} in magnitude")
    if entry["unit"] != "1":
        raise DataFileError(source, name, f"unit is {entry['unit']!r}, expected '1'")
    m.setflags(write=False)
    return m


_ATMOSPHERE_MEMO = Path(__file__).resolve().parents[2] / ".numba-cache" / "atmosphere.json"


def air_density(altitude_m: float) -> float:
    """The US Standard Atmosphere 1976 density at ``altitude_m`` (ambiance), memoised on
    disk per ambiance version: importing ambiance imports scipy.optimize, 0.2-0.8 s of
    every node's start-up for one number. A memo that cannot be read or written is
    recomputed; the value is ambiance's either way."""
    key = f"ambiance {metadata.version('ambiance')}: {altitude_m!r}"
    try:
        memo = json.loads(_ATMOSPHERE_MEMO.read_text())
        if isinstance(memo.get(key), float):
            return memo[key]
    except (OSError, ValueError, AttributeError):
        memo = {}
    from ambiance import Atmosphere

    density = float(Atmosphere(altitude_m).density[0])
    try:
        _ATMOSPHERE_MEMO.parent.mkdir(parents=True, exist_ok=True)
        tmp = _ATMOSPHERE_MEMO.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps({**(memo if isinstance(memo, dict) else {}), key: density}))
        tmp.replace(_ATMOSPHERE_MEMO)
    except OSError:
        pass
    return density


def load_vehicle(path: str | Path | None = None) -> VehicleData:
    """Read and check a vehicle file; raises DataFileError naming the field."""
    path = Path(path) if path is not None else DEFAULT_VEHICLE_FILE
    source = path.name
    doc = load_toml(path)
    s = {k: _scalar(doc, sec, k, source) for (sec, k) in _SCALARS}
    if s["span_max_m"] <= s["span_min_m"]:
        raise DataFileError(source, "wing.span_max_m", "must be larger than wing.span_min_m")
    if 2.0 * s["mass_each_kg"] >= s["total_kg"]:
        raise DataFileError(source, "wing.mass_each_kg", "two wings outweigh the whole vehicle")
    density = air_density(s["altitude_m"])
    deg = math.pi / 180.0
    return VehicleData(
        altitude_m=s["altitude_m"],
        velocity0_m_s=s["velocity0_m_s"],
        alpha0_rad=s["alpha0_deg"] * deg,
        gravity_m_s2=s["gravity_m_s2"],
        density_kg_m3=density,
        mass_kg=s["total_kg"],
        fuselage_inertia_kg_m2=s["fuselage_inertia_kg_m2"],
        s0_m2=s["s0_m2"],
        l0_m=s["l0_m"],
        wing_mass_kg=s["mass_each_kg"],
        span_min_m=s["span_min_m"],
        span_max_m=s["span_max_m"],
        sweep_rad=s["sweep_deg"] * deg,
        wing_x_stowed_m=s["centroid_x_stowed_m"],
        wing_z_stowed_m=s["centroid_z_stowed_m"],
        area_gain=s["area_gain"],
        aero_centre_x_m=s["aero_centre_x_m"],
        elevator_limit_rad=s["limit_deg"] * deg,
        elevator_rate_limit_rad_s=s["rate_limit_deg_s"] * deg,
        elevator_wn_rad_s=s["natural_frequency_rad_s"],
        elevator_zeta=s["damping_ratio"],
        wing_tau_s=s["time_constant_s"],
        wing_rate_limit_per_s=s["rate_limit_per_s"],
        **{k: _matrix(doc, k, source) for k in _MATRICES},
    )


# The record the compiled kernels read. Coefficient matrices are 2x3 sub-arrays.
VEHICLE_DTYPE = np.dtype(
    [
        ("rho", "f8"), ("g", "f8"), ("m", "f8"), ("j_f", "f8"), ("s0", "f8"), ("l0", "f8"),
        ("m_wing", "f8"), ("sx_stowed", "f8"), ("sx_travel", "f8"),
        ("cl_a", "f8", (2, 3)), ("cl_d", "f8", (2, 3)),
        ("cd_a", "f8", (2, 3)), ("cd_d", "f8", (2, 3)),
        ("mz_a", "f8", (2, 3)), ("mz_d", "f8", (2, 3)),
    ]
)


def vehicle_record(v: VehicleData, aero_scale: float | tuple[float, float, float] = 1.0) -> np.ndarray:
    """Pack the vehicle into a one-element record array.

    ``aero_scale`` multiplies the aerodynamic coefficients: 1 + u for an aerodynamic
    uncertainty u (the paper's +-20 % and +-40 %), or one factor per coefficient group
    (lift, drag, pitching moment) for the dispersion campaigns. Only the plant uses it.
    """
    scales = (aero_scale,) * 3 if isinstance(aero_scale, (int, float)) else tuple(aero_scale)
    group = {"cl": scales[0], "cd": scales[1], "mz": scales[2]}
    rec = np.zeros(1, dtype=VEHICLE_DTYPE)
    r = rec[0]
    r["rho"], r["g"], r["m"], r["j_f"] = v.density_kg_m3, v.gravity_m_s2, v.mass_kg, v.fuselage_inertia_kg_m2
    r["s0"], r["l0"] = v.s0_m2, v.l0_m
    r["m_wing"], r["sx_stowed"], r["sx_travel"] = v.wing_mass_kg, v.wing_x_stowed_m, v.wing_x_travel_m
    for name, field in (("cl_alpha", "cl_a"), ("cl_delta", "cl_d"), ("cd_alpha", "cd_a"),
                        ("cd_delta", "cd_d"), ("mz_alpha", "mz_a"), ("mz_delta", "mz_d")):
        r[field] = group[field[:2]] * getattr(v, name)
    return rec
