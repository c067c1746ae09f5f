"""The compute limit of each node's tick, for `hmw bench`'s ``*_tick_vs_limit`` rows.

A node's tick cannot cost less than its numeric work compiled in one loop plus the system
calls that move its frames. Both measured here, in the caller's run:
- the FSW: the frames it receives in a tick decoded (link.wire.frame_table, one call),
  the law's step (flightsw.laws.control_step), its elevator command encoded;
- the plant: one control period of RK4 substeps (plant_sim.plant.advance), the sensors
  (plant_sim.sensors.measure), its sensor frames and SIM_TICK encoded, the command decoded;
- a frame's raw cost on a Unix datagram socket: one ``sendto`` per receiver (the other node
  and the bus log) and one ``recv_into``, each timed alone (p50), in this process.
The limit of a tick: its compiled work plus, per frame sent, sendto x receivers, and per
frame received, one recv_into, with the frames per tick a flight actually moved.
"""

from __future__ import annotations

import math
import os
import secrets
import socket
import time

import numpy as np

from flightsw.control import AttitudeController
from flightsw.laws import control_step
from flightsw.params import ParameterSet
from link.model.vehicle import load_vehicle, vehicle_record
from link.runtime.frames import decode_batch, encode_frames, rx_batch, tx_table
from link.runtime.jit import njit
from link.wire import protocol as pr
from link.wire.frame_table import R_LAST, RxBatch
from plant_sim.plant import advance
from plant_sim.sensors import N_MEAS, measure, sensor_record
from plant_sim.setup import initial_state
from tools.system.offline import RunSpec, plant_config

SENSOR_FRAMES = ("PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS", "SIM_TICK")
DATAGRAM_BYTES = 40  # an hmw_ipc frame of 8 data bytes: 32 bytes of header


@njit(cache=True)
def _fsw_work(p, veh, s, i, o, ctx, m, tx, n):
    (tmeta, tispec, tfspec, tvalues, counters, datas) = tx
    b = ctx[0]
    for _ in range(n):
        b["state"][:, R_LAST] = -1  # each pass a first copy: the full path
        b["n"] = m
        decode_batch(ctx)
        control_step(p[0], veh[0], s[0], i[0], o[0])
        tvalues[0, 0] = o[0]["delta_cmd"] * 57.29577951308232
        encode_frames(tmeta, tispec, tfspec, 1, tvalues, counters, datas)


@njit(cache=True)
def _plant_work(x, dt, steps, veh, cfg, work, aux, dx, aux0, dx0, tv, sens, meas, meas_raw, tx, ctx, m, n):
    (tmeta, tispec, tfspec, tvalues, counters, datas) = tx
    b = ctx[0]
    x0 = x.copy()
    for k in range(n):
        if k % 200 == 0:
            x[:] = x0  # stay in the flight envelope
        advance(x, 0.0, dt, steps, x[4], 0.0, 0.0, veh, cfg, work, aux, dx, aux0, dx0, tv)
        measure(x, sens, meas, meas_raw, k)
        tvalues[0, 0], tvalues[1, 0], tvalues[2, 0], tvalues[3, 0] = meas[0], meas[2], meas[4], k % 4096
        encode_frames(tmeta, tispec, tfspec, 15, tvalues, counters, datas)
        b["state"][:, R_LAST] = -1
        b["n"] = m
        decode_batch(ctx)


def _tx_args(t):
    return (t.meta, t.ispec, t.fspec, t.values, t.counters, t.datas)


def _filled(names, values) -> RxBatch:
    """A batch holding one valid copy of each frame (values: one list per frame)."""
    tx, rx = tx_table(names), rx_batch(names, capacity=len(names))
    for i, v in enumerate(values):
        tx.values[i, : len(v)] = v
    tx.encode(tx.all)
    for msg in tx.msgs:
        rx.take(msg)
    return rx


def _best_us(fn, n: int, repeats: int = 5) -> float:
    fn(10)
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(n)
        best = min(best, time.perf_counter() - t0)
    return best / n * 1e6


def fsw_compute_us(n: int) -> float:
    """The FSW's tick of numeric work in a compiled loop, us per tick."""
    veh = load_vehicle()
    ctl = AttitudeController(veh, ParameterSet.for_variant("fixed-time"))
    inp = ctl.inputs[0]
    inp["alpha"], inp["omega"], inp["theta"], inp["v"], inp["delta"], inp["dt"] = (
        0.09,
        0.01,
        0.09,
        2400.0,
        0.1,
        1e-3,
    )
    inp["alpha_c"] = 0.087
    rx = _filled(SENSOR_FRAMES, [[5.0, 2400.0, 1e5], [0.5, 5.0, 17], [1.0, 0.1, 0.1, 0], [17]])
    tx = tx_table(["FSW_ELEVATOR_CMD"])
    args = (ctl._p, ctl._veh, ctl.state, ctl.inputs, ctl.outputs, rx.ctx, rx.n, _tx_args(tx))
    return _best_us(lambda k: _fsw_work(*args, k), n)


def plant_compute_us(n: int, rate_hz: float = 1000.0) -> float:
    """The plant's tick of numeric work (one control period) in a compiled loop, us per tick."""
    veh = load_vehicle()
    spec = RunSpec(scenario=2, case="bench", controller="fixed-time", uncertainty=0.2, realistic=True)
    x = initial_state(veh, vehicle_record(veh), 5.0)
    from plant_sim.dynamics import N_AUX, N_STATE, WORK_COLS, WORK_ROWS

    work, aux, dx = np.zeros((WORK_ROWS, WORK_COLS)), np.zeros(N_AUX), np.zeros(N_STATE)
    aux0, dx0, tv = np.zeros(N_AUX), np.zeros(N_STATE), np.zeros(1)
    sens = sensor_record(True, control_rate_hz=rate_hz)
    meas, meas_raw = np.zeros(N_MEAS), np.zeros(N_MEAS)
    tx = tx_table(SENSOR_FRAMES)
    rx = _filled(["FSW_ELEVATOR_CMD"], [[1.0, 17]])
    vr, cfg = vehicle_record(veh, 1.2), plant_config(veh, spec)
    args = (
        x,
        pr.PLANT_STEP_S,
        pr.period_steps(rate_hz),
        vr[0],
        cfg[0],
        work,
        aux,
        dx,
        aux0,
        dx0,
        tv,
        sens[0],
        meas,
        meas_raw,
        _tx_args(tx),
        rx.ctx,
        rx.n,
    )
    return _best_us(lambda k: _plant_work(*args, k), n)


def datagram_costs_us(n: int) -> dict:
    """p50 of one sendto and of one recv_into of an hmw_ipc-sized datagram, us."""
    tag = secrets.token_hex(4)
    a, b = (socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) for _ in range(2))
    addr_b = f"\0hmw-bench-{os.getpid()}-{tag}-b".encode()
    try:
        b.bind(addr_b)
        payload, buf = bytes(DATAGRAM_BYTES), bytearray(DATAGRAM_BYTES + 1)
        send, recv = np.empty(n), np.empty(n)
        clock = time.perf_counter_ns
        for k in range(n):
            t0 = clock()
            a.sendto(payload, socket.MSG_DONTWAIT, addr_b)
            t1 = clock()
            b.recv_into(buf, 0, socket.MSG_DONTWAIT)
            send[k], recv[k] = t1 - t0, clock() - t1
    finally:
        a.close()
        b.close()
    return {"sendto": float(np.median(send)) * 1e-3, "recv_into": float(np.median(recv)) * 1e-3}


def tick_limit_us(
    compute_us: float, costs: dict, tx_per_tick: float, rx_per_tick: float, receivers: int
) -> float:
    return compute_us + tx_per_tick * receivers * costs["sendto"] + rx_per_tick * costs["recv_into"]
