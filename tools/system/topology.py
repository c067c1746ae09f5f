"""The system's topology (link/data/topology.toml): processes, CPUs, priorities, bus.

`hmw run` places every process it starts from here, and the node settings records take
their real-time priority and CPUs from here; docs/architecture.md draws it.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from link.errors import DataFileError
from link.model.toml_file import load_toml

TOPOLOGY_FILE = Path(str(resources.files("link") / "data" / "topology.toml"))
_CPU_CHOICES = ("first", "last", "all", "others")


@dataclass(frozen=True)
class Process:
    name: str
    role: str
    cpu: dict[str, str]  # mode -> first | last | all | others
    priority: int  # SCHED_FIFO in realtime; 0: the default scheduler
    nice: int = 0  # niceness added to the launcher's, both modes (a node's helpers go back)

    def cpus(
        self, mode: str, avail: set[int] | list[int], node_cpus: set[int] | None = None
    ) -> list[int] | None:
        """The CPUs of this process among ``avail`` (None: no pinning)."""
        cpus = sorted(avail)
        if len(cpus) < 2:
            return None
        where = self.cpu[mode]
        if where == "first":
            return [cpus[0]]
        if where == "last":
            return [cpus[-1]]
        if where == "others" and node_cpus:
            rest = [c for c in cpus if c not in node_cpus]
            return rest or None
        return None

    def realtime_priority(self, mode: str, rt: bool) -> int | None:
        return self.priority if mode == "realtime" and rt and self.priority > 0 else None


@dataclass(frozen=True)
class Topology:
    interface: str
    bus_log: str
    processes: dict[str, Process]
    bitrate: float = 0.0  # CAN's timing on the bus, bit/s (0: none)

    def __getitem__(self, name: str) -> Process:
        return self.processes[name]


def load_topology(path: Path | None = None) -> Topology:
    path = Path(path) if path is not None else TOPOLOGY_FILE
    doc = load_toml(path)
    src = path.name
    procs = {}
    for name, p in doc.get("process", {}).items():
        where = f"process.{name}"
        cpu = p.get("cpu", {})
        if (
            not isinstance(cpu, dict)
            or set(cpu) != {"lockstep", "realtime"}
            or any(v not in _CPU_CHOICES for v in cpu.values())
        ):
            raise DataFileError(
                src, f"{where}.cpu", f"expected lockstep and realtime, each one of {list(_CPU_CHOICES)}"
            )
        prio = p.get("priority", 0)
        if isinstance(prio, bool) or not isinstance(prio, int) or not 0 <= prio <= 99:
            raise DataFileError(src, f"{where}.priority", f"expected 0-99, got {prio!r}")
        nice = p.get("nice", 0)
        if isinstance(nice, bool) or not isinstance(nice, int) or not -20 <= nice <= 19:
            raise DataFileError(src, f"{where}.nice", f"expected -20 to 19, got {nice!r}")
        procs[name] = Process(name, str(p.get("role", "")), dict(cpu), prio, nice)
    for need in ("hub", "plant", "fsw", "record"):
        if need not in procs:
            raise DataFileError(src, f"process.{need}", "missing")
    bus = doc.get("bus", {})
    bitrate = bus.get("bitrate", 0)
    if (
        isinstance(bitrate, bool)
        or not isinstance(bitrate, (int, float))
        or not (bitrate == 0 or 1e4 <= bitrate <= 1e7)
    ):
        raise DataFileError(
            src, "bus.bitrate", f"expected 0 (no bus timing) or 10000 to 1e7 bit/s, got {bitrate!r}"
        )
    return Topology(
        str(bus.get("interface", "hmw_ipc")), str(bus.get("log", "can.log")), procs, float(bitrate)
    )
