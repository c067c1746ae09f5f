"""Probes behind the figures of docs/timing.md (`python -m tools.studies.rt_probe ...`):

  loop [--ticks N]                  a SCHED_FIFO sleep-then-spin loop at 1 kHz, no I/O:
                                    the platform's floor for wake-up lateness
  rtt [--cpus HUB,PING,PONG]        one-frame round trips between two processes through
                                    `hmw hub`, with each process pinned where asked
  profile [--duration S]            a realtime flight with the FSW in this process and each
                                    rate group, drain and receive timed per call
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from link.runtime.rt import setup_realtime, wait_until


def _pct(a) -> str:
    a = np.asarray(a, dtype=float)
    return "p50 %.1f p90 %.1f p99 %.1f p99.9 %.1f max %.1f" % (*np.percentile(a, [50, 90, 99, 99.9]), a.max())


def probe_loop(ticks: int) -> np.ndarray:
    """Wake-up lateness (us) of each tick."""
    print(setup_realtime(80, [max(os.sched_getaffinity(0))], True))
    period = 1_000_000
    t0 = time.monotonic_ns() + 10_000_000
    late = np.empty(ticks)
    for k in range(ticks):
        late[k] = wait_until(t0 + k * period) - (t0 + k * period)
    print(
        f"wake-up lateness (us) over {ticks} ticks: {_pct(late / 1e3)}; late by a period: "
        f"{(late > period).sum()}"
    )
    return late / 1e3


def _pin(cpu: int | None) -> None:
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})


def _start_hub(tmp: Path, *extra: str) -> tuple[subprocess.Popen, str]:
    ready = tmp / "hub.ready"
    hub = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "hub", "--port", "0", "--ready-file", str(ready), *extra],
        stdout=subprocess.DEVNULL,
    )
    while not ready.exists():
        time.sleep(0.02)
    return hub, json.loads(ready.read_text())["url"]


def _peer(role: str, url: str, n: int, cpu: int | None) -> None:
    import can

    from link.wire.transport import open_bus
    _pin(cpu)
    bus = open_bus("remote", url)
    msg = can.Message(
        arbitration_id=0x10 if role == "ping" else 0x20, data=bytearray(8), is_extended_id=False
    )
    try:
        if role == "pong":
            for _ in range(n):
                if bus.recv(5) is None:
                    return
                bus.send(msg)
        else:
            time.sleep(1.0)
            rtt = np.empty(n)
            for i in range(n):
                t = time.perf_counter_ns()
                bus.send(msg)
                bus.recv(5)
                rtt[i] = (time.perf_counter_ns() - t) / 1e3
            print(f"round trip (us) over {n}: {_pct(rtt)}")
            print(
                "RTT_JSON "
                + json.dumps({"p50": float(np.percentile(rtt, 50)), "p99": float(np.percentile(rtt, 99))})
            )
    finally:
        bus.shutdown()


def probe_rtt(cpus: list[int | None], n: int) -> dict:
    """Round trips through the hub; returns {"p50", "p99"} in us."""
    with tempfile.TemporaryDirectory() as tmp:
        hub, url = _start_hub(Path(tmp))
        if cpus[0] is not None:
            os.sched_setaffinity(hub.pid, {cpus[0]})
        me = [sys.executable, "-m", "tools.studies.rt_probe", "_peer"]
        pong = subprocess.Popen(me + ["pong", url, str(n), str(cpus[2])])
        ping = subprocess.run(me + ["ping", url, str(n), str(cpus[1])], capture_output=True, text=True)
        print(ping.stdout.split("RTT_JSON")[0].strip())
        pong.wait(30)
        hub.terminate()
        hub.wait()
    for line in ping.stdout.splitlines():
        if line.startswith("RTT_JSON "):
            return json.loads(line[len("RTT_JSON "):])
    raise RuntimeError(f"round-trip probe failed: {ping.stderr[-500:]}")


def probe_profile(duration: float) -> None:
    import flightsw.app as fa
    import link.runtime.node as rn
    from flightsw.app import FswNode
    from flightsw.settings import FswSettings

    out = Path(tempfile.mkdtemp(prefix="hmw-profile-"))
    hub, url = _start_hub(out, "--rt")
    plant = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tools.cli",
            "plant",
            "--mode",
            "realtime",
            "--duration",
            str(duration),
            "--out",
            str(out),
            "--can-interface",
            "remote",
            "--can-channel",
            url,
            "--ready-file",
            str(out / "plant.ready"),
            "--start-file",
            str(out / "start.json"),
        ],
        stdout=subprocess.DEVNULL,
    )
    node = FswNode(FswSettings(mode="realtime", out=out, duration_s=duration, can_interface="remote",
                               can_channel=url, realtime_priority=80, cpus=[max(os.sched_getaffinity(0))],
                               ready_file=out / "fsw.ready", start_file=out / "start.json"))
    times: dict[str, list[int]] = defaultdict(list)

    def timed(name, f):
        def w(*a):
            t = time.perf_counter_ns()
            r = f(*a)
            times[name].append(time.perf_counter_ns() - t)
            return r
        return w

    for g in node.exec.groups:
        g.run = timed(g.name, g.run)
    node.drain = timed("drain", node.drain)
    poll = fa.poll
    for m in (fa, rn):  # the FSW's sample wait and the runtime's drain
        m.poll = lambda bus, timeout: timed(
            "receive (no wait)" if timeout == 0 else "receive (waiting)", poll
        )(bus, timeout)

    def start():
        while not ((out / "plant.ready").exists() and (out / "fsw.ready").exists()):
            time.sleep(0.01)
        (out / "start.json").write_text(json.dumps({"epoch_ns": time.monotonic_ns() + 200_000_000}))

    threading.Thread(target=start, daemon=True).start()
    try:
        node.run()
    finally:
        fa.poll = rn.poll = poll
        plant.wait(30)
        hub.terminate()
        hub.wait()
    for name, v in times.items():
        print(f"{name:>18} {len(v):>6} calls, us: {_pct(np.array(v) / 1e3)}")
    print("tick compute (us):", node.exec.stats()["tick_compute_us"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.studies.rt_probe", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="probe", required=True)
    lp = sub.add_parser("loop")
    lp.add_argument("--ticks", type=int, default=20_000)
    rp = sub.add_parser("rtt")
    rp.add_argument("--cpus", default=None, help="hub,ping,pong CPUs, e.g. 1,1,1 (default: unpinned)")
    rp.add_argument("--n", type=int, default=2000)
    pp = sub.add_parser("profile")
    pp.add_argument("--duration", type=float, default=5.0)
    peer = sub.add_parser("_peer")
    peer.add_argument("role")
    peer.add_argument("url")
    peer.add_argument("n", type=int)
    peer.add_argument("cpu")
    a = p.parse_args(argv)
    if a.probe == "loop":
        probe_loop(a.ticks)
    elif a.probe == "rtt":
        cpus = [int(c) for c in a.cpus.split(",")] if a.cpus else [None, None, None]
        probe_rtt(cpus, a.n)
    elif a.probe == "profile":
        probe_profile(a.duration)
    else:
        _peer(a.role, a.url, a.n, None if a.cpu == "None" else int(a.cpu))
    return 0


if __name__ == "__main__":
    sys.exit(main())
