"""Sensor models of the plant: bias, white noise and quantization per channel.

Resolutions are those the CAN frames carry (link/data/hmw.dbc), so an offline realistic
run and a two-process flight see the same numbers. Noise comes from numba's generator,
seeded per run (``seed_noise``), so runs are reproducible.
"""

import math

import numpy as np

from link.runtime.jit import njit
from link.wire.can_db import cycle_time_s, signal_resolution
from link.wire.protocol import DEFAULT_RATE_HZ
from plant_sim.dynamics import IALPHA, ICHI1, ICHI2, IDELTA, IOMEGA, ITHETA, IV

# Measured channels, in this order.
M_ALPHA, M_V, M_OMEGA, M_THETA, M_DELTA, M_CHI1, M_CHI2 = range(7)
N_MEAS = 7
MEAS_NAMES = ("alpha_rad", "v_m_s", "omega_z_rad_s", "theta_rad", "delta_rad", "chi_left", "chi_right")
_STATE_OF = np.array([IALPHA, IV, IOMEGA, ITHETA, IDELTA, ICHI1, ICHI2])

SENSOR_DTYPE = np.dtype([
    ("noise", "f8", (N_MEAS,)),       # 1-sigma white noise, SI units
    ("bias", "f8", (N_MEAS,)),
    ("resolution", "f8", (N_MEAS,)),  # 0: no quantization
    ("divider", "i8", (N_MEAS,)),     # sampled every `divider` control ticks (<= 1: every tick)
])

# The frame that carries each measured channel: its cycle time is the sensor's rate.
FRAME_OF = ("PLANT_AIR_DATA", "PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_INERTIAL",
            "PLANT_ACTUATORS", "PLANT_ACTUATORS", "PLANT_ACTUATORS")

# Default noise (1 sigma), project choices documented in docs/model.md.
DEFAULT_NOISE = {
    "alpha_rad": math.radians(0.005),     # flush air data alpha
    "v_m_s": 0.5,
    "omega_z_rad_s": math.radians(0.01),  # tactical-grade gyro at 1 kHz
    "theta_rad": math.radians(0.002),
    "delta_rad": math.radians(0.005),     # servo position pick-off
    "chi_left": 1e-4,
    "chi_right": 1e-4,
}


def can_resolutions() -> np.ndarray:
    """One LSB of each measured channel as carried on the bus, SI units."""
    deg = math.pi / 180.0
    return np.array([
        signal_resolution("PLANT_AIR_DATA", "alpha") * deg,
        signal_resolution("PLANT_AIR_DATA", "airspeed"),
        signal_resolution("PLANT_INERTIAL", "omega_z") * deg,
        signal_resolution("PLANT_INERTIAL", "theta") * deg,
        signal_resolution("PLANT_ACTUATORS", "delta") * deg,
        signal_resolution("PLANT_ACTUATORS", "chi_left"),
        signal_resolution("PLANT_ACTUATORS", "chi_right"),
    ])


def sample_dividers(control_rate_hz: float) -> np.ndarray:
    """Control ticks between two samples of each channel: its frame's cycle time in the DBC
    over the control period (at least 1)."""
    return np.array([max(1, int(round(cycle_time_s(f) * control_rate_hz))) for f in FRAME_OF])


def sensor_record(realistic: bool, noise_scale: float = 1.0,
                  control_rate_hz: float = DEFAULT_RATE_HZ) -> np.ndarray:
    """Ideal sensors (exact, every tick) or the realistic set (CAN resolutions, default
    noise, each channel at its frame's rate)."""
    rec = np.zeros(1, dtype=SENSOR_DTYPE)
    rec[0]["divider"] = 1
    if realistic:
        rec[0]["resolution"] = can_resolutions()
        rec[0]["noise"] = noise_scale * np.array([DEFAULT_NOISE[n] for n in MEAS_NAMES])
        rec[0]["divider"] = sample_dividers(control_rate_hz)
    return rec


@njit(cache=True)
def seed_noise(seed):
    np.random.seed(seed)


@njit(cache=True)
def sampled(cfg, i, tick):
    """True when channel i takes a new sample at control tick ``tick``."""
    return cfg.divider[i] <= 1 or tick % cfg.divider[i] == 0


@njit(cache=True)
def measure(x, cfg, out, raw, tick):
    """Update in ``out`` (N_MEAS) the channels sampled at control tick ``tick``, and in
    ``raw`` the same samples before quantization (bias and noise in, the bus's resolution
    not yet); the others hold their last sample (the first call, at tick 0, samples
    every channel)."""
    for i in range(N_MEAS):
        if not sampled(cfg, i, tick):
            continue
        y = x[_STATE_OF[i]] + cfg.bias[i]
        if cfg.noise[i] > 0.0:
            y += cfg.noise[i] * np.random.standard_normal()
        raw[i] = y
        r = cfg.resolution[i]
        if r > 0.0:
            y = r * math.floor(y / r + 0.5)
        out[i] = y
