"""A two-process flight's logs joined into the offline log layout (tools.system.closed_loop).

Its own module so that the launcher (tools.system.flight) starts its processes without loading
the nodes' modules or compiling anything; it imports this after the flight.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flightsw.guidance import alpha_reference
from flightsw.onboard_model import onboard_terms
from flightsw.schema import F_DA_HAT, F_DW_HAT, F_FAULT, F_WZC, F_WZD, FSW_CHANNELS
from link.model.vehicle import load_vehicle, vehicle_record
from link.runtime.jit import njit
from link.runtime.logstream import arrow_schema, log_path, read_array
from plant_sim.dynamics import A_DELTA, A_FSX, A_FSY, A_MSD, A_MSG, IALPHA, ICHI1, ICHI2, IOMEGA, ITHETA, IV
from plant_sim.schema import TR_AUX, TR_DELTA_APPLIED, TR_DX, TR_T, TR_TV, TR_X, TRUTH_CHANNELS
from tools.system import closed_loop as cl


def flight_log(out: Path):
    """A flight's two logs joined per tick (``flight_log_array``) as a pyarrow Table: one
    column per channel of tools.system.closed_loop.LOG_CHANNELS (``t_s``, ``alpha_rad``,
    ``alpha_ref_rad``, ...), each field with its unit in its metadata, as the logs have."""
    import pyarrow as pa

    log = flight_log_array(out)
    return pa.Table.from_arrays(
        [pa.array(log[:, i]) for i in range(cl.N_LOG)], schema=arrow_schema(cl.LOG_CHANNELS)
    )


def flight_log_array(out: Path) -> np.ndarray:
    """A flight's two logs (``DIR/plant.arrows``, ``DIR/fsw.arrows``; link.runtime.logstream) joined
    by tick into the offline log layout (tools.system.closed_loop: rows x LOG_CHANNELS), so
    that `hmw run` and `hmw reproduce` compute their metrics with the same code. Readable
    while the flight runs and after a kill: up to the last complete batch of each log."""
    truth = read_array(log_path(out, "plant"), list(TRUTH_CHANNELS[:TR_DELTA_APPLIED + 1]))
    fsw = read_array(log_path(out, "fsw"), list(FSW_CHANNELS[:F_FAULT + 1]))
    n = min(len(truth), len(fsw))
    truth = truth[:n]
    fsw = fsw[:n]
    fsw = np.array(fsw)
    ran = np.isfinite(fsw[:, 0])  # a missed tick: the FSW's last outputs hold
    last = (
        np.maximum.accumulate(np.where(ran, np.arange(len(fsw)), 0))
        if len(fsw)
        else np.zeros(0, dtype=np.int64)
    )
    fsw = fsw[last]
    keep = np.isfinite(truth[:, TR_DX + IALPHA])        # periods that were flown
    truth, fsw = truth[keep], fsw[keep]
    veh_nom = vehicle_record(load_vehicle())[0]
    x, dx, aux = truth[:, TR_X:TR_X + 8], truth[:, TR_DX:TR_DX + 8], truth[:, TR_AUX:TR_AUX + 13]
    delta = aux[:, A_DELTA]
    f_alpha, f_omega, g1, alpha_ref = _model_columns(
        veh_nom, np.ascontiguousarray(x), np.ascontiguousarray(delta), np.ascontiguousarray(truth[:, TR_T])
    )
    log = np.full((len(truth), cl.N_LOG), np.nan)
    for col, values in (
        (cl.L_T, truth[:, TR_T]),
        (cl.L_ALPHA, x[:, IALPHA]),
        (cl.L_ALPHA_REF, alpha_ref),
        (cl.L_DELTA, delta),
        (cl.L_DELTA_CMD, truth[:, TR_DELTA_APPLIED]),
        (cl.L_OMEGA, x[:, IOMEGA]),
        (cl.L_THETA, x[:, ITHETA]),
        (cl.L_V, x[:, IV]),
        (cl.L_CHI1, x[:, ICHI1]),
        (cl.L_CHI2, x[:, ICHI2]),
        (cl.L_DA, dx[:, IALPHA] - x[:, IOMEGA] - f_alpha),
        (cl.L_DA_HAT, fsw[:, F_DA_HAT]),
        (cl.L_DW, dx[:, IOMEGA] - g1 * delta - f_omega),
        (cl.L_DW_HAT, fsw[:, F_DW_HAT]),
        (cl.L_FSX, aux[:, A_FSX]),
        (cl.L_FSY, aux[:, A_FSY]),
        (cl.L_MSG, aux[:, A_MSG]),
        (cl.L_MSD, aux[:, A_MSD]),
        (cl.L_TV, truth[:, TR_TV]),
        (cl.L_WZC, fsw[:, F_WZC]),
        (cl.L_WZD, fsw[:, F_WZD]),
        (cl.L_FAULT, fsw[:, F_FAULT]),
    ):
        log[:, col] = values
    return log


@njit(cache=True)
def _model_columns(veh, x, delta, t):
    """Per row: the onboard model's f_alpha, f_omega, g1 at the true state (Eq. 28) and the
    reference alpha: compiled, so a long flight's log joins in seconds."""
    n = len(t)
    fa, fw, g1, ref = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        fa[i], fw[i], g1[i] = onboard_terms(veh, x[i, IV], x[i, IALPHA], x[i, ITHETA], x[i, IOMEGA], delta[i],
                                            x[i, ICHI1], x[i, ICHI2])
        ref[i] = alpha_reference(t[i])[0]
    return fa, fw, g1, ref


