"""Where an FSW tick's time goes: the FSW node in this process, fed its frames over hmw_ipc
by a stand-in plant in the same process (no other process to wake, no scheduler between
them), lockstep, ticked by hand; each part of the tick timed alone.

``python -m tools.studies.tick_profile [TICKS]`` prints: the whole tick (the lockstep wait that takes
the tick's frames, the rate groups, the executive's accounting with the log row), each rate
group's p50, and the per-frame costs behind them (a receive through the node's bus, the
node's handling of the frame, a send, the law's step, the log row's completion).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from flightsw.app import FswNode
from flightsw.settings import FswSettings
from link.wire import protocol as pr
from link.wire.frames import TxFrame
from link.wire.ipc_bus import IpcBus


def _p50_us(ns) -> float:
    return float(np.median(ns)) * 1e-3


def profile(n: int = 20000) -> dict:
    channel = tempfile.mkdtemp(prefix="hmw-profile-")
    fsw_bus, plant_bus = IpcBus(channel), IpcBus(channel)
    node = FswNode(
        FswSettings(
            out=Path(tempfile.mkdtemp(prefix="hmw-profile-out-")),
            mode="lockstep",
            duration_s=2 * n / 1000.0 + 1,
            mavlink="off",
        ),
        bus=fsw_bus,
    )
    try:
        node.warm_up()
        for b in (fsw_bus, plant_bus):
            b._scan(time.monotonic(), force=True)
        frames = [
            TxFrame(name) for name in ("PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS", "SIM_TICK")
        ]
        air, imu, act, tick = frames
        node.mode = pr.NODE_RUN
        ex, clock = node.exec, time.perf_counter_ns

        def plant(k):  # the plant's frames of tick k (actuators at 500 Hz)
            air.values[:] = [5.0 + 1e-3 * (k % 7), 2400.0, 1e5]
            imu.values[:] = [0.1, 5.0, pr.wire_tick(k)]
            act.values[:] = [1.0, 0.1, 0.1, 0]
            tick.values[:] = [pr.wire_tick(k)]
            for f in frames:
                if f is not act or k % 2 == 0:
                    f.send(plant_bus)
            while plant_bus.recv(0.0) is not None:  # the FSW's frames to the stand-in: dropped
                pass

        parts = np.zeros((n, 4))
        groups = {g.name: [] for g in ex.groups}
        for k in range(n):
            plant(k)
            t0 = clock()
            node.next_lockstep_tick()
            t1 = clock()
            ex.tick, ex.io_wait_ns = k, 0
            ex._run_groups(k)
            t2 = clock()
            ex._account(0, 0)
            parts[k] = (t1 - t0, t2 - t1, clock() - t2, clock() - t0)
            for g in ex.groups:
                if g.last_tick == k:
                    groups[g.name].append(g.last_ns)
        w = parts[n // 10 :]
        out = {
            "tick_p50_us": _p50_us(w[:, 3]),
            "tick_p99_us": float(np.percentile(w[:, 3], 99)) * 1e-3,
            "wait_and_frames_us": _p50_us(w[:, 0]),
            "groups_us": _p50_us(w[:, 1]),
            "accounting_us": _p50_us(w[:, 2]),
            "group_p50_us": {g: _p50_us(v[len(v) // 10 :]) for g, v in groups.items() if v},
        }
        out.update(_parts(node, air, plant_bus, clock))
        return out
    finally:
        node.release()
        fsw_bus.shutdown()
        plant_bus.shutdown()

def _parts(node, air, plant_bus, clock, m: int = 5000) -> dict:
    """The tick's parts one by one, each timed alone ``m`` times: a send, a receive, the
    frame's handling, the law's step, the log row."""
    send = np.empty(m)
    for i in range(m):
        t0 = clock()
        node.tx_elev.send(node.bus)
        send[i] = clock() - t0
    while plant_bus.recv(0.0) is not None:
        pass
    recv, take = np.empty(m), np.empty(m)
    for i in range(m):
        air.send(plant_bus)
        t0 = clock()
        msg = node.bus.recv(0.0)
        t1 = clock()
        node.take(msg)
        recv[i], take[i] = t1 - t0, clock() - t1
    law, row_done = np.empty(m), np.empty(m)
    row = node.ring.slot(5)
    for i in range(m):
        t0 = clock()
        node.ctl.step()
        t1 = clock()
        node.tick_done(row, 5, 0, 0)
        law[i], row_done[i] = t1 - t0, clock() - t1
    return {
        "send_us": _p50_us(send),
        "recv_us": _p50_us(recv),
        "take_us": _p50_us(take),
        "law_step_us": _p50_us(law),
        "tick_done_us": _p50_us(row_done),
    }



def main(argv: list[str]) -> int:
    r = profile(int(argv[0]) if argv else 20000)
    print(
        f"FSW tick, in one process on hmw_ipc: p50 {r['tick_p50_us']:.1f} us, p99 {r['tick_p99_us']:.1f} us"
    )
    print(
        f"  lockstep wait + the tick's frames {r['wait_and_frames_us']:.1f}, "
        f"rate groups {r['groups_us']:.1f}, "
        f"accounting + log row {r['accounting_us']:.1f} (p50, us)"
    )
    print("  groups (p50, us): " + ", ".join(f"{g} {v:.1f}" for g, v in r["group_p50_us"].items()))
    print(
        f"  per frame: receive {r['recv_us']:.2f}, the node's handling {r['take_us']:.2f}, "
        f"send {r['send_us']:.2f}; "
        f"law step {r['law_step_us']:.2f}; log row completion {r['tick_done_us']:.2f} (p50, us)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
