"""`hmw bench`: the project's figures against references measured in the same run.

Each row: the project's figure, the reference's figure, and their ratio (project /
reference). The JSON has one entry per row: {"name", "unit", "project", "reference_name",
"reference", "ratio"}. `--quick` shortens every flight (for a smoke run, not for the docs).
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from flightsw.control import AttitudeController
from flightsw.laws import control_step
from flightsw.params import ParameterSet
from link.model.vehicle import load_vehicle, vehicle_record
from link.runtime.jit import njit
from plant_sim.dynamics import IDELTA, N_AUX, N_STATE, WORK_COLS, WORK_ROWS, rk4_step
from plant_sim.plant import Plant
from plant_sim.sensors import sensor_record
from plant_sim.setup import initial_state
from tools.studies.bench_rows import machine
from tools.studies.bench_rows import per_call as _per_call
from tools.studies.bench_rows import row as _row
from tools.studies.cyclictest import vs_cyclictest
from tools.system.offline import RunSpec, plant_config, run, warm_up


@njit(cache=True)
def _law_loop(p, veh, s, i, o, n):
    for _ in range(n):
        control_step(p[0], veh[0], s[0], i[0], o[0])


@njit(cache=True)
def _plant_loop(x, t, dt, veh, cfg, work, aux, dx, n):
    for k in range(n):
        rk4_step(x, t + k * dt, dt, x[IDELTA], 0.0, 0.0, veh, cfg, work, aux, dx)


# --- 1, 2: one step against the compute limit ---------------------------------------------
def bench_steps(n: int) -> list[dict]:
    veh = load_vehicle()
    ctrl = AttitudeController(veh, ParameterSet.for_variant("fixed-time"))
    i = ctrl.inputs[0]
    i["alpha"], i["omega"], i["theta"], i["v"], i["delta"], i["dt"] = 0.09, 0.01, 0.09, 2400.0, 0.1, 1e-3
    i["alpha_c"] = 0.087
    for _ in range(1000):
        ctrl.step()
    calls = _per_call(ctrl.step, n)
    args = (ctrl._p, ctrl._veh, ctrl.state, ctrl.inputs, ctrl.outputs)
    _law_loop(*args, 10)
    limit = min(_timed(lambda: _law_loop(*args, n)) for _ in range(5)) / n * 1e6
    rows = [
        _row(
            "control_step",
            "us",
            float(np.median(calls)),
            "compute limit (same law in a compiled loop)",
            limit,
            f"p99 {np.percentile(calls, 99):.2f} us",
        ),
        _row("control_step_p99", "us", float(np.percentile(calls, 99)), "compute limit", limit),
    ]
    spec = RunSpec(scenario=2, case="bench", controller="fixed-time", uncertainty=0.2)
    plant = Plant(
        veh, 0.2, plant_config(veh, spec), sensor_record(False), initial_state(veh, vehicle_record(veh), 5.0)
    )
    for _ in range(1000):
        plant.step(1e-4)
    calls = _per_call(lambda: plant.step(1e-4), n)
    x = initial_state(veh, vehicle_record(veh), 5.0)
    work, aux, dx = np.zeros((WORK_ROWS, WORK_COLS)), np.zeros(N_AUX), np.zeros(N_STATE)
    vr, cfg = vehicle_record(veh, 1.2), plant_config(veh, spec)
    _plant_loop(x, 0.0, 1e-4, vr[0], cfg[0], work, aux, dx, 10)
    limit = (
        min(_timed(lambda: _plant_loop(x, 0.0, 1e-4, vr[0], cfg[0], work, aux, dx, n)) for _ in range(5))
        / n
        * 1e6
    )
    rows += [
        _row(
            "plant_step",
            "us",
            float(np.median(calls)),
            "compute limit (RK4 step in a compiled loop)",
            limit,
            f"p99 {np.percentile(calls, 99):.2f} us",
        ),
        _row("plant_step_p99", "us", float(np.percentile(calls, 99)), "compute limit", limit),
    ]
    return rows


def _engaged_controller(params: dict) -> AttitudeController:
    """A flight-law controller with the planner held engaged on a 15 deg error (engaged at
    start, the gate open; it never hands over), warmed up over 100 steps."""
    ctrl = AttitudeController(
        load_vehicle(),
        ParameterSet.for_variant(
            "fixed-time", {"FLT_MPC": 1, "FLT_MPC_GATE": 0.0, "FLT_MPC_EOFF": 1e-4, **params}
        ),
    )
    i = ctrl.inputs[0]
    i["alpha"], i["omega"], i["theta"], i["v"], i["delta"], i["dt"] = -0.17, 0.0, -0.17, 2400.0, 0.1, 1e-3
    i["alpha_c"] = 0.087
    for _ in range(100):
        ctrl.step()
    return ctrl


def bench_planner(n: int, params: dict | None = None) -> list[dict]:
    """F10's cost, held engaged (``params`` on top of the default law, e.g. FLT_MPC_SPRD and
    a long FLT_MPC_NARW: its three models): a whole solution in one step (FLT_MPC_LAT = 0),
    its share of the planner's period (its rate group); and, as flown (the default
    FLT_MPC_LAT), every step while engaged, each carrying one slice of a solution, against
    the control period."""
    params = params or {}
    whole = _engaged_controller({**params, "FLT_MPC_LAT": 0.0})
    solves_before = int(whole.state[0]["mpc_solves"])
    calls = np.asarray(_per_call(whole.step, max(n // 10, 200)))
    solved = int(whole.state[0]["mpc_solves"]) - solves_before
    solving = calls[np.argsort(calls)[-solved:]] if solved else calls[:0]  # the slowest steps: the solves
    period_us = 1e6 * float(whole.params["FLT_MPC_DT"])
    iters = int(whole.params["FLT_MPC_ITER"])
    flown = _engaged_controller(params)
    lat_ms = 1e3 * float(flown.params["FLT_MPC_LAT"])
    sliced, kind = _slices(flown, max(n // 10, 200))
    return [
        _row(
            "planner_solve_p50",
            "us",
            float(np.median(solving)),
            "control period",
            1000.0,
            f"{solved} solves of {iters} ADMM iterations in one step; share of the planner's "
            f"{period_us:.0f} us period: {np.median(solving) / period_us:.1%}",
        ),
        _row("planner_solve_max", "us", float(solving.max()), "control period", 1000.0),
        _row("planner_slice_p50", "us", float(np.median(sliced[kind == 2])), "control period", 1000.0,
             f"a 1 kHz step that runs one slice of ADMM iterations, a solution spread over "
             f"FLT_MPC_LAT = {lat_ms:g} ms; the step that builds the QP: "
             f"{np.median(sliced[kind == 1]):.0f} us p50, a step between solutions "
             f"{np.median(sliced[kind == 0]):.0f} us"),
        _row("planner_tick_p99", "us", float(np.percentile(sliced, 99)), "control period", 1000.0,
             "every 1 kHz step while engaged"),
        _row("planner_tick_max", "us", float(sliced.max()), "control period", 1000.0),
    ]


def _slices(ctrl: AttitudeController, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Microseconds of each of ``n`` steps, and what each carried of the planner: 0 nothing,
    1 a solve's setup (a new snapshot), 2 a slice of its iterations."""
    ts, kind = np.empty(n), np.zeros(n, dtype=np.int8)
    st, clock = ctrl.state[0], time.perf_counter_ns
    for k in range(n):
        solves, it = int(st["mpc_solves"]), int(st["mpc_it"])
        t0 = clock()
        ctrl.step()
        ts[k] = clock() - t0
        kind[k] = 1 if int(st["mpc_solves"]) != solves else (2 if int(st["mpc_it"]) != it else 0)
    return ts / 1e3, kind


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


# --- 4: codecs against cantools ------------------------------------------------------------
TICK_FRAMES = (
    ("PLANT_AIR_DATA", [5.0, 2400.0, 100000.0]),
    ("PLANT_INERTIAL", [1.5, 5.0, 17]),
    ("PLANT_ACTUATORS", [1.2, 0.4, 0.4, 0]),
    ("SIM_TICK", [17]),
)  # a lockstep tick's sensor frames


def _per_frame(n: int) -> tuple[float, float, float, float]:
    """Seconds per frame, summed over TICK_FRAMES: link.wire.codec's encode and decode, and
    cantools' encode_message and decode_message, one Python call per frame."""
    from link.wire.can_db import database
    from link.wire.codec import codec

    db = database()
    enc_p = enc_c = dec_p = dec_c = 0.0
    for name, values in TICK_FRAMES:
        c = codec(name)
        m = db.get_message_by_name(name)
        msg = c.new_message()
        out = [0.0] * len(c.signals)
        c.encode(values, 3, msg.data)
        d = {k: v for k, v in zip(c.signals, values)} | {"counter": 3, "checksum": msg.data[-1]}
        data = bytes(msg.data)
        enc_p += (
            min(
                _timed(lambda c=c, v=values, msg=msg: [c.encode(v, 3, msg.data) for _ in range(n)])
                for _ in range(3)
            )
            / n
        )
        enc_c += min(_timed(lambda m=m, d=d: [m.encode(d) for _ in range(n)]) for _ in range(3)) / n
        dec_p += (
            min(
                _timed(lambda c=c, msg=msg, out=out: [c.decode(msg.data, out) for _ in range(n)])
                for _ in range(3)
            )
            / n
        )
        dec_c += min(_timed(lambda m=m, data=data: [m.decode(data) for _ in range(n)]) for _ in range(3)) / n
    return enc_p, enc_c, dec_p, dec_c


def bench_codecs(n: int) -> list[dict]:
    """A tick's frames (the plant's sensor frames and SIM_TICK, which the FSW decodes):
    encoded in one compiled call of the frame table (link.wire.frame_table, compiled by
    link.runtime.frames), and decoded in one, against cantools frame by frame; the per-frame
    codecs of link.wire.codec in the notes and in rows of their own (``*_frame_vs_cantools``).
    us per frame."""
    from link.runtime.frames import rx_batch, tx_table

    names = [name for name, _ in TICK_FRAMES]
    tx, rx = tx_table(names), rx_batch(names, capacity=len(names))
    for i, (_, values) in enumerate(TICK_FRAMES):
        tx.values[i, : len(values)] = values
    enc_p, enc_c, dec_p, dec_c = _per_frame(n)
    k = 1e6 / len(TICK_FRAMES)
    tx.encode(tx.all)
    enc_t = min(_timed(lambda: [tx.encode(tx.all) for _ in range(n)]) for _ in range(3)) / n * k
    msgs = tx.msgs

    def tick():  # each tick new counters: every frame decoded and stored
        tx.encode(tx.all)
        for msg in msgs:
            rx.take(msg)
        rx.decode()

    pair_t = min(_timed(lambda: [tick() for _ in range(n)]) for _ in range(3)) / n * k
    dec_t = max(pair_t - enc_t, 1e-3)
    what = f"{len(TICK_FRAMES)} frames: " + ", ".join(names)
    return [
        _row(
            "encode_vs_cantools",
            "us/frame",
            enc_t,
            "cantools encode_message, frame by frame",
            enc_c * k,
            f"a tick's {what}, one compiled call (link.wire.frame_table), counter and checksum included; "
            f"{enc_c * k / enc_t:.1f}x faster; per-frame codec {enc_p * k:.2f} us",
        ),
        _row(
            "decode_vs_cantools",
            "us/frame",
            dec_t,
            "cantools decode_message, frame by frame",
            dec_c * k,
            f"a tick's {what}: each can.Message's bytes taken into the batch (RxBatch.take), "
            f"then one compiled call (length, checksum, range, counter monitor, newest values); "
            f"{dec_c * k / dec_t:.1f}x faster; measured as encode + decode of a tick less the encode; "
            f"per-frame codec {dec_p * k:.2f} us",
        ),
        _row(
            "encode_frame_vs_cantools",
            "us/frame",
            enc_p * k,
            "cantools encode_message",
            enc_c * k,
            "link.wire.codec, one Python call per frame",
        ),
        _row(
            "decode_frame_vs_cantools",
            "us/frame",
            dec_p * k,
            "cantools decode_message",
            dec_c * k,
            "link.wire.codec, one Python call per frame; checks length, checksum and range",
        ),
    ]


def bench_tick_limits(flight: Path, n: int) -> list[dict]:
    """Each node's tick compute in a realtime flight against its limit (tools.studies.tick_limit):
    the same tick's numeric work compiled in a loop plus the raw datagram cost of the
    frames it moved per tick (from the flight's counts), measured now."""
    from tools.studies.tick_floor import api_costs_us, tick_floor_us
    from tools.studies.tick_limit import datagram_costs_us, fsw_compute_us, plant_compute_us, tick_limit_us

    costs, api = datagram_costs_us(n), api_costs_us(n)
    rows = []
    for node, compute in (("fsw", fsw_compute_us(n)), ("plant", plant_compute_us(max(n // 10, 500)))):
        s = json.loads((flight / f"{node}.json").read_text())
        ticks = max(1, s["ticks"])
        frames = s["frames"]
        tx, rx = frames["tx"] / ticks, frames["rx"] / ticks
        receivers = 1 + int((s.get("bus") or {}).get("bus", {}).get("taps", 0))
        limit = tick_limit_us(compute, costs, tx, rx, receivers)
        c = s["tick_compute_us"]
        note = (
            f"realtime {ticks} ticks; limit = compiled work {compute:.2f} us + {tx:.2f} frames sent "
            f"x {receivers} receivers x sendto {costs['sendto']:.2f} us + {rx:.2f} received "
            f"x recv_into {costs['recv_into']:.2f} us"
        )
        rows.append(
            _row(
                f"{node}_tick_vs_limit",
                "us",
                c["p50"],
                "tick limit (compiled work + raw datagrams)",
                limit,
                f"p50; target ratio <= 3; {note}",
            )
        )
        rows.append(
            _row(
                f"{node}_tick_p99_vs_limit",
                "us",
                c["p99"],
                "tick limit (compiled work + raw datagrams)",
                limit,
                "p99; target ratio <= 5",
            )
        )
        rows.append(_floor_row(node, tick_floor_us(api, costs["sendto"], tx, rx, receivers), limit, api))
    return rows


def _floor_row(node: str, floor: float, limit: float, api: dict) -> dict:
    """A tick's floor with python-can as the bus API (tools.studies.tick_floor) against its
    limit: above 3, the p50 target is out of reach while the bus API is python-can's."""
    return _row(
        f"{node}_tick_floor_vs_limit",
        "us",
        floor,
        "tick limit (compiled work + raw datagrams)",
        limit,
        f"floor = the tick's frames through a do-nothing can.BusABC: send {api['send']:.2f} us, "
        f"recv {min(api['recv'], api['recv_reused']):.2f} us (reused message; new {api['recv']:.2f}), "
        f"one empty recv {api['empty']:.2f} us, dispatch {api['dispatch']:.2f} us; "
        "ratio > 3: fsw/plant_tick_vs_limit <= 3 out of reach through python-can",
    )


# --- 5-8: flights --------------------------------------------------------------------------
def _fly(out: Path, **kw) -> dict:
    """A flight as `hmw run` flies it: the flight law on the vehicle file's servo."""
    from tools.system.flight import Flight, FlightSpec

    return Flight(FlightSpec(out=out, quiet=True, **kw)).fly()


def bench_flights(quick: bool, work: Path) -> list[dict]:
    from tools.studies.rt_probe import probe_rtt

    rows = []
    rtt = probe_rtt([None, None, None], 500 if quick else 2000)
    rows.append(
        _row("hub_rtt_p50", "us", rtt["p50"], "control period", 1000.0, "one frame each way, two processes")
    )
    rows.append(_row("hub_rtt_p99", "us", rtt["p99"], "control period", 1000.0))
    rows += bench_bus(500 if quick else 2000)
    rows += _bench_lockstep(quick, work)
    rows += _bench_realtime(quick, work)
    rows += vs_cyclictest(6.0 if quick else 60.0, 2 if quick else 3, work)
    rows += _bench_telemetry_cost(quick, work)
    rows += _bench_lockstep_scaling(quick, work)
    return rows


def _bench_lockstep(quick: bool, work: Path) -> list[dict]:
    """Lockstep's real-time factor at each control rate, its limit, the outputs' sizes."""
    rows = []
    d_ls = 2.0 if quick else 10.0
    for rate in (100, 250, 500, 1000, 2000):
        s = _fly(work / f"lockstep-{rate}", rate_hz=float(rate), duration_s=d_ls)
        rows.append(
            _row(
                f"lockstep_rtf_{rate}hz" if rate != 1000 else "lockstep_rtf_1khz",
                "sim s / wall s",
                s["real_time_factor"],
                "real time",
                1.0,
                f"{d_ls:g} s flight, completed={s['completed']}",
            )
        )
    ls = json.loads((work / "lockstep-1000" / "summary.json").read_text())
    rows.append(bench_lockstep_limit(ls, 500 if quick else 2000, d_ls))
    rows.append(bench_lockstep_ceiling(ls, rows[-1], 5000 if quick else 20000))
    rows += _sizes(work / "lockstep-1000")
    return rows


def _bench_realtime(quick: bool, work: Path) -> list[dict]:
    """Realtime lateness and misses with and without SCHED_FIFO; the tick against its limit."""
    rows = []
    d_rt = 5.0 if quick else 60.0
    for fifo in (True, False):
        s = _fly(work / f"realtime-{'fifo' if fifo else 'other'}", mode="realtime", duration_s=d_rt, rt=fifo)
        lat = s["wake_lateness_us"]
        tag = "fifo" if fifo else "other"
        rows.append(
            _row(
                f"realtime_lateness_p999_{tag}",
                "us",
                lat["p999"],
                "control period",
                1000.0,
                f"{d_rt:g} s; p50 {lat['p50']}, p99 {lat['p99']}, max {lat['max']}; "
                f"misses {s['deadline_misses']}; s2a p99 {s['sensor_to_actuator_us']['p99']} us; "
                f"compute p99 {s['tick_compute_us']['p99']} us",
            )
        )
        rows.append(
            _row(
                f"realtime_misses_{tag}",
                "ticks",
                float(s["deadline_misses"]),
                "ticks flown",
                float(s["ticks"]),
            )
        )
        if fifo:
            rows += bench_tick_limits(work / "realtime-fifo", 5000 if quick else 20000)
    return rows


def _bench_telemetry_cost(quick: bool, work: Path) -> list[dict]:
    rows = []
    d_tm = 5.0 if quick else 20.0
    on = _fly(work / "telemetry-on", mode="realtime", duration_s=d_tm)
    off = _fly(work / "telemetry-off", mode="realtime", duration_s=d_tm, fsw={"mavlink": "off"}, rerun="off")
    rows.append(
        _row(
            "telemetry_cost_p99",
            "us",
            on["tick_compute_us"]["p99"],
            "tick compute p99 without telemetry and recording",
            off["tick_compute_us"]["p99"],
            f"realtime {d_tm:g} s each",
        )
    )
    return rows


def _bench_lockstep_scaling(quick: bool, work: Path) -> list[dict]:
    """Wall seconds per simulated second, from flights of three lengths."""
    rows = []
    durations = (1.0, 2.0, 4.0) if quick else (2.5, 5.0, 10.0)
    walls = []
    for d in durations:
        s = _fly(work / f"scale-{d:g}", duration_s=d)
        walls.append(d / s["real_time_factor"] if s["real_time_factor"] else math.nan)
    slope, icpt = np.polyfit(durations, walls, 1)
    rows.append(
        _row(
            "lockstep_wall_per_sim_s",
            "wall s / sim s",
            float(slope),
            "real time",
            1.0,
            f"durations {durations}: loop wall {[round(w, 2) for w in walls]} s, intercept {icpt:.3f} s",
        )
    )
    return rows


def bench_bus(n: int) -> list[dict]:
    """The bus's one-frame round trip (hmw_ipc, ping and pong on the nodes' CPUs) over a
    plain Unix-socket round trip, in the same run (tools.studies.bus_study); the python-can-remote
    hub and the unpinned figures in the notes."""
    from tools.studies.bus_study import study

    res = study(n, candidates=("raw", "remote", "ipc"), placements=("pinned", "unpinned"), progress=False)
    by = {(r["candidate"], r["placement"]): r for r in res["rows"]}
    ipc, raw, hub = by[("ipc", "pinned")], by[("raw", "pinned")], by[("remote", "pinned")]
    un_ipc, un_raw = by[("ipc", "unpinned")], by[("raw", "unpinned")]

    def note(q):
        return (
            f"hmw_ipc vs AF_UNIX datagrams, ping/pong on CPUs {res['cpus']['pinned']}; "
            f"remote hub {hub[q]:.1f} us; unpinned: hmw_ipc {un_ipc[q]:.1f} us, raw {un_raw[q]:.1f} us; "
            f"cpuidle {res['idle']}"
        )

    return [
        _row(
            "bus_rtt_p50_vs_raw_socket",
            "us",
            ipc["p50"],
            "raw Unix-socket round trip p50",
            raw["p50"],
            note("p50"),
        ),
        _row(
            "bus_rtt_p99_vs_raw_socket",
            "us",
            ipc["p99"],
            "raw Unix-socket round trip p99",
            raw["p99"],
            note("p99"),
        ),
    ]


def bench_lockstep_limit(flight: dict, n: int, duration_s: float) -> dict:
    """Lockstep's real-time factor over the limit its parts imply, measured now: a tick
    cannot take less than one raw Unix-socket round trip between two processes on the CPU
    lockstep flies on (the plant's sensors out, the command back) plus the compute of a
    tick as the offline closed loop does it (the same compiled plant and law, in one loop)."""
    from tools.studies.bus_study import study

    res = study(n, candidates=("raw", "ipc"), placements=("one-cpu",), progress=False)
    raw = next(r for r in res["rows"] if r["candidate"] == "raw")
    ipc = next(r for r in res["rows"] if r["candidate"] == "ipc")
    spec = RunSpec(
        scenario=2,
        case="bench",
        controller="fixed-time",
        uncertainty=0.2,
        realistic=True,
        duration_s=duration_s,
    )
    run(spec)  # compiled and warm
    ticks = duration_s * spec.control_rate_hz
    compute_us = min(run(spec).wall_s for _ in range(3)) / ticks * 1e6
    period_us = 1e6 / spec.control_rate_hz
    limit = period_us / (raw["p50"] + compute_us)
    row = _row(
        "lockstep_rtf_vs_limit",
        "sim s / wall s",
        flight["real_time_factor"],
        "limit RTF (raw round trip + offline tick compute)",
        limit,
        f"1 kHz, {duration_s:g} s flight; raw round trip p50 {raw['p50']:.1f} us on CPU "
        f"{res['cpus']['one-cpu']['ping']} "
        f"(hmw_ipc {ipc['p50']:.1f} us), offline compute {compute_us:.1f} us per tick; target ratio >= 1/3",
    )
    row["parts_us"] = {"raw_round_trip": raw["p50"], "offline_compute": compute_us}
    return row


def bench_lockstep_ceiling(flight: dict, limit_row: dict, n: int) -> dict:
    """Lockstep's real-time factor ceiling through python-can (tools.studies.tick_floor)
    against the limit: a lockstep tick cannot take less than the limit's round trip and
    compute plus both nodes' frames through a do-nothing can.BusABC (the frames per tick
    the flight moved, both nodes; the round trip's own two sends and receives not counted
    twice), one empty recv and one dispatch per node. Below 0.15 the
    ``lockstep_rtf_vs_limit`` target is out of reach while the bus API is python-can's."""
    from tools.studies.tick_floor import api_costs_us
    from tools.studies.tick_limit import datagram_costs_us

    api, raw = api_costs_us(n), datagram_costs_us(n)
    ticks = max(1, flight.get("ticks") or 1)
    tx, rx = flight["frames"]["tx"] / ticks, flight["frames"]["rx"] / ticks
    recv = min(api["recv"], api["recv_reused"])
    api_us = tx * api["send"] + rx * recv + 2 * (api["empty"] + api["dispatch"])
    api_us -= 2 * (raw["sendto"] + raw["recv_into"])
    parts = limit_row["parts_us"]
    tick_us = parts["raw_round_trip"] + parts["offline_compute"] + max(0.0, api_us)
    return _row(
        "lockstep_rtf_ceiling_vs_limit",
        "sim s / wall s",
        1e6 / 1000.0 / tick_us,
        limit_row["reference_name"],
        limit_row["reference"],
        f"ceiling = period / (round trip {parts['raw_round_trip']:.1f} + offline compute "
        f"{parts['offline_compute']:.1f} + python-can calls {api_us:.1f} us: {tx:.2f} sends, {rx:.2f} recvs "
        "a tick, both nodes); ratio < 0.15: lockstep_rtf_vs_limit >= 0.15 out of reach through python-can",
    )


def _sizes(flight: Path) -> list[dict]:
    """Recording and log size per simulated minute of a lockstep flight at 1 kHz. The
    reference of each log: its raw size (rows x channels x 8 bytes)."""
    from link.runtime.logstream import log_path, read_table

    s = json.loads((flight / "summary.json").read_text())
    minutes = s["flown_s"] / 60.0
    mb = lambda p: p.stat().st_size / 1e6 / minutes  # noqa: E731
    rows = []
    logs = 0.0
    for node in ("fsw", "plant"):
        t = read_table(log_path(flight, node))
        raw = t.num_rows * t.num_columns * 8 / 1e6 / minutes
        logs += mb(log_path(flight, node))
        rows.append(
            _row(
                f"log_{node}_mb_per_sim_min",
                "MB / sim min",
                mb(log_path(flight, node)),
                "raw float64 rows",
                raw,
                f"{t.num_columns} channels at 1 kHz, Arrow IPC stream",
            )
        )
    rows.append(
        _row(
            "recording_mb_per_sim_min",
            "MB / sim min",
            mb(flight / "flight.rrd"),
            "both logs",
            logs,
            "flight.rrd: alpha, error, elevator at 1 kHz, the rest at 100 Hz (tools.system.recorder)",
        )
    )
    return rows


def bench_offline_scaling() -> list[dict]:
    durations = (10.0, 20.0, 40.0)
    walls = [
        min(
            run(
                RunSpec(
                    scenario=1,
                    case="symmetric",
                    controller="fixed-time",
                    uncertainty=0.0,
                    disturbance=False,
                    duration_s=d,
                )
            ).wall_s
            for _ in range(2)
        )
        for d in durations
    ]
    slope, icpt = np.polyfit(durations, walls, 1)
    return [
        _row(
            "offline_wall_per_sim_s",
            "wall s / sim s",
            float(slope),
            "real time",
            1.0,
            f"Scenario 1 ideal, 1e-4 s steps; durations {durations}: {[round(w, 3) for w in walls]} s, "
            f"intercept {icpt * 1e3:.1f} ms",
        )
    ]


def run_bench(quick: bool, json_path: Path | None, progress: bool = True) -> dict:
    from tools.progress import progress_bar

    warm_up()
    n = 5000 if quick else 20000
    stages = [
        ("steps", lambda: bench_steps(n)),
        ("planner", lambda: bench_planner(n)),
        ("codecs", lambda: bench_codecs(n)),
        ("offline", bench_offline_scaling),
        ("comparison", lambda: bench_reference_solvers(quick)),
    ]
    work = Path(tempfile.mkdtemp(prefix="hmw-bench-"))
    stages.append(("flights", lambda: bench_flights(quick, work)))
    rows: list[dict] = []
    t0 = time.time()
    for _name, fn in progress_bar(stages, desc="hmw bench", unit="stage", quiet=not progress):
        rows += fn()
    result = {
        "machine": machine(),
        "command": "hmw bench" + (" --quick" if quick else ""),
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "wall_s": round(time.time() - t0, 1),
        "rows": rows,
    }
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(result, indent=1))
    return result


def bench_reference_solvers(quick: bool) -> list[dict]:
    """Row 3: Scenario 1 offline against python-control and scipy's solve_ivp."""
    from tools.studies.reference_loop import compare

    return compare(quick)


def print_table(result: dict) -> None:
    fmt = lambda v: "-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))  # noqa: E731
    print(f"\n{result['command']}  ({result['machine']}, {result['date']}, {result['wall_s']} s)")
    print(f"{'row':<32} {'unit':<15} {'project':>10} {'reference':>10} {'ratio':>8}  reference is")
    for r in result["rows"]:
        print(
            f"{r['name']:<32} {r['unit']:<15} {fmt(r['project']):>10} {fmt(r['reference']):>10} "
            f"{fmt(r['ratio']):>8}  {r['reference_name']}"
        )


def main(quick: bool, json_path: Path | None) -> int:
    result = run_bench(quick, json_path)
    print_table(result)
    if json_path is not None:
        print(f"-> {json_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main("--quick" in sys.argv, None))
