"""The slow-target check: a realtime flight with the FSW confined to a fraction of one CPU.

`python -m tools.studies.slow_target [--fractions 1,0.5,0.25] [--duration 10] [--period-us 1000]
[--spin-us US] [--rounds N] [--json FILE]` flies `hmw run --mode realtime` once per
fraction and round, the FSW process (all its threads; not the hub, the plant or the
FSW's helper processes) moved, before its first tick, into a cgroup whose real-time
bandwidth is that fraction of one CPU, and prints the FSW's deadline misses, lateness and
compute at each fraction, with the plant's misses, the load average and the CPU time the
host took from the guest (steal) during each flight: the machine's share of the misses.

Method. The FSW runs SCHED_FIFO, and a CFS quota (cgroup v2 ``cpu.max``, v1
``cpu.cfs_quota_us``) does not apply to real-time tasks (nor is a busy loop at the FSW's
priority a budget: it shares the CPU, it sets no limit). The scheduler's knob for them is
real-time group scheduling, cgroup v1 ``cpu.rt_runtime_us`` per ``cpu.rt_period_us``
(CONFIG_RT_GROUP_SCHED; cgroup v2 has no real-time bandwidth). A group may run its tasks
``runtime`` microseconds per CPU in each ``period``, then it is throttled until the next
period. 1.0 is the unconfined flight (the machine-wide limit, sched_rt_runtime_us, still
holds: 95 % here). Without a writable v1 cpu controller with real-time bandwidth the
study says so and flies nothing.

Limits: throttling is not a slower CPU. Within its runtime the FSW runs at full speed,
then not at all until the period's end; with a period as long as the tick, a tick that
fits in the runtime is not slowed, and one that does not is stopped for the rest of the
period (a 4x slower CPU would stretch every tick 4x). A shorter ``--period-us`` comes
closer to a uniformly slower CPU, at the cost of more throttling interrupts. Every
microsecond the FSW spends spinning before its deadline (the last ``spin_us``, 300 us by
default, of each wait: link.runtime.rt.wait_until) counts against the budget, as it
would on the target; ``--spin-us 0`` sleeps to each deadline instead. Caches,
memory and the bus are not slowed; the hub, which shares the FSW's CPU, is not confined.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

CPU_V1 = Path("/sys/fs/cgroup/cpu")


def rt_bandwidth_root() -> tuple[Path | None, str]:
    """The cgroup folder under which a real-time bandwidth group can be made, or None and why."""
    if not (CPU_V1 / "cpu.rt_runtime_us").exists():
        v2 = Path("/sys/fs/cgroup/cgroup.controllers")
        why = ("cgroup v2 only (cpu.max is a CFS quota: it does not confine a SCHED_FIFO task)" if v2.exists()
               else "no cgroup cpu controller")
        return None, f"no real-time group scheduling (cgroup v1 cpu.rt_runtime_us): {why}"
    if not os.access(CPU_V1, os.W_OK):
        return None, f"{CPU_V1} is not writable (needs root)"
    return CPU_V1, "cgroup v1 cpu.rt_runtime_us / cpu.rt_period_us"


class RtGroup:
    """A cgroup v1 cpu group that gives its tasks `fraction` of one CPU's real-time time."""

    def __init__(self, root: Path, fraction: float, period_us: int):
        self.path = root / f"hmw-slow-target-{os.getpid()}"
        self.path.mkdir(exist_ok=True)
        # the period first (the runtime must fit in it), the runtime second
        (self.path / "cpu.rt_runtime_us").write_text("0")
        (self.path / "cpu.rt_period_us").write_text(str(period_us))
        self.runtime_us = max(1, round(fraction * period_us))
        (self.path / "cpu.rt_runtime_us").write_text(str(self.runtime_us))

    def add(self, pid: int) -> None:
        (self.path / "cgroup.procs").write_text(str(pid))

    def remove(self) -> None:
        for _ in range(50):              # the FSW has exited: the group is empty
            try:
                self.path.rmdir()
                return
            except OSError:
                time.sleep(0.1)


def _confine_fsw_when_ready(out: Path, group: RtGroup, done: threading.Event, result: dict) -> None:
    """Wait for the FSW's ready file (written before its start gate: before its first tick),
    then move its process into the group."""
    ready = out / "fsw.ready"
    while not done.is_set():
        try:
            pid = int(json.loads(ready.read_text())["pid"])
        except (OSError, ValueError, KeyError):
            time.sleep(0.001)
            continue
        try:
            group.add(pid)
            result["confined_pid"] = pid
        except OSError as exc:
            result["error"] = f"could not move the FSW (pid {pid}) into {group.path}: {exc}"
        return


def _steal_ms() -> float:
    """The time the host took this guest's CPUs away (/proc/stat, all CPUs), ms."""
    with open("/proc/stat") as f:
        cpu = f.readline().split()
    return int(cpu[8]) * 1000.0 / os.sysconf("SC_CLK_TCK") if len(cpu) > 8 else 0.0


def fly(fraction: float, duration_s: float, period_us: int, out: Path, root: Path | None,
        spin_us: float | None = None) -> dict:
    from tools.system.flight import Flight, FlightSpec

    group, result, done = None, {}, threading.Event()
    load0, steal0 = os.getloadavg()[0], _steal_ms()
    if fraction < 1.0:
        group = RtGroup(root, fraction, period_us)
        watcher = threading.Thread(
            target=_confine_fsw_when_ready, args=(out, group, done, result), daemon=True
        )
        watcher.start()
    try:
        fsw = {"spin_us": spin_us} if spin_us is not None else {}
        s = Flight(FlightSpec(out=out, mode="realtime", duration_s=duration_s, quiet=True, fsw=fsw)).fly()
    finally:
        done.set()
        if group is not None:
            group.remove()
    lat, comp = s["wake_lateness_us"], s["tick_compute_us"]
    return {
        "fraction": fraction,
        "spin_us": spin_us,
        "rt_runtime_us": group.runtime_us if group else None,
        "rt_period_us": period_us if group else None,
        "confined": "confined_pid" in result,
        "error": result.get("error"),
        "completed": s["completed"],
        "ticks": s["ticks"],
        "deadline_misses": s["deadline_misses"],
        "overruns": s["overruns"],
        "plant_misses": s["plant_loop"]["deadline_misses"],
        "lateness_p999_us": lat.get("p999"),
        "lateness_max_us": lat.get("max"),
        "compute_p50_us": comp.get("p50"),
        "compute_p99_us": comp.get("p99"),
        "s2a_max_us": s["sensor_to_actuator_us"].get("max"),
        "sched": s["sched"]["policy"],
        "rms_err_deg": s["metrics"].get("rms_err_deg"),
        "load": [round(load0, 2), round(os.getloadavg()[0], 2)],
        "steal_ms": round(_steal_ms() - steal0, 1),
        "out": str(out),
    }


def study(fractions: list[float], duration_s: float, period_us: int, work: Path,
          spin_us: float | None = None, rounds: int = 1) -> dict:
    """Each fraction flown once per round, the rounds one after the other (fraction by
    fraction within a round), so that a change of the machine's load falls on all of them."""
    root, method = rt_bandwidth_root()
    rows = []
    if root is not None:
        for r in range(rounds):
            for f in fractions:
                rows.append(
                    {
                        "round": r,
                        **fly(f, duration_s, period_us, work / f"r{r}-fraction-{f:g}", root, spin_us),
                    }
                )
    return {"method": method if root is not None else None, "why_not": None if root is not None else method,
            "duration_s": duration_s, "spin_us": spin_us, "rounds": rounds, "rows": rows,
            "misses_by_fraction": {f"{f:g}": sum(r["deadline_misses"] for r in rows if r["fraction"] == f)
                                   for f in fractions}}


def print_table(res: dict) -> None:
    if res["why_not"]:
        print(f"slow target: {res['why_not']}; nothing flown")
        return
    spin = "the FSW's default spin" if res["spin_us"] is None else f"FSW spin_us {res['spin_us']:g}"
    print(f"slow target, {res['duration_s']:g} s realtime flights, {spin}; {res['method']}")
    print(
        f"{'CPU share':>9} {'runtime/period us':>17} {'misses':>7} {'overruns':>8} {'plant':>6} "
        f"{'late p99.9':>10} "
        f"{'late max':>9} {'compute p50/p99':>16} {'s2a max':>8} {'rms deg':>8} {'load':>10} {'steal ms':>8}"
    )
    for r in res["rows"]:
        rp = f"{r['rt_runtime_us']}/{r['rt_period_us']}" if r["rt_runtime_us"] else "unconfined"
        print(
            f"{100 * r['fraction']:>8.0f}% {rp:>17} {r['deadline_misses']:>7} {r['overruns']:>8} "
            f"{r['plant_misses']:>6} "
            f"{r['lateness_p999_us']:>10} {r['lateness_max_us']:>9} "
            f"{r['compute_p50_us']:>7}/{r['compute_p99_us']:<8} {r['s2a_max_us']:>8} "
            f"{r['rms_err_deg']:>8.4f} "
            f"{r['load'][0]:>4}-{r['load'][1]:<4} {r['steal_ms']:>8}"
            + ("" if r["confined"] or r["fraction"] >= 1 else "  NOT CONFINED")
        )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m tools.studies.slow_target",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--fractions", default="1,0.5,0.25", help="CPU shares to fly, comma list (1 = unconfined)")
    p.add_argument("--duration", type=float, default=10.0, help="seconds of each flight")
    p.add_argument("--period-us", type=int, default=1000, help="the group's cpu.rt_period_us")
    p.add_argument(
        "--spin-us",
        type=float,
        default=None,
        help="the FSW's spin before each deadline (FswSettings.spin_us; default: its default, 300)",
    )
    p.add_argument("--rounds", type=int, default=1, help="each fraction this many times, round after round")
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    fractions = [float(x) for x in a.fractions.split(",") if x]
    if not fractions or any(not 0 < f <= 1 for f in fractions):
        p.error("--fractions: each in (0, 1]")
    res = study(
        fractions,
        a.duration,
        a.period_us,
        Path(tempfile.mkdtemp(prefix="hmw-slow-target-")),
        a.spin_us,
        a.rounds,
    )
    print_table(res)
    if a.json is not None:
        a.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
