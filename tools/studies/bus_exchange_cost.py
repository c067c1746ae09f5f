"""The bus layer's CPU cost per lockstep tick, with and without CAN's timing, behind
docs/link.md "Costs, a third time" (`python -m tools.studies.bus_exchange_cost [TICKS]`):
the plant's and the FSW's hmw_ipc members and the log tap in this process (no scheduler
between them, no node compute), each lockstep tick's bus calls as `hmw run` makes them:
the plant's burst (air data, inertial, the actuators every 4th tick, SIM_TICK last with
its promise), the FSW taking it (timed: its phase, then one crossing at a time up to the
inertial frame, as ``Node.wait_bus_for``), its command with its promise, the plant taking
that, the tap polled every other tick. Prints the process's CPU time per tick, untimed and
at 1 Mbit/s, the best of ``REPEATS`` interleaved runs.
"""

from __future__ import annotations

import sys
import tempfile
import time

import can

from link.wire.ipc_bus import IpcBus, IpcTap

P, PHASE = 1_000_000, 250_000
BURST = (
    (0x100, bytes.fromhex("841384bb471bc6")),
    (0x101, bytes.fromhex("04001427000110ad")),
)
ACT = (0x102, bytes.fromhex("0400142700"))
SIM = (0x020, b"\x01\x02\x03")
CMD = (0x010, bytes.fromhex("ce19010007"))
REPEATS = 5


def _drain(bus: IpcBus) -> int:
    n = 0
    while bus.recv(0.0) is not None:
        n += 1
    return n


def _tick_timed(plant: IpcBus, fsw: IpcBus, msgs: dict, k: int) -> None:
    plant.set_time_ns(k * P)
    for m in msgs["burst"] + (msgs["act"] if k % 4 == 0 else ()):
        plant.send(m)
    plant.promise_next((k + 1) * P)
    plant.send(msgs["sim"])
    t = k * P + PHASE
    while not fsw.reached(t):
        pass
    fsw.set_time_ns(t)
    _drain(fsw)
    _drain(fsw)  # the control group's own drain
    while (nxt := fsw.next_crossing_ns()) is not None:  # up to the inertial frame
        fsw.set_time_ns(max(nxt, fsw.time_ns))
        _drain(fsw)
    fsw.promise_next((k + 1) * P + PHASE)
    fsw.send(msgs["cmd"])
    t = (k + 1) * P
    while not plant.reached(t):
        pass
    plant.set_time_ns(t)
    _drain(plant)


def _tick_untimed(plant: IpcBus, fsw: IpcBus, msgs: dict, k: int) -> None:
    for m in msgs["burst"] + (msgs["act"] if k % 4 == 0 else ()):
        plant.send(m)
    plant.send(msgs["sim"])
    got = 0
    while got < 3:
        got += fsw.recv(1.0) is not None
    _drain(fsw)
    fsw.send(msgs["cmd"])
    while plant.recv(1.0) is None:
        pass
    _drain(plant)


def cpu_us_per_tick(bitrate: float, ticks: int) -> tuple[float, int]:
    """CPU time a tick, us, of ``ticks`` ticks (after 50 to warm), and the frames the tap logged."""
    channel = tempfile.mkdtemp(prefix="hmw-buscost-")
    sim = bool(bitrate)
    tap = IpcTap(channel, bitrate=bitrate or None, sim=sim)
    kw = {"bitrate": bitrate, "bus_clock": "sim"} if sim else {}
    plant, fsw = IpcBus(channel, **kw), IpcBus(channel, **kw)
    tap.poll()
    plant.recv(0.05)  # the FSW's hello: the plant's next send finds it
    msgs = {
        "burst": tuple(can.Message(arbitration_id=i, data=d, is_extended_id=False) for i, d in BURST),
        "act": (can.Message(arbitration_id=ACT[0], data=ACT[1], is_extended_id=False),),
        "sim": can.Message(arbitration_id=SIM[0], data=SIM[1], is_extended_id=False),
        "cmd": can.Message(arbitration_id=CMD[0], data=CMD[1], is_extended_id=False),
    }
    tick = _tick_timed if sim else _tick_untimed
    if sim:
        fsw.advance(PHASE)
    for k in range(50):  # warm
        tick(plant, fsw, msgs, k)
        tap.poll()
    t0 = time.process_time()
    for k in range(50, 50 + ticks):
        tick(plant, fsw, msgs, k)
        if k % 2:
            tap.poll()
    cost = (time.process_time() - t0) / ticks * 1e6
    tap.poll(final=True)
    logged = tap.frames  # every frame sent, copied to the log
    for b in (plant, fsw):
        b.shutdown()
    tap.close()
    return cost, logged


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    ticks = int(args[0]) if args else 5000
    best = {0.0: [], 1e6: []}
    for _ in range(REPEATS):
        for rate in best:
            best[rate].append(cpu_us_per_tick(rate, ticks)[0])
    off, on = min(best[0.0]), min(best[1e6])
    print(f"untimed   {off:7.1f} us CPU a tick (bus layer, both nodes and the tap)")
    print(f"1 Mbit/s  {on:7.1f} us CPU a tick; the model's share {on - off:+.1f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
