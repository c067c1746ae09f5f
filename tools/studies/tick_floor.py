"""The floor of a tick with python-can as the bus API, for `hmw bench`'s ``*_floor_*`` rows.

Issue 24 keeps python-can as the bus API: a node sends a frame with ``BusABC.send(msg)``
and receives one with ``BusABC.recv(timeout)``, which returns a ``can.Message``. Whatever
a node does around them, a tick cannot cost less than those calls for its frames plus one
Python-level dispatch of the tick. This measures that floor on this machine, in the
caller's run, with the least a bus can do:

- ``FloorBus``: a ``can.BusABC`` subclass over one end of a Unix datagram socket pair and
  nothing else. ``send`` packs the id and length into a preallocated buffer, copies the
  data bytes behind them and makes one ``send`` system call; ``_recv_internal`` makes one
  ``recv_into`` into a preallocated buffer and hands back a ``can.Message`` with
  ``already_filtered=True`` (so ``BusABC.recv`` skips its filter loop). BusABC.recv
  still calls ``time()`` and ``LOG.log`` (python-can 4.x, can/bus.py), the API's own cost.
- two receive variants: a new ``can.Message`` per frame (what python-can's interfaces do:
  socketcan, udp_multicast, virtual each build one per received frame) and one message
  reused, its fields overwritten (the least possible; python-can does not promise it:
  listeners such as ``can.BufferedReader`` and ``can.Notifier`` keep the objects they get,
  so a bus that reuses one is only safe for a caller that copies before the next recv).
  The floor takes the cheaper, the reused one.
- the empty look: ``BusABC.recv(0.0)`` on an empty socket (returns None), once a tick: a
  node learns it has taken every frame waiting only by asking once more.
- the dispatch: one call of a tick function through a precomputed schedule (a tuple of
  the groups due at k, one group doing nothing).

Each cost is the median of N single calls (send, then recv of the frame just sent: the
datagram is waiting, no wake-up, so the figure is the CPU the calls take). The floor of a
tick: ``tx x (send + (receivers - 1) x sendto) + rx x recv + empty + dispatch``, the frames per
tick and receivers (the other node, the bus log) as a flight moved them, ``sendto`` from
tools.studies.tick_limit (a bus reaching a second receiver pays a system call more).

``python -m tools.studies.tick_floor [N]`` prints the costs.
"""

from __future__ import annotations

import socket
import struct
import sys
import time

import can
import numpy as np

HEADER = struct.Struct("<IB")  # arbitration id, data length


class FloorBus(can.BusABC):
    """The least a python-can bus can be: one datagram socket, one system call a frame."""

    def __init__(self, sock: socket.socket, reuse: bool = False, **kwargs):
        self.sock = sock
        self.channel_info = "floor"
        self._out = bytearray(HEADER.size + 64)
        self._in = bytearray(HEADER.size + 64)
        self._in_view = memoryview(self._in)
        self._reuse = reuse
        self._msg = can.Message(data=bytearray(8))
        super().__init__(channel="floor", **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        n = len(msg.data)
        HEADER.pack_into(self._out, 0, msg.arbitration_id, n)
        self._out[HEADER.size : HEADER.size + n] = msg.data
        self.sock.send(memoryview(self._out)[: HEADER.size + n])

    def _recv_internal(self, timeout: float | None):
        try:
            self.sock.recv_into(self._in, 0, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return None, True
        can_id, length = HEADER.unpack_from(self._in, 0)
        data = self._in_view[HEADER.size : HEADER.size + length]
        if self._reuse:
            m = self._msg
            m.arbitration_id, m.dlc = can_id, length
            m.data[:length] = data
            return m, True
        return can.Message(arbitration_id=can_id, is_extended_id=False, data=data), True

    def shutdown(self) -> None:
        super().shutdown()
        self.sock.close()


def _median_us(samples: np.ndarray) -> float:
    return float(np.median(samples)) * 1e-3


def api_costs_us(n: int) -> dict:
    """p50 of one BusABC.send, one BusABC.recv (a new message; a reused one) and one tick
    dispatch through a precomputed schedule, us."""
    out = {}
    clock = time.perf_counter_ns
    for reuse in (False, True):
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        tx, rx = FloorBus(a), FloorBus(b, reuse=reuse)
        msg = can.Message(arbitration_id=0x110, is_extended_id=False, data=bytearray(8))
        send, recv = np.empty(n), np.empty(n)
        try:
            for _ in range(200):  # warm
                tx.send(msg)
                rx.recv(0.0)
            for k in range(n):
                t0 = clock()
                tx.send(msg)
                t1 = clock()
                got = rx.recv(0.0)
                t2 = clock()
                send[k], recv[k] = t1 - t0, t2 - t1
            if got is None or got.arbitration_id != 0x110:
                raise RuntimeError("tick_floor: the frame sent did not come back")
            if not reuse:
                out["send"], out["empty"] = _median_us(send), _empty_us(rx, n)
        finally:
            tx.shutdown()
            rx.shutdown()
        out["recv_reused" if reuse else "recv"] = _median_us(recv)
    out["dispatch"] = dispatch_us(n)
    return out


def _empty_us(bus: FloorBus, n: int) -> float:
    clock = time.perf_counter_ns
    t = np.empty(n)
    for k in range(n):
        t0 = clock()
        bus.recv(0.0)
        t[k] = clock() - t0
    return _median_us(t)


def dispatch_us(n: int) -> float:
    """p50 of one tick dispatched from a precomputed schedule: the tuple of groups due at
    tick k looked up and each called with k (one group, doing nothing)."""

    def group(k: int) -> None:
        return None

    schedule = ((group,),)
    clock = time.perf_counter_ns
    t = np.empty(n)
    for k in range(n):
        t0 = clock()
        for g in schedule[k % 1]:
            g(k)
        t[k] = clock() - t0
    empty = np.empty(n)
    for k in range(n):  # the clock's own cost, taken out
        t0 = clock()
        empty[k] = clock() - t0
    return max(0.0, _median_us(t) - _median_us(empty))


def tick_floor_us(
    api: dict, sendto_us: float, tx_per_tick: float, rx_per_tick: float, receivers: int
) -> float:
    """The least a tick costs through python-can: its frames' API calls, the empty look and
    one dispatch."""
    send = api["send"] + (receivers - 1) * sendto_us
    recv = min(api["recv"], api["recv_reused"])
    return tx_per_tick * send + rx_per_tick * recv + api["empty"] + api["dispatch"]


def main(n: int) -> int:
    api = api_costs_us(n)
    print(
        f"python-can {can.__version__}, {n} calls each (p50, us): BusABC.send {api['send']:.2f}, "
        f"BusABC.recv {api['recv']:.2f} (new can.Message), {api['recv_reused']:.2f} (one reused), "
        f"{api['empty']:.2f} (nothing waiting), tick dispatch {api['dispatch']:.3f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1]) if len(sys.argv) > 1 else 20000))
