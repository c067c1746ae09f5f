"""Reference and morph schedule of the paper's scenarios (Section 4).

alpha_ref = alpha_mean + alpha_amp sin(w t), with its analytic derivative (the law needs
alpha_c'); the morph schedule chi = t / Ts for 0 <= t <= Ts, then 1, commanded to both
wings (the asymmetric case of Scenario 5 is a travel limit of the right wing's actuator,
which the flight software sees only through the measured chi).
"""

import math

from link.runtime.jit import njit

ALPHA_REF_MEAN_RAD = math.radians(5.0)
ALPHA_REF_AMP_RAD = math.radians(5.0)
ALPHA_REF_FREQ_RAD_S = 1.0


@njit(cache=True)
def alpha_reference(t_s):
    """(alpha_c [rad], alpha_c' [rad/s]) at time t."""
    w = ALPHA_REF_FREQ_RAD_S
    return (ALPHA_REF_MEAN_RAD + ALPHA_REF_AMP_RAD * math.sin(w * t_s),
            ALPHA_REF_AMP_RAD * w * math.cos(w * t_s))


@njit(cache=True)
def morph_command(t_s, ts_s, enabled):
    """chi command of the morph manager: t / Ts, held at 1 after Ts; 0 when disabled."""
    if enabled == 0 or t_s <= 0.0:
        return 0.0
    if t_s >= ts_s:
        return 1.0
    return t_s / ts_s
