"""A two-process flight's logs joined into the flight log layout (tools.system.schema),
written by the offline loop's own row writer (tools.system.closed_loop.log_row).

Its own module so that the launcher (tools.system.flight) starts its processes without loading
the nodes' modules or compiling anything; it imports this after the flight.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flightsw.schema import F_DA_HAT, F_DW_HAT, F_FAULT, F_WZC, F_WZD, FSW_CHANNELS
from link.model.vehicle import load_vehicle, vehicle_record
from link.runtime.jit import njit
from link.runtime.logstream import arrow_schema, log_path, read_array
from plant_sim.dynamics import IALPHA
from plant_sim.schema import TR_AUX, TR_DELTA_APPLIED, TR_DX, TR_T, TR_TV, TR_X, TRUTH_CHANNELS
from tools.system import schema as ls
from tools.system.closed_loop import log_row


def flight_log(out: Path):
    """A flight's two logs joined per tick (``flight_log_array``) as a pyarrow Table: one
    column per channel of tools.system.schema.LOG_CHANNELS (``t_s``, ``alpha_rad``,
    ``alpha_ref_rad``, ...), each field with its unit in its metadata, as the logs have."""
    import pyarrow as pa

    log = flight_log_array(out)
    return pa.Table.from_arrays(
        [pa.array(log[:, i]) for i in range(ls.N_LOG)], schema=arrow_schema(ls.LOG_CHANNELS)
    )


def flight_log_array(out: Path) -> np.ndarray:
    """A flight's two logs (``DIR/plant.arrows``, ``DIR/fsw.arrows``; link.runtime.logstream) joined
    by tick into the flight log layout (tools.system.schema: rows x LOG_CHANNELS), so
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
    log = np.full((len(truth), ls.N_LOG), np.nan)
    c = np.ascontiguousarray
    _join(log, veh_nom, c(truth[:, TR_T]), c(truth[:, TR_X:TR_X + 8]), c(truth[:, TR_DX:TR_DX + 8]),
          c(truth[:, TR_AUX:TR_AUX + 13]), c(truth[:, TR_DELTA_APPLIED]), c(truth[:, TR_TV]),
          c(fsw[:, F_DA_HAT]), c(fsw[:, F_DW_HAT]), c(fsw[:, F_WZC]), c(fsw[:, F_WZD]), c(fsw[:, F_FAULT]))
    return log


@njit(cache=True)
def _join(log, veh_nom, t, x, dx, aux, delta_cmd, tv, da_hat, dw_hat, wzc, wzd, fault):
    """Every row through the offline loop's own writer (closed_loop.log_row): compiled, so a
    long flight's log joins in seconds."""
    for i in range(len(t)):
        log_row(log, i, veh_nom, t[i], x[i], dx[i], aux[i], delta_cmd[i], tv[i], da_hat[i], dw_hat[i],
                wzc[i], wzd[i], fault[i])
