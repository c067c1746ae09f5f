"""The flight log: one row per logged instant, the layout both the offline closed loop
(tools.system.closed_loop) and a two-process flight's joined logs (tools.system.flight_log)
produce, and the one the metrics, figures and signal ranges read. Names carry their units."""

LOG_CHANNELS = (
    "t_s", "alpha_rad", "alpha_ref_rad", "delta_rad", "delta_cmd_rad", "omega_z_rad_s",
    "theta_rad", "v_m_s", "chi_left", "chi_right", "d_alpha_rad_s", "d_alpha_hat_rad_s",
    "d_omega_rad_s2", "d_omega_hat_rad_s2", "f_sx_n", "f_sy_n", "m_sg_n_m", "m_sd_n_m",
    "elev_tv_cum_rad", "omega_zc_rad_s", "omega_zd_rad_s", "fault",
)
(L_T, L_ALPHA, L_ALPHA_REF, L_DELTA, L_DELTA_CMD, L_OMEGA, L_THETA, L_V, L_CHI1, L_CHI2,
 L_DA, L_DA_HAT, L_DW, L_DW_HAT, L_FSX, L_FSY, L_MSG, L_MSD, L_TV, L_WZC, L_WZD,
 L_FAULT) = range(len(LOG_CHANNELS))
N_LOG = len(LOG_CHANNELS)
