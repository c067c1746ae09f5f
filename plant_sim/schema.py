"""The plant's log channels: ``plant.arrows`` "truth", one row per control tick at the
sample instant t_k; tools and the recorder read them from here, not from the node."""

from plant_sim.dynamics import AUX_NAMES, N_AUX, N_STATE, STATE_NAMES
from plant_sim.sensors import MEAS_NAMES, N_MEAS

# the state's time derivatives (dynamics' state order), each named with its unit
STATE_RATE_NAMES = (
    "dv_dt_m_s2",
    "dalpha_dt_rad_s",
    "dtheta_dt_rad_s",
    "domega_z_dt_rad_s2",
    "ddelta_dt_rad_s",
    "ddelta_dot_dt_rad_s2",
    "dchi_left_dt_1_s",
    "dchi_right_dt_1_s",
)
assert len(STATE_RATE_NAMES) == N_STATE and len(STATE_NAMES) == N_STATE and len(AUX_NAMES) == N_AUX
# the state (dynamics.STATE_NAMES), its rates, the auxiliary outputs of the derivative
# evaluation (dynamics.AUX_NAMES; the deflection and chis the forces were computed with
# are prefixed aux_, apart from the state's own)
TRUTH_CHANNELS = (
    ("t_s",)
    + STATE_NAMES
    + STATE_RATE_NAMES
    + tuple(f"aux_{n}" if n in STATE_NAMES else n for n in AUX_NAMES)
    + ("elev_tv_cum_rad", "delta_applied_rad", "chi_left_cmd", "chi_right_cmd")
    + tuple(f"raw_{n}" for n in MEAS_NAMES)
    + tuple(f"sent_{n}" for n in MEAS_NAMES)
    + ("command_s2a_us", "command_age_ticks")
)
TR_T = 0
TR_X = 1
TR_DX = TR_X + N_STATE
TR_AUX = TR_DX + N_STATE
TR_TV = TR_AUX + N_AUX
TR_DELTA_APPLIED = TR_TV + 1
TR_CHI_CMD = TR_TV + 2
TR_RAW = TR_CHI_CMD + 2            # each sensor's sample before quantization (SI units)
TR_SENT = TR_RAW + N_MEAS          # ... and as put on the bus: quantized, injected faults in
TR_CMD_S2A = (
    TR_SENT + N_MEAS
)  # realtime: the elevator command taken at this tick, its sample's instant to now (us)
TR_CMD_AGE = TR_CMD_S2A + 1  # ... and the ticks since that sample; NaN: none taken (none came, or refused)
N_TRUTH = len(TRUTH_CHANNELS)
