"""Metrics of a run (issue spec): tracking, elevator activity, observer accuracy.

All over t >= 1 s unless stated; e = alpha - alpha_ref in deg.
"""

from __future__ import annotations

import math

import numpy as np

from tools.system import schema as ls

T_METRIC_START_S = 1.0
SETTLE_BAND_DEG = 0.1
NEGLIGIBLE_DISTURBANCE = 0.01   # rms of d below this (rad/s or rad/s^2): rel. error is null


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def settle_time(t: np.ndarray, err_deg: np.ndarray, band: float = SETTLE_BAND_DEG) -> float | None:
    """First time after which |e| <= band for the rest of the run (None: never)."""
    outside = np.flatnonzero(np.abs(err_deg) > band)
    if outside.size == 0:
        return float(t[0])
    last = outside[-1]
    return float(t[last + 1]) if last + 1 < t.size else None


def relative_rms(d: np.ndarray, d_hat: np.ndarray) -> float | None:
    rms_d = float(np.sqrt(np.mean(d * d)))
    if rms_d < NEGLIGIBLE_DISTURBANCE:
        return None
    return float(np.sqrt(np.mean((d - d_hat) ** 2)) / rms_d)


T_LATE_S = 3.0      # realistic runs: the max error once an engagement transient is over


def rate_limit_fraction(t: np.ndarray, delta: np.ndarray, rate_limit_rad_s: float) -> float | None:
    """Share of the samples (t >= 1 s) where the elevator moves at 98 % of its rate limit
    or faster."""
    late = t >= T_METRIC_START_S
    if np.count_nonzero(late) < 3:
        return None
    rate = np.abs(np.diff(delta[late]) / np.diff(t[late]))
    return float(np.mean(rate >= 0.98 * rate_limit_rad_s))


def compute_metrics(log: np.ndarray, lost: bool, duration_s: float,
                    rate_limit_rad_s: float | None = None) -> dict:
    """The metrics of a run over t >= 1 s; with the servo's rate limit (realistic runs),
    also the share of the time the elevator spends on it (rate_limit_frac)."""
    t = log[:, ls.L_T]
    err = np.degrees(log[:, ls.L_ALPHA] - log[:, ls.L_ALPHA_REF])
    late = t >= T_METRIC_START_S
    out: dict = {"lost": bool(lost)}
    if not np.any(late):
        out.update({"rms_err_deg": None, "max_abs_err_deg": None, "settle_s": None,
                    "elev_tv_deg_per_s": None, "dhat_alpha_rel_rms": None,
                    "dhat_omega_rel_rms": None})
    else:
        e = err[late]
        tv = log[:, ls.L_TV]
        span = t[late][-1] - t[late][0]
        out["rms_err_deg"] = _finite(np.sqrt(np.mean(e * e)))
        out["max_abs_err_deg"] = _finite(np.max(np.abs(e)))
        out["settle_s"] = None if lost else settle_time(t, err)
        out["elev_tv_deg_per_s"] = (
            _finite(np.degrees(tv[late][-1] - tv[late][0]) / span) if span > 0 else None
        )
        out["dhat_alpha_rel_rms"] = relative_rms(log[late, ls.L_DA], log[late, ls.L_DA_HAT])
        out["dhat_omega_rel_rms"] = relative_rms(log[late, ls.L_DW], log[late, ls.L_DW_HAT])
    out["max_abs_elev_deg"] = _finite(np.degrees(np.max(np.abs(log[:, ls.L_DELTA]))))
    out["max_abs_elev_cmd_deg"] = _finite(np.degrees(np.max(np.abs(log[:, ls.L_DELTA_CMD]))))
    out["flown_s"] = float(t[-1]) if t.size else 0.0
    out["faults"] = int(np.count_nonzero(log[:, ls.L_FAULT]))
    if rate_limit_rad_s is not None:
        out["rate_limit_frac"] = rate_limit_fraction(t, log[:, ls.L_DELTA], rate_limit_rad_s)
        after = t >= T_LATE_S
        out["max_abs_err_late_deg"] = _finite(np.max(np.abs(err[after]))) if np.any(after) else None
    return out
