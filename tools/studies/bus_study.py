"""The transport study behind docs/link.md "Choosing the transport" (`python -m tools.studies.bus_study`).

One-frame round trips between two processes (ping sends one classic CAN frame, pong echoes
it), after a warm-up, for each candidate side by side in one run, in rounds (each
candidate's samples spread over the run, so a noisy moment of the machine is shared):

  raw      the reference: a plain AF_UNIX SOCK_DGRAM ping-pong, 16-byte frames, no python-can
  remote   python-can-remote through `hmw hub` (the baseline), its log tap running
  zmq      pyzmq: PUB/SUB through an XSUB/XPUB `zmq.proxy` (C) on ipc://, its capture socket
           read by a tap thread (the bus log)
  ipc      link.wire.ipc_bus (`hmw_ipc`): Unix datagrams straight to each member, with the
           `hmw hub --transport ipc` log tap as a member
  shm      a shared-memory ring per direction, a futex to wake the reader (ctypes)

Every candidate but raw is used through its python-can bus (bus.send, bus.recv(timeout)).
Placements: ``pinned`` puts ping on the plant's CPU and pong on the FSW's (rt.default_cpu),
the hub / proxy beside pong (as `hmw hub --rt`); ``unpinned`` leaves all to the scheduler.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import mmap
import os
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

CANDIDATES = ("raw", "remote", "zmq", "ipc", "shm")
WARMUP = 200          # round trips before the first chunk
CHUNK_WARMUP = 50     # ... and before each chunk (the previous chunk was another candidate's)
FRAME_ID = {"ping": 0x10, "pong": 0x20}
STOP_ID = 0x7FF


# --- candidate buses that are not part of the project (study only) --------------------------
def _zmq_bus(directory: Path):
    """A python-can bus on a ZeroMQ XSUB/XPUB proxy: PUB to the proxy's XSUB, SUB from its
    XPUB; a frame carries its sender's id, so a member skips its own frames."""
    import can
    import zmq

    class ZmqBus(can.BusABC):
        def __init__(self, channel, **kwargs):
            self._ctx = zmq.Context.instance()
            self._pub = self._ctx.socket(zmq.PUB)
            self._pub.setsockopt(zmq.SNDHWM, 64)
            self._pub.connect(f"ipc://{channel}/in")
            self._sub = self._ctx.socket(zmq.SUB)
            self._sub.setsockopt(zmq.RCVHWM, 64)
            self._sub.setsockopt(zmq.SUBSCRIBE, b"")
            self._sub.connect(f"ipc://{channel}/out")
            self._me = os.getpid()
            self._hdr = struct.Struct("<IIB")
            self._poller = zmq.Poller()
            self._poller.register(self._sub, zmq.POLLIN)
            super().__init__(channel=channel, **kwargs)

        def send(self, msg, timeout=None):
            try:
                self._pub.send(
                    self._hdr.pack(self._me, msg.arbitration_id, msg.dlc) + bytes(msg.data), zmq.NOBLOCK
                )
            except zmq.Again:
                pass

        def recv(self, timeout=None):
            deadline = None if timeout is None else time.monotonic() + timeout
            while True:
                try:
                    b = self._sub.recv(zmq.NOBLOCK)
                except zmq.Again:
                    left = None if deadline is None else (deadline - time.monotonic()) * 1e3
                    if left is not None and left <= 0:
                        return None
                    self._poller.poll(left)
                    continue
                sender, arb, dlc = self._hdr.unpack_from(b)
                if sender != self._me:
                    return can.Message(
                        arbitration_id=arb, dlc=dlc, data=b[9:], is_extended_id=False, check=False
                    )

        def _recv_internal(self, timeout):
            return self.recv(timeout), True

        def shutdown(self):
            super().shutdown()
            self._pub.close(0)
            self._sub.close(0)

    return ZmqBus(str(directory))


def _zmq_proxy(directory: Path) -> None:
    """The proxy process: XSUB in, XPUB out, a PUB capture socket read by a tap thread."""
    import zmq

    ctx = zmq.Context.instance()
    xsub, xpub, cap = ctx.socket(zmq.XSUB), ctx.socket(zmq.XPUB), ctx.socket(zmq.PUB)
    xsub.bind(f"ipc://{directory}/in")
    xpub.bind(f"ipc://{directory}/out")
    cap.bind("inproc://capture")
    tap = ctx.socket(zmq.SUB)
    tap.setsockopt(zmq.SUBSCRIBE, b"")
    tap.connect("inproc://capture")

    def read_tap():
        try:
            while True:
                tap.recv()
        except zmq.ContextTerminated:
            return

    threading.Thread(target=read_tap, daemon=True).start()
    (directory / "proxy.ready").touch()
    zmq.proxy(xsub, xpub, cap)


class _Futex:
    """FUTEX_WAIT / FUTEX_WAKE on a 32-bit word of a shared mapping (Linux, x86-64 syscall 202)."""

    libc = ctypes.CDLL(None, use_errno=True)

    class Timespec(ctypes.Structure):
        _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]

    def __init__(self, word: ctypes.c_uint32):
        self.word = word
        self.addr = ctypes.addressof(word)

    def wait(self, expected: int, timeout: float | None) -> None:
        ts = None
        if timeout is not None:
            ts = ctypes.byref(self.Timespec(int(timeout), int((timeout % 1) * 1e9)))
        self.libc.syscall(202, ctypes.c_void_p(self.addr), 0, expected, ts, None, 0)

    def wake(self) -> None:
        self.libc.syscall(202, ctypes.c_void_p(self.addr), 1, 1, None, None, 0)


def _shm_bus(directory: Path, role: str):
    """A python-can bus on two shared-memory rings (one per direction, single producer,
    overwrite-oldest): the writer bumps the ring's sequence word and wakes a futex."""
    import can

    slots, slot = 64, 16

    def ring(name: str):
        path = directory / name
        with open(path, "a+b") as f:
            f.truncate(8 + slots * slot)
            mm = mmap.mmap(f.fileno(), 8 + slots * slot)
        return mm, ctypes.c_uint32.from_buffer(mm, 0)

    class ShmBus(can.BusABC):
        def __init__(self, **kwargs):
            self._tx_mm, self._tx_seq = ring(f"{role}.ring")
            self._rx_mm, self._rx_seq = ring(("pong" if role == "ping" else "ping") + ".ring")
            self._tx_futex, self._rx_futex = _Futex(self._tx_seq), _Futex(self._rx_seq)
            self._read = self._rx_seq.value
            super().__init__(channel=str(directory), **kwargs)

        def send(self, msg, timeout=None):
            seq = self._tx_seq.value
            off = 8 + (seq % slots) * slot
            struct.pack_into("<IB", self._tx_mm, off, msg.arbitration_id, msg.dlc)
            self._tx_mm[off + 8:off + 8 + len(msg.data)] = msg.data
            self._tx_seq.value = seq + 1
            self._tx_futex.wake()

        def recv(self, timeout=None):
            deadline = None if timeout is None else time.monotonic() + timeout
            while True:
                seq = self._rx_seq.value
                if seq != self._read:
                    off = 8 + (self._read % slots) * slot
                    arb, dlc = struct.unpack_from("<IB", self._rx_mm, off)
                    data = self._rx_mm[off + 8:off + 8 + dlc]
                    self._read += 1
                    return can.Message(
                        arbitration_id=arb, dlc=dlc, data=data, is_extended_id=False, check=False
                    )
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._rx_futex.wait(seq, left)

        def _recv_internal(self, timeout):
            return self.recv(timeout), True

        def shutdown(self):
            super().shutdown()
            del self._tx_seq, self._rx_seq, self._tx_futex, self._rx_futex
            self._tx_mm.close()
            self._rx_mm.close()

    return ShmBus()


# --- the two peers -----------------------------------------------------------------------------
PEER_WAIT_S = 60.0     # how long a peer waits for the other (start-up, the parent between chunks)


def _raw_peer(role: str, where: str) -> None:
    me = b"\0hmw-study/" + where.encode() + b"/" + role.encode()
    peer = b"\0hmw-study/" + where.encode() + b"/" + (b"pong" if role == "ping" else b"ping")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(me)
    frame, buf = bytes(16), bytearray(64)
    if role == "pong":
        s.settimeout(PEER_WAIT_S)
        try:
            while s.recv_into(buf) == len(frame):   # a 1-byte datagram: stop
                s.sendto(frame, peer)
        except TimeoutError:
            pass
        return
    t_end = time.monotonic() + PEER_WAIT_S      # wait for pong's socket (a busy machine starts it slowly)
    while True:
        try:
            s.sendto(frame, peer)
            s.recv_into(buf)
            break
        except ConnectionRefusedError:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.01)
    _serve_chunks(lambda: s.sendto(frame, peer), lambda: s.recv_into(buf))
    s.sendto(b"x", peer)


def _open(kind: str, where: str, role: str):
    import can

    if kind == "remote":
        from link.wire.transport import open_bus
        return open_bus("remote", where)
    if kind == "ipc":
        return can.Bus(interface="hmw_ipc", channel=where)
    if kind == "zmq":
        return _zmq_bus(Path(where))
    return _shm_bus(Path(where), role)


def _bus_peer(kind: str, role: str, where: str) -> None:
    import can

    bus = _open(kind, where, role)
    msg = can.Message(arbitration_id=FRAME_ID[role], data=bytearray(8), is_extended_id=False)
    try:
        if role == "pong":
            while True:
                got = bus.recv(10)
                if got is None or got.arbitration_id == STOP_ID:
                    return
                bus.send(msg)
        t_end = time.monotonic() + 10       # the first answer: pong is there (and subscribed)
        while time.monotonic() < t_end:
            bus.send(msg)
            if bus.recv(0.05) is not None:
                break
        while bus.recv(0.05) is not None:   # answers to the probes sent before pong was up
            pass
        _serve_chunks(lambda: bus.send(msg), lambda: bus.recv(5))
        bus.send(can.Message(arbitration_id=STOP_ID, data=b"", is_extended_id=False))
        time.sleep(0.05)
    finally:
        bus.shutdown()


def _serve_chunks(send, recv) -> None:
    """Ping's side: for each line ``N`` on stdin, a warm-up then N timed round trips, one
    JSON list (us) on stdout; at the end of stdin, return."""
    for _ in range(WARMUP):
        send()
        recv()
    print("ready", flush=True)
    clock = time.perf_counter_ns
    for line in sys.stdin:
        n = int(line)
        for _ in range(CHUNK_WARMUP):
            send()
            recv()
        rtt = np.empty(n)
        for i in range(n):
            t = clock()
            send()
            recv()
            rtt[i] = clock() - t
        print(json.dumps((rtt / 1e3).round(2).tolist()), flush=True)


# --- orchestration -----------------------------------------------------------------------------
def _cpus(placement: str) -> dict[str, int | None]:
    from link.runtime.rt import default_cpu

    if placement == "pinned" and default_cpu("fsw"):
        fsw, plant = default_cpu("fsw")[0], default_cpu("plant")[0]
        return {"ping": plant, "pong": fsw, "hub": fsw}
    if placement == "one-cpu":               # as lockstep places hub, plant and FSW (link/data/topology.toml)
        cpu = max(os.sched_getaffinity(0))
        return {"ping": cpu, "pong": cpu, "hub": cpu}
    return {"ping": None, "pong": None, "hub": None}


def _spawn(args: list[str], cpu: int | None, **kw) -> subprocess.Popen:
    pin = (lambda: os.sched_setaffinity(0, {cpu})) if cpu is not None else None
    return subprocess.Popen([sys.executable, *args], preexec_fn=pin, **kw)


def _wait_for(path: Path, proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    t_end = time.monotonic() + timeout_s
    while not path.exists():
        if proc.poll() is not None or time.monotonic() > t_end:
            raise RuntimeError(f"bus study: {proc.args} did not start")
        time.sleep(0.01)


class _Candidate:
    """One candidate in one placement: its hub (if any), pong and ping, alive for the run."""

    def __init__(self, kind: str, placement: str, tmp: Path):
        cpus = _cpus(placement)
        work = Path(tempfile.mkdtemp(dir=tmp, prefix=f"{kind}-"))
        self.kind, self.infra = kind, None
        where = str(work)
        if kind == "remote":
            self.infra = _spawn(
                [
                    "-m",
                    "tools.cli",
                    "hub",
                    "--port",
                    "0",
                    "--log",
                    str(work / "can.log"),
                    "--ready-file",
                    str(work / "hub.ready"),
                ],
                cpus["hub"],
                stdout=subprocess.DEVNULL,
            )
            _wait_for(work / "hub.ready", self.infra)
            where = json.loads((work / "hub.ready").read_text())["url"]
        elif kind == "ipc":
            where = str(work / "hmw")
            self.infra = _spawn(["-m", "tools.cli", "hub", "--transport", "ipc", "--channel", where,
                                 "--log", str(work / "can.log"), "--ready-file", str(work / "hub.ready")],
                                cpus["hub"], stdout=subprocess.DEVNULL)
            _wait_for(work / "hub.ready", self.infra)
        elif kind == "zmq":
            self.infra = _spawn(
                ["-m", "tools.studies.bus_study", "_proxy", str(work)], cpus["hub"], stdout=subprocess.DEVNULL
            )
            _wait_for(work / "proxy.ready", self.infra)
        me = ["-m", "tools.studies.bus_study", "_peer", kind]
        self.pong = _spawn(me + ["pong", where], cpus["pong"])
        self.ping = _spawn(me + ["ping", where], cpus["ping"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                           text=True)

    def ready(self) -> None:
        if self.ping.stdout.readline().strip() != "ready":
            raise RuntimeError(f"bus study: the {self.kind} ping exited with {self.ping.wait()}")

    def chunk(self, n: int) -> np.ndarray:
        self.ping.stdin.write(f"{n}\n")
        self.ping.stdin.flush()
        line = self.ping.stdout.readline()
        if not line:
            raise RuntimeError(f"bus study: the {self.kind} ping exited with {self.ping.wait()}")
        return np.array(json.loads(line))

    def close(self) -> None:
        for p in (self.ping, self.pong):
            if p.stdin:
                p.stdin.close()
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if self.infra is not None:
            self.infra.terminate()
            self.infra.wait(10)


def _stats(a: np.ndarray) -> dict:
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


def study(n: int = 2000, candidates=CANDIDATES, placements=("pinned", "unpinned"), rounds: int = 20,
          progress: bool = True) -> dict:
    """{"rows": [{"candidate", "placement", "n", "p50", "p99", "max", "p50_vs_raw", "p99_vs_raw"}], ...}"""
    from tools.progress import progress_bar

    if "raw" not in candidates:
        candidates = ("raw", *candidates)
    skipped = {}
    if "zmq" in candidates and not _has_zmq():
        skipped["zmq"] = "pyzmq not installed (pip install 'pyzmq>=26,<28'): not a project dependency"
        candidates = tuple(c for c in candidates if c != "zmq")
    samples: dict[tuple[str, str], list[np.ndarray]] = {}
    per_round = max(1, n // rounds)
    with tempfile.TemporaryDirectory(prefix="hmw-bus-study-") as tmp:
        for placement in placements:
            running = []
            try:
                for kind in candidates:
                    running.append(_Candidate(kind, placement, Path(tmp)))
                for c in running:       # all started, warmed up and idle before the first chunk
                    c.ready()
                for _round in progress_bar(
                    range(rounds), desc=f"bus study, {placement}", unit="round", quiet=not progress
                ):
                    for c in running:
                        samples.setdefault((c.kind, placement), []).append(c.chunk(per_round))
            finally:
                for c in running:
                    c.close()
    rows = []
    for placement in placements:
        raw = _stats(np.concatenate(samples[("raw", placement)]))
        for kind in candidates:
            s = _stats(np.concatenate(samples[(kind, placement)]))
            rows.append({"candidate": kind, "placement": placement, **s,
                         "p50_vs_raw": s["p50"] / raw["p50"], "p99_vs_raw": s["p99"] / raw["p99"]})
    from tools.studies.bench_rows import machine

    return {
        "machine": machine(),
        "command": f"python -m tools.studies.bus_study --n {n} --rounds {rounds}",
        "warmup": WARMUP,
        "chunk_warmup": CHUNK_WARMUP,
        "rounds": rounds,
        "idle": _cpuidle(),
        "skipped": skipped,
        "cpus": {p: _cpus(p) for p in placements},
        "rows": rows,
    }


def _has_zmq() -> bool:
    try:
        import zmq  # noqa: F401
    except ImportError:
        return False
    return True


def _cpuidle() -> str:
    """The CPU idle driver: with ``haltpoll`` (a KVM guest) a CPU polls a while before it
    halts, and a wake-up inside that window costs a few us instead of tens."""
    try:
        return Path("/sys/devices/system/cpu/cpuidle/current_driver").read_text().strip()
    except OSError:
        return "unknown"


def print_table(result: dict) -> None:
    print(f"\n{result['command']}  ({result['machine']}, cpuidle {result['idle']}); "
          "round trip, us; ratio to raw in the same placement")
    print(
        f"{'placement':<9} {'candidate':<7} {'n':>5} {'p50':>7} {'p99':>7} {'max':>8} {'p50/raw':>8} "
        f"{'p99/raw':>8}"
    )
    for r in result["rows"]:
        print(
            f"{r['placement']:<9} {r['candidate']:<7} {r['n']:>5} {r['p50']:>7.1f} {r['p99']:>7.1f} "
            f"{r['max']:>8.1f} "
            f"{r['p50_vs_raw']:>8.2f} {r['p99_vs_raw']:>8.2f}"
        )
    for kind, why in result.get("skipped", {}).items():
        print(f"{kind}: not measured, {why}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.studies.bus_study", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd")
    peer = sub.add_parser("_peer")
    peer.add_argument("kind")
    peer.add_argument("role")
    peer.add_argument("where")
    proxy = sub.add_parser("_proxy")
    proxy.add_argument("directory", type=Path)
    p.add_argument(
        "--n", type=int, default=2000, help="round trips per candidate and placement (default 2000)"
    )
    p.add_argument("--rounds", type=int, default=20, help="chunks per candidate, interleaved (default 20)")
    p.add_argument("--candidates", default=",".join(CANDIDATES))
    p.add_argument("--placements", default="pinned,unpinned")
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    if a.cmd == "_peer":
        if a.kind == "raw":
            _raw_peer(a.role, a.where)
        else:
            _bus_peer(a.kind, a.role, a.where)
        return 0
    if a.cmd == "_proxy":
        _zmq_proxy(a.directory)
        return 0
    result = study(a.n, tuple(a.candidates.split(",")), tuple(a.placements.split(",")), a.rounds)
    print_table(result)
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
