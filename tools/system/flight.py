"""`hmw run`: one two-process flight. Starts the hub, the plant and the flight software as
three processes, starts both nodes on one epoch, waits, collects their artifacts, and
writes DIR/summary.json.

Process hygiene: every child gets PR_SET_PDEATHSIG (it is killed if this process dies),
Ctrl-C and SIGTERM stop the nodes with SIGTERM (then SIGKILL after a grace period) and the
hub last, so its CAN log is flushed after the last frame.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from link.errors import HmwError
from link.model.scenarios import resolve_case
from link.runtime.faults import for_node
from link.runtime.ring import Ring, ring_name
from link.runtime.rt import ALLOWED_CPUS_ENV, BASE_NICE_ENV, die_with_parent, process_start_monotonic
from link.runtime.settings import NodeSettings
from link.wire.hub_settings import HubSettings
from link.wire.protocol import LOCKSTEP_TIMEOUT_S
from tools.system.flight_case import FlightCase
from tools.system.node_records import TOPOLOGY, node_settings
from tools.system.recorder_settings import RecorderSettings

# The nodes' and the offline loop's modules (numba, the vehicle data) are imported where the
# artifacts are read, after the flight: the launcher starts its processes without them.

READY_TIMEOUT_S = 180.0  # a cold numba cache compiles for a minute or more
START_LEAD_S = 0.2
HUB_READY_TIMEOUT_S = 60.0
GRACE_S = (
    15.0  # s a process has to stop after SIGTERM (its last writes; a busy machine is slow) before SIGKILL
)
SUMMARY_METRICS = ("rms_err_deg", "max_abs_err_deg", "settle_s", "elev_tv_deg_per_s", "max_abs_elev_deg")


# Placement and priorities: link/data/topology.toml (tools.system.topology). Lockstep: hub,
# plant and FSW take turns, so all three share one CPU; a wake-up on the same CPU is a
# context switch, across CPUs of a virtual machine an inter-processor interrupt, and a hub
# round trip costs 260 us instead of 150 (docs/timing.md).


@dataclass
class FlightSpec(FlightCase):
    """What `hmw run` flies and how: the case (tools.system.flight_case.FlightCase: scenario,
    controller, law, servo, dispersions, seed, rate, duration) and how it is flown (mode,
    output, real-time set-up, recording), with each node's own settings on top of its
    record's defaults (``fsw``, ``plant``: field -> value of FswSettings, PlantSettings).
    The records are built and checked once, in the parent (tools.system.node_records), and
    each node process reads its own from one file."""

    mode: str = NodeSettings.mode
    out: Path = Path("runs/flight")
    rt: bool = True
    quiet: bool = False
    rerun: str = "save"  # save | spawn | connect | off
    rerun_url: str | None = None
    fsw: dict = field(default_factory=dict)  # FswSettings fields, e.g. {"mavlink": "off"}
    plant: dict = field(default_factory=dict)  # PlantSettings fields
    inject: list[str] = field(default_factory=list)  # link.runtime.faults specs, to both nodes
    bitrate: float = 0.0  # CAN's timing on the bus, bit/s (0: none; link.wire.bus_model)
    fd_data_bitrate: float = 0.0  # CAN FD's data phase, bit/s (0: classic CAN; with bitrate only)
    dbc: str = NodeSettings.can_dbc  # the CAN database: classic, fd (link.wire.packed; with FD only)

    def hub_settings(self, out: Path, interface: str, bus_log: str) -> HubSettings:
        """The hub of this flight: its CAN log and counts in ``out``; on hmw_ipc the log tap of
        the channel folder out/hmw (with CAN's timing at ``bitrate``), else the WebSocket hub."""
        ipc = interface == "hmw_ipc"
        return HubSettings(
            transport="ipc" if ipc else "remote",
            port=0,
            channel=str(out / "hmw") if ipc else HubSettings.channel,
            log=out / bus_log,
            stats=out / "hub.json",
            ready_file=out / "hub.ready",
            sim_rate_hz=self.rate_hz if self.mode == "lockstep" else None,
            bitrate=self.bitrate if ipc else 0.0,
            rt=self.mode != "lockstep" and self.rt,
        ).check()

    def node_settings(self, node: str, **fields) -> NodeSettings:
        """The checked record of ``node`` ("fsw" or "plant") for this flight, ``fields`` on top."""
        own = self.plant if node == "plant" else self.fsw
        return node_settings(node, self, mode=self.mode, out=self.out, rt=self.rt, inject=self.inject,
                             bitrate=self.bitrate, dbc=self.dbc, own={**own, **fields})

    @classmethod
    def of(cls, case: FlightCase, **process) -> FlightSpec:
        """``case`` flown as ``process`` says (mode, out, rt, quiet, rerun, inject, and
        node-only settings in ``fsw`` / ``plant``)."""
        return cls(**{f.name: getattr(case, f.name) for f in dataclasses.fields(FlightCase)}, **process)


class Flight:
    def __init__(self, spec: FlightSpec):
        self.spec = spec
        self.settings = {
            n: spec.node_settings(n) for n in ("plant", "fsw")
        }  # checked before anything starts
        self.bus_errors = bus_errors_text(spec)  # likewise (HmwError)
        if spec.fd_data_bitrate and (not spec.bitrate or TOPOLOGY.interface != "hmw_ipc"):
            raise HmwError("--fd: CAN FD needs CAN's timing on the bus (--bitrate, hmw_ipc)")
        if spec.dbc == "fd" and not spec.fd_data_bitrate:
            raise HmwError("--dbc fd: the FD DBC's 32-byte frame needs CAN FD (--fd)")
        self.out = spec.out
        self.procs: dict[str, subprocess.Popen] = {}
        self.stopping = False
        self.events: list[dict] = []
        self.hub_faults = for_node(spec.inject, "flight")  # hub:restart, hub:kill (carried out here)
        self.hub_restarts: list[dict] = []
        self._hub: HubSettings | None = None
        self._hub_port = 0
        self._interface = TOPOLOGY.interface
        self._hub_prior = {"frames": 0, "dropped": 0, "logged": 0}  # counts of the hubs before this one
        self._epoch_ns = 0
        self._plant_ring: Ring | None = None
        self._hub_counts_lost = 0  # hubs that died without writing their counts
        self.stages: dict[str, float] = {}  # start-up: monotonic time at the end of each stage

    def _spawn(self, name: str, args: list[str], append_log: bool = False) -> subprocess.Popen:
        log = open(self.out / f"{name}.log", "a" if append_log else "w")
        mode = self.spec.mode
        # the nodes pin themselves after their start-up (their settings' cpus); the others here
        pin = name not in ("plant", "fsw") and (mode == "lockstep" or name == "record" or self.spec.rt)
        cpus = (
            (lambda avail: TOPOLOGY[name].cpus(mode, avail)) if pin and name in TOPOLOGY.processes else None
        )

        nice = TOPOLOGY[name].nice if name in TOPOLOGY.processes else 0

        def child_setup():
            die_with_parent()
            if nice:
                try:
                    os.nice(nice)
                except OSError:  # no CAP_SYS_NICE for a negative one: as it is
                    pass
            placed = cpus(os.sched_getaffinity(0)) if cpus is not None else None
            if placed:
                try:
                    os.sched_setaffinity(0, set(placed))
                except OSError:
                    pass

        # the CPUs this flight may use (the user's taskset), for helper processes placing themselves
        env = {
            **os.environ,
            ALLOWED_CPUS_ENV: ",".join(str(c) for c in sorted(os.sched_getaffinity(0))),
            BASE_NICE_ENV: str(os.getpriority(os.PRIO_PROCESS, 0)),
        }
        p = subprocess.Popen(
            [sys.executable, "-m", "tools.cli", *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            preexec_fn=child_setup,
            cwd=os.getcwd(),
            env=env,
        )
        log.close()
        self.procs[name] = p
        return p

    def _spawn_hub(self, hub: HubSettings, append_log: bool = False) -> None:
        self._spawn("hub", ["hub", "--settings", str(hub.save(self.out / "hub.settings.json"))], append_log)

    def _node_args(self, url: str, name: str) -> list[str]:
        """The node's record, with the bus and the start gate of this flight, as one file."""
        rec = dataclasses.replace(
            self.settings[name],
            can_interface=self._interface,
            can_channel=url,
            bus_log_required=self.spec.mode == "lockstep",  # the log is complete (hmw_ipc)
            ready_file=self.out / f"{name}.ready",
            start_file=self.out / "start.json",
        )
        return [name, "--settings", str(rec.save(self.out / f"{name}.settings.json"))]

    def _wait_files(self, names: list[str], timeout_s: float) -> None:
        t_end = time.monotonic() + timeout_s
        while not all((self.out / f"{n}.ready").exists() for n in names):
            for n, p in self.procs.items():
                if p.poll() is not None:
                    raise HmwError(
                        f"{n} exited with {p.returncode} during start-up; see {self.out / (n + '.log')}"
                    )
            if self.stopping:
                raise HmwError("stopped during start-up")
            if time.monotonic() > t_end:
                raise HmwError(f"{', '.join(names)} not ready within {timeout_s:g} s")
            time.sleep(0.02)

    def _on_signal(self, signum, _frame) -> None:
        self.stopping = True
        self.events.append({"t_s": None, "kind": "stop", "text": f"{signal.Signals(signum).name} received"})

    def _terminate(self, names: list[str]) -> None:
        for n in names:
            p = self.procs.get(n)
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        t_end = time.monotonic() + GRACE_S
        for n in names:
            p = self.procs.get(n)
            if p is None:
                continue
            try:
                p.wait(max(0.0, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
                self.events.append(
                    {"t_s": None, "kind": "killed", "text": f"{n} did not stop in {GRACE_S:g} s"}
                )

    def fly(self) -> dict:
        s = self.spec
        self.out.mkdir(parents=True, exist_ok=True)
        for f in ("start.json", "hub.ready", "plant.ready", "fsw.ready", "record.ready"):
            (self.out / f).unlink(missing_ok=True)
        old = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        t0 = time.monotonic()
        self.stages = {"launch": process_start_monotonic(), "imports": t0}
        try:
            write_bus_errors(self.bus_errors, self.out / "hmw")  # before the tap reads them
            write_bus_fd(self.spec.fd_data_bitrate, self.out / "hmw")
            self._hub = s.hub_settings(self.out, TOPOLOGY.interface, TOPOLOGY.bus_log)
            self._spawn_hub(self._hub)
            self._wait_files(["hub"], HUB_READY_TIMEOUT_S)
            self.stages["hub"] = time.monotonic()
            ready = json.loads((self.out / "hub.ready").read_text())
            self._interface = ready.get("interface", "remote")
            url, self._hub_port = ready.get("channel") or ready["url"], ready.get("port", 0)
            self._spawn("plant", self._node_args(url, "plant"))
            self._spawn("fsw", self._node_args(url, "fsw"))
            if s.rerun != "off":  # at the same time: it attaches to the nodes' rings when they exist
                rec = RecorderSettings(self.out, s.rerun, s.rerun_url, self.out / "record.ready").check()
                path = rec.save(self.out / "record.settings.json")
                self._spawn("record", ["record", "--settings", str(path)])
            self._wait_files(["plant", "fsw"], READY_TIMEOUT_S)
            self.stages["nodes"] = time.monotonic()
            if s.rerun != "off":
                self._wait_files(["record"], 60.0)
                self.stages["recorder"] = time.monotonic()
            epoch = time.monotonic_ns() + round(START_LEAD_S * 1e9)
            self.stages["first_tick"] = epoch * 1e-9
            self._epoch_ns = epoch
            tmp = self.out / "start.tmp"
            tmp.write_text(json.dumps({"epoch_ns": epoch}))
            tmp.replace(self.out / "start.json")
            self._progress(t0)
        except HmwError as exc:
            self.events.append({"t_s": None, "kind": "start-failed", "text": str(exc)})
        finally:
            self._terminate(["plant", "fsw"])
            self._terminate(["record"])
            self._terminate(["hub"])
        try:  # a stop during the collection (a long flight's logs) must not lose summary.json
            return self.collect(time.monotonic() - t0)
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)

    def _progress(self, t0: float) -> None:
        """Wait for both nodes to finish, with a progress bar on the plant's simulated time;
        supervise the hub meanwhile (restart it when it dies or a hub fault is due)."""
        from tools.progress import progress_bar

        s = self.spec
        unlimited = s.duration_s == 0
        bar = progress_bar(
            total=None if unlimited else s.duration_s,
            unit="sim s",
            quiet=s.quiet,
            leave=False,
            bar_format=(
                "{n:.1f} sim s [{elapsed}] (until stopped: Ctrl-C)"
                if unlimited
                else "{l_bar}{bar}| {n:.1f}/{total:.1f} sim s [{elapsed}]"
            ),
        )
        pending = sorted(self.hub_faults, key=lambda f: f.t_s)
        next_draw = 0.0
        try:
            while not self.stopping:
                done = [self.procs[n].poll() is not None for n in ("plant", "fsw")]
                if all(done):
                    break
                if any(done):  # one node ended: give the other time to see it, then stop it
                    try:
                        self.procs["fsw" if done[0] else "plant"].wait(LOCKSTEP_TIMEOUT_S + GRACE_S)
                    except subprocess.TimeoutExpired:
                        pass
                    break
                t_sim = self._sim_time()
                if pending and t_sim + 1e-9 >= pending[0].t_s:
                    f = pending.pop(0)
                    self._restart_hub(f.kind, t_sim, f"injected {f.spec}")
                elif self.procs["hub"].poll() is not None:
                    self._restart_hub("died", t_sim, f"the hub exited with {self.procs['hub'].returncode}")
                now = time.monotonic()
                if now >= next_draw:  # the bar at 10 Hz, whatever the polling rate
                    bar.n = max(0.0, t_sim) if unlimited else min(s.duration_s, max(0.0, t_sim))
                    bar.refresh()
                    next_draw = now + 0.1
                time.sleep(0.01 if pending else 0.1)
        finally:
            bar.close()
            if self._plant_ring is not None:
                self._plant_ring.close()
                self._plant_ring = None

    def _sim_time(self) -> float:
        """The flight's simulated time: the wall clock since the epoch in realtime; in
        lockstep the plant's published truth rows (its shared-memory ring), else the hub's log."""
        if self.spec.mode == "realtime":
            return (time.monotonic_ns() - self._epoch_ns) * 1e-9
        if self._plant_ring is None:
            try:
                self._plant_ring = Ring.attach(ring_name(self.out, "plant"))
            except (FileNotFoundError, ValueError):
                return _lockstep_progress(self.out / "can.log", self.spec.rate_hz)
        return max(0, self._plant_ring.published - 1) / self.spec.rate_hz

    def _restart_hub(self, kind: str, t_sim: float, why: str) -> None:
        """Stop (restart: SIGTERM, its log flushed; kill: SIGKILL) or bury the hub, and start
        a new one on the same port, appending to the same log; both nodes reconnect."""
        old = self.procs["hub"]
        t_stop = time.monotonic()
        if old.poll() is None:
            old.send_signal(signal.SIGKILL if kind == "kill" else signal.SIGTERM)
            try:
                old.wait(GRACE_S)
            except subprocess.TimeoutExpired:
                old.kill()
                old.wait()
        stats = self.out / "hub.json"
        if stats.exists():
            for k, v in json.loads(stats.read_text()).items():
                self._hub_prior[k] = self._hub_prior.get(k, 0) + v
            stats.unlink()
        else:  # killed: its counts died with it (its log lines are in can.log)
            self._hub_counts_lost += 1
        (self.out / "hub.ready").unlink(missing_ok=True)
        self._spawn_hub(
            dataclasses.replace(
                self._hub,
                port=self._hub_port,
                append=True,
                sim_start_s=self._sim_time() if self.spec.mode == "lockstep" else 0.0,
            ),
            append_log=True,
        )
        record = {
            "t_s": round(t_sim, 3),
            "kind": kind,
            "why": why,
            "exit_code": old.returncode,
            "stop_monotonic_s": t_stop,
            "ready_monotonic_s": None,
        }
        try:
            self._wait_files(["hub"], HUB_READY_TIMEOUT_S)
            record["ready_monotonic_s"] = time.monotonic()
            text = (
                f"{why}: hub exited with {old.returncode}, back on port {self._hub_port} after "
                f"{(record['ready_monotonic_s'] - t_stop) * 1e3:.0f} ms"
            )
        except HmwError as exc:
            text = f"{why}: the hub did not come back: {exc}"
        self.hub_restarts.append(record)
        self.events.append({"t_s": round(t_sim, 3), "kind": "hub-restart", "text": text})

    def _reason(self, plant: dict, fsw: dict, lost: bool) -> str:
        """One line: why the flight did not complete."""
        stop = next((e for e in self.events if e["kind"] == "stop"), None)
        if stop is not None:  # the user's Ctrl-C or a SIGTERM: the processes died of our stop
            return f"stopped: {stop['text']}"
        failed = next((e for e in self.events if e["kind"] == "start-failed"), None)
        if failed is not None:  # then we stopped the others (SIGTERM): not why it failed
            return f"start-failed: {failed['text']}"
        for n in ("plant", "fsw", "hub"):
            p = self.procs.get(n)
            if p is not None and p.returncode is not None and p.returncode < 0:
                return f"the {n} process died ({signal.Signals(-p.returncode).name})"
        if lost:
            return "vehicle lost: |alpha| left the envelope"
        for e in fsw.get("events", []) + plant.get("events", []) + self.events:
            if e["kind"] in ("plant-silent", "fsw-silent", "bus-lost", "start-failed", "stop", "stopped"):
                return f"{e['kind']}: {e['text']}"
        return "a node did not complete (see its log)"

    # --- artifacts ----------------------------------------------------------------------
    def collect(self, wall_s: float, standalone: str | None = None) -> dict:
        """summary.json from the nodes' records; ``standalone`` ("plant" or "fsw"): `hmw
        plant` / `hmw fsw` flown on its own, whose summary is its record's alone."""
        s = self.spec
        read = lambda n: json.loads((self.out / n).read_text()) if (self.out / n).exists() else {}  # noqa: E731
        plant, fsw, hub = read("plant.json"), read("fsw.json"), read("hub.json")
        hub_timing = hub.get("timing")
        if standalone is not None:
            plant, fsw = (plant, {}) if standalone == "plant" else ({}, fsw)
        hub = {k: v + hub.get(k, 0) for k, v in self._hub_prior.items()}  # every hub of the flight
        sc, case = resolve_case(s.scenario, s.case)
        uncertainty = plant.get("uncertainty", sc.uncertainty if s.uncertainty is None else s.uncertainty)
        lost = any(e["kind"] == "vehicle-lost" for e in plant.get("events", []))
        metrics = self._metrics(lost)
        own = [n for n, name in ((plant, "plant"), (fsw, "fsw")) if standalone in (None, name)]
        completed = bool(all(n.get("completed") for n in own) and not lost)
        loop = plant if standalone == "plant" else fsw  # the loop the table's timing rows describe
        reason = None if completed else self._reason(plant, fsw, lost)
        if s.duration_s == 0 and self._stopped_cleanly(lost):
            completed, reason = True, "stopped"  # a flight until stopped ends when it is stopped
        self._note_helpers(fsw)
        events = merge_events(
            {"plant": plant.get("events", []), "fsw": fsw.get("events", []), "flight": self.events}
        )
        summary = {
            "schema": 1,
            "mode": s.mode,
            "rate_hz": s.rate_hz,
            "duration_s": s.duration_s,
            "scenario": s.scenario,
            "case": s.case,
            "case_name": case.name,
            "controller": s.controller,
            "law": "paper" if int(fsw.get("params", {}).get("CTL_MODE", 1)) == 0 else "flight",
            "uncertainty": uncertainty,
            "completed": completed,
            "reason": reason,
            "campaign_run": _campaign_run(self.settings["plant"].dispersion),
            "pids": {n: p.pid for n, p in self.procs.items()},
            "exit_codes": {n: p.returncode for n, p in self.procs.items()},
            **_loop_summary(s, loop, plant, fsw, completed),
            "frames": _frames_summary(fsw, plant, hub),
            "commands_late": plant.get("commands_late", 0),
            "commands_stale": plant.get("commands_stale", 0),
            "command_max_age_us": plant.get("command_max_age_us"),
            "sensor_waits": fsw.get("sensor_waits", 0),
            "sensor_misses": fsw.get("sensor_misses", 0),
            "metrics": {k: metrics.get(k) for k in SUMMARY_METRICS} | {"lost": lost},
            "failsafe": failsafe_of(events),
            "actuator_monitor": fsw.get("actuator_monitor"),
            "problems": [e for e in events if e["kind"] not in ROUTINE_EVENTS],
            "events": events,
            "bus": {
                "fsw": fsw.get("bus"),
                "plant": plant.get("bus"),
                "tx_lost_bus_down": sum((n.get("bus") or {}).get("tx_lost", 0) for n in (fsw, plant)),
                "hub_restarts": self._restart_report(fsw, plant),
                "hub_counts_lost": self._hub_counts_lost,
            },
            "bus_timing": bus_timing(s, hub_timing, fsw, plant),
            "wall_s": round(wall_s, 3),
            "startup_s": self._startup()[0],
            "startup_stages_s": self._startup()[1],
            "startup_fsw_s": fsw.get("startup_s", {}),
            "telemetry": fsw.get("telemetry"),
            "logs": {"fsw": fsw.get("log"), "plant": plant.get("log")},
            "artifacts": self._artifacts(),
        }
        (self.out / "summary.json").write_text(json.dumps(summary, indent=1))
        return summary

    def _metrics(self, lost: bool) -> dict:
        """The tracking metrics of the flight's joined logs, as the offline runs'."""
        from link.runtime.logstream import log_path

        if not (log_path(self.out, "plant").exists() and log_path(self.out, "fsw").exists()):
            return {}
        from tools.system.flight_log import flight_log_array
        from tools.system.metrics import compute_metrics

        log = flight_log_array(self.out)  # the metrics' layout, as the offline runs'
        return compute_metrics(log, lost=lost, duration_s=self.spec.duration_s) if len(log) else {}

    def _artifacts(self) -> dict:
        files = (
            ("can_log", "can.log"),
            ("plant_log", "plant.arrows"),
            ("fsw_log", "fsw.arrows"),
            ("tlog", "telemetry.tlog"),
            ("rrd", "flight.rrd"),
        )
        return {k: v for k, v in files if (self.out / v).exists()}

    def _note_helpers(self, fsw: dict) -> None:
        """The flight's own events about its helpers: a recorder killed, a system id shared."""
        rec = self.procs.get("record")
        if rec is not None and rec.returncode is not None and rec.returncode < 0:
            self.events.append(
                {
                    "t_s": None,
                    "kind": "recorder-died",
                    "text": f"the recorder died ({signal.Signals(-rec.returncode).name}): flight.rrd lacks "
                    "each entity's last chunk (up to tools.system.recorder.CHUNK_POINTS points) "
                    "and its footer; the logs are complete",
                }
            )
        tm = fsw.get("telemetry") or {}
        if tm.get("sysid_conflicts"):  # another vehicle or flight on our MAVLink system id
            self.events.append(
                {
                    "t_s": None,
                    "kind": "mavlink-sysid",
                    "text": f"another vehicle or flight used system id {tm.get('sysid')} "
                    f"({tm['sysid_conflicts']} times; telemetry.log): fly one with --sysid",
                }
            )

    def _startup(self) -> tuple[float | None, dict]:
        """Launch of `hmw run` to the first tick (the start epoch), and each stage's share:
        imports (the launcher's Python and modules), hub (process up, serving), nodes (plant
        and FSW: imports, compiled code, warm-up, connected), recorder, lead (START_LEAD_S)."""
        st = self.stages
        if "first_tick" not in st:
            return None, {}
        names = [n for n in ("launch", "imports", "hub", "nodes", "recorder", "first_tick") if n in st]
        parts = {
            ("lead" if b == "first_tick" else b): round(st[b] - st[a], 3) for a, b in zip(names, names[1:])
        }
        return round(st["first_tick"] - st["launch"], 3), parts

    def _stopped_cleanly(self, lost: bool) -> bool:
        """Stopped by the user (Ctrl-C, SIGTERM) with nothing else wrong: no process killed
        by a signal, the vehicle not lost."""
        user_stop = self.stopping or any(
            p.returncode == 0 for n, p in self.procs.items() if n in ("plant", "fsw")
        )
        died = any(
            p.returncode is not None and p.returncode < 0 and n in ("plant", "fsw")
            for n, p in self.procs.items()
        )
        return user_stop and not died and not lost

    def _restart_report(self, fsw: dict, plant: dict) -> list[dict]:
        """Per hub restart: when the new hub was ready, and when each node that lost the bus
        was back on it (None: it lost nothing), wall seconds after the old hub was stopped
        (the monotonic clock is system-wide)."""
        report = []
        for r in self.hub_restarts:
            t0 = r["stop_monotonic_s"]
            row = {
                "t_s": r["t_s"],
                "kind": r["kind"],
                "why": r["why"],
                "exit_code": r["exit_code"],
                "hub_ready_s": round(r["ready_monotonic_s"] - t0, 4) if r["ready_monotonic_s"] else None,
            }
            for name, node in (("fsw", fsw), ("plant", plant)):
                ups = [
                    up
                    for down, up in (node.get("bus") or {}).get("history_monotonic_s", [])
                    if up and up > t0
                ]
                row[f"{name}_back_s"] = round(min(ups) - t0, 4) if ups else None
            # resumed: the log is back (the hub), and so is every node that lost the bus; on
            # hmw_ipc a node may lose nothing (realtime: the nodes never needed the hub)
            backs = [b for b in (row["hub_ready_s"], row["fsw_back_s"], row["plant_back_s"]) if b is not None]
            row["resumed_s"] = max(backs) if row["hub_ready_s"] is not None else None
            report.append(row)
        return report


def standalone_summary(node: str, settings, wall_s: float) -> dict:
    """`hmw plant` / `hmw fsw` on its own: the summary `hmw run` prints (DIR/summary.json),
    from the node's record in its folder; the other node's parts are empty."""
    spec = FlightSpec(
        scenario=settings.scenario,
        case=settings.case,
        mode=settings.mode,
        rate_hz=settings.rate_hz,
        duration_s=settings.duration_s,
        out=settings.out,
        rerun="off",
        controller=getattr(settings, "controller", FlightSpec.controller),
        uncertainty=getattr(settings, "uncertainty", None),
    )
    return Flight(spec).collect(wall_s, standalone=node)


def bus_errors_text(spec: FlightSpec) -> str:
    """The bus's share of --inject (bus:ber, bus.<node>:busoff) as link.wire.bus_errors
    reads it ("" for none); HmwError when asked for without CAN's timing on hmw_ipc, or a
    forced bus-off outside lockstep (its instant is the bus's simulated time)."""
    from link.wire.bus_errors import spec_text

    faults = for_node(spec.inject, "bus")
    if faults and (not spec.bitrate or TOPOLOGY.interface != "hmw_ipc"):
        raise HmwError("--inject bus:ber / busoff: bus errors need CAN's timing (--bitrate, hmw_ipc)")
    if any(f.kind == "busoff" for f in faults) and spec.mode != "lockstep":
        raise HmwError("--inject bus.<node>:busoff: lockstep only (its instant is the bus's simulated time)")
    return spec_text(faults, spec.seed)


def write_bus_errors(text: str, channel: Path) -> None:
    """The channel's ``bus-errors`` file, which every member's bus model reads
    (link.wire.ipc_bus.bus_model); no errors: no file."""
    from link.wire.ipc_bus import ERRORS_FILE

    path = channel / ERRORS_FILE
    if not text:
        path.unlink(missing_ok=True)
        return
    channel.mkdir(parents=True, exist_ok=True, mode=0o700)
    path.write_text(text + "\n")


def write_bus_fd(data_bitrate: float, channel: Path) -> None:
    """The channel's ``bus-fd`` file (CAN FD: its data phase's bitrate), which every member
    reads (link.wire.ipc_bus.channel_fd); classic CAN: no file."""
    from link.wire.ipc_bus import FD_FILE

    path = channel / FD_FILE
    if not data_bitrate:
        path.unlink(missing_ok=True)
        return
    channel.mkdir(parents=True, exist_ok=True, mode=0o700)
    path.write_text(f"{data_bitrate!r}\n")


def bus_timing(spec: FlightSpec, hub_timing: dict | None, fsw: dict, plant: dict) -> dict | None:
    """summary.json bus_timing (with --bitrate): the bus model's schedule as the log tap
    computed it (per frame: latency from queued to its last bit, us), beside each frame's
    bounds by the analysis (best case: its bits with no stuffing, alone on the bus; worst
    case: Davis et al. 2007, link.wire.can_db.schedule), and what each node took (queued to
    handed over: in realtime the receiver's wake-up included)."""
    if not spec.bitrate:
        return None
    from link.wire.can_db import dbc_database, schedule

    fd = spec.fd_data_bitrate
    sch = schedule(
        spec.bitrate, bool(fd), fd or 5e6, lockstep=spec.mode == "lockstep", control_rate_hz=spec.rate_hz,
        dbc=spec.dbc,
    )
    dlc = {m.name: m.length for m in dbc_database(spec.dbc).messages}

    def best_s(n: int) -> float:  # its bits with no dynamic stuff bit, alone on the bus
        if not fd:
            return (47 + 8 * n) / spec.bitrate
        crc = 17 if n <= 16 else 21
        return (17 + 13) / spec.bitrate + (5 + 8 * n + 4 + crc + 1 + (4 + crc) // 4) / fd

    bounds = {
        r["name"]: {
            "best_us": round(best_s(dlc[r["name"]]) * 1e6, 3),
            "worst_us": round(r["response_s"] * 1e6, 3) if math.isfinite(r["response_s"]) else None,
            "deadline_us": round(r["deadline_s"] * 1e6, 3),
        }
        for r in sch["rows"]
    }
    took = {
        n: ((d.get("bus") or {}).get("bus") or {}).get("timing") or {}
        for n, d in (("fsw", fsw), ("plant", plant))
    }
    model = hub_timing or {}
    frames = {}
    for name, lat in model.get("latency_us", {}).items():
        frames[name] = {
            "model_us": lat,
            "analysis_us": bounds.get(name),
            **{
                f"{n}_took_us": t.get("taken_us", {}).get(name)
                for n, t in took.items()
                if t.get("taken_us", {}).get(name)
            },
        }
    return {
        "bitrate": spec.bitrate,
        "fd_data_bitrate": fd or None,
        "dbc": spec.dbc,
        "utilisation": model.get("utilisation"),
        "analysis_utilisation": round(sch["utilisation"], 4),
        "analysis_missing": sch["missing"],
        "frames": frames,
        "late_knowledge": {
            "hub": model.get("late_knowledge"),
            **{n: t.get("late_knowledge") for n, t in took.items()},
        },
        **({"errors": model["errors"]} if "errors" in model else {}),
    }


def _loop_summary(s, loop: dict, plant: dict, fsw: dict, completed: bool) -> dict:
    """The loop's timing part of summary.json: the loop of the table's rows (``loop``), the
    plant's, each rate group's CPU budget, the real-time factor."""
    loop_wall = plant.get("loop_wall_s") or 0.0
    return {
        "sched": _sched(loop.get("sched", {})),
        "sched_plant": _sched(plant.get("sched", {})),
        "ticks": loop.get("ticks", 0),
        "deadline_misses": loop.get("deadline_misses", 0),
        "overruns": loop.get("overruns", 0),
        "wake_lateness_us": loop.get("wake_lateness_us", {}),
        "tick_compute_us": loop.get("tick_compute_us", {}),
        # realtime: the sample's instant to the plant taking the command (a refused one is
        # counted in commands_stale); lockstep: the sample's arrival to the command's send
        "sensor_to_actuator_us": (
            plant.get("sensor_to_actuator_us", {})
            if s.mode == "realtime"
            else fsw.get("sensor_to_actuator_us", {})
        ),
        "sensor_to_command_us": fsw.get("sensor_to_actuator_us", {}),
        "plant_loop": {
            k: plant.get(k)
            for k in ("ticks", "deadline_misses", "overruns", "wake_lateness_us", "tick_compute_us")
        },
        # each rate group's CPU budget (link.runtime.executive.group_budget), per node
        "rate_groups": {"fsw": fsw.get("groups", {}), "plant": plant.get("groups", {})},
        "event_counts": {"fsw": fsw.get("event_counts"), "plant": plant.get("event_counts")},
        "real_time_factor": round(plant.get("periods", 0) / s.rate_hz / loop_wall, 3)
        if loop_wall and completed
        else 0.0,
        "flown_s": plant.get("periods", 0) / s.rate_hz,
    }


def _frames_summary(fsw: dict, plant: dict, hub: dict) -> dict:
    frames_fsw, frames_plant = fsw.get("frames", {}), plant.get("frames", {})
    invalid = sum(frames_fsw.get("invalid", {}).values()) + sum(frames_plant.get("invalid", {}).values())
    return {
        "tx": frames_fsw.get("tx", 0) + frames_plant.get("tx", 0),
        "rx": frames_fsw.get("rx", 0) + frames_plant.get("rx", 0),
        "dropped": frames_fsw.get("lost", 0) + frames_plant.get("lost", 0) + hub.get("dropped", 0),
        "invalid": invalid,
        "hub_routed": hub.get("frames", 0),
        "logged": hub.get("logged", 0),
        "reasons": {"fsw": _reasons(frames_fsw), "plant": _reasons(frames_plant)},
    }


def _reasons(frames: dict) -> dict:
    """A node's refused frames, by reason (link.wire.frames.RxTable.counts)."""
    return {
        **{k: frames.get("invalid", {}).get(k, 0) for k in ("checksum", "length", "range")},
        **{k: frames.get(k, 0) for k in ("lost", "repeats", "unknown", "backward")},
    }


def _sched(d: dict) -> dict:
    return {k: d.get(k) for k in ("policy", "priority", "cpus", "mlock")}


def _lockstep_progress(can_log: Path, rate_hz: float) -> float:
    """Simulated time reached, from the last line of the hub's log (flushed as it goes)."""
    try:
        with open(can_log, "rb") as f:
            f.seek(max(0, os.path.getsize(can_log) - 200))
            last = f.read().splitlines()[-1]
        return float(last.split(b")")[0].lstrip(b"("))
    except (OSError, IndexError, ValueError):
        return 0.0


def flight_log(out: Path):
    """A flight's two logs (``DIR/plant.arrows``, ``DIR/fsw.arrows``) joined per tick: a pyarrow
    Table with one named column per channel of the offline log layout
    (tools.system.schema.LOG_CHANNELS), units in the field metadata. Readable while the
    flight runs and after a kill: up to the last complete batch of each log (tools.system.flight_log)."""
    from tools.system.flight_log import flight_log as join

    return join(out)


SUMMARY_EVENTS = 6  # events named in the summary table; summary.json has them all
# events that say nothing went wrong; every other kind (failsafe, faults injected or found,
# refusals, silences, slips...) leads the summary as a problem
ROUTINE_EVENTS = frozenset(
    {"mode", "recovered", "law-ok", "param-set", "bus-up", "fsw-back", "stopped", "stop"}
)


def _injected(e: dict) -> bool:
    return e["text"].startswith("injected ")


def merge_events(by_node: dict[str, list[dict]]) -> list[dict]:
    """Every node's events with its name, in causal order: by time, an injected fault before
    what it caused at the same instant (then the nodes' own order); events without a time
    (the launcher's stop, start failures) last."""
    tagged = [
        {"t_s": e["t_s"], "node": node, "kind": e["kind"], "text": e["text"]}
        for node, events in by_node.items()
        for e in events
    ]
    timed = sorted((e for e in tagged if e["t_s"] is not None), key=lambda e: (e["t_s"], not _injected(e)))
    return timed + [e for e in tagged if e["t_s"] is None]


def failsafe_of(events: list[dict]) -> dict | None:
    """The first time the FSW entered FAILSAFE, why, and when it recovered from it (None: it
    did not); None if it never entered it."""
    fsw = [e for e in events if e["node"] == "fsw"]
    i = next((i for i, e in enumerate(fsw) if e["kind"] == "failsafe"), None)
    if i is None:
        return None
    back = next((e["t_s"] for e in fsw[i + 1:] if e["kind"] == "recovered"), None)
    return {"t_s": fsw[i]["t_s"], "text": fsw[i]["text"], "recovered_t_s": back}


def _failsafe_text(fs: dict) -> str:
    back = fs.get("recovered_t_s")
    span = f"{fs['t_s']:g}-{back:g} s (recovered)" if back is not None else f"from {fs['t_s']:g} s"
    return f"; FAILSAFE {span}: {fs['text']}"


def collapse_events(events: list[dict]) -> list[str]:
    """The summary table's events: consecutive ones of one kind at one instant in one item
    (``mode @0s (plant, fsw): standby, run``), each with its node and kind."""
    items: list[tuple] = []
    for e in events:
        if items and items[-1][0] == (e["kind"], e["t_s"]):
            nodes, texts = items[-1][1], items[-1][2]
            nodes.append(e["node"]) if e["node"] not in nodes else None
            texts.append(e["text"]) if e["text"] not in texts else None
        else:
            items.append(((e["kind"], e["t_s"]), [e["node"]], [e["text"]]))
    when = lambda t: f" @{t:g}s" if t is not None else ""  # noqa: E731
    return [
        f"{', '.join(nodes)} {kind}{when(t)}" + (f": {', '.join(texts)}" if kind == "mode" else "")
        for (kind, t), nodes, texts in items
    ]


def _problem(e: dict) -> str:
    text = e["text"] if len(e["text"]) <= 70 else e["text"][:67] + "..."
    return f"{e['node']} {e['kind']}" + (f" @{e['t_s']:g}s" if e["t_s"] is not None else "") + f" ({text})"


def _more(n: int) -> str:
    if n == 0:
        return "none"
    return f" (+{n - SUMMARY_EVENTS} more: summary.json)" if n > SUMMARY_EVENTS else ""


def _budget_line(groups: dict) -> str:
    """A node's rate groups in one line: each one's mean share of its period (divider /
    rate), then its p99 / max compute in us; "all" is the sum of the groups' shares."""
    pct = lambda v: "-" if v is None else f"{100 * v:.1f}%"  # noqa: E731
    us = lambda v: "-" if v is None else f"{v:.0f}"  # noqa: E731
    total = sum(g["share"]["mean"] or 0.0 for g in groups.values())
    return (
        ", ".join(
            f"{name} {pct(g['share']['mean'])} {us(g['compute_us']['p99'])}/{us(g['compute_us']['max'])}"
            for name, g in groups.items()
        )
        + f"; all {pct(total)} (share of period, p99/max us)"
    )


def _campaign_run(dispersion: dict | None) -> dict | None:
    """The campaign and run a re-flown campaign run came from (its dispersion file), else None."""
    if not dispersion or "run" not in dispersion:
        return None
    return {"campaign": dispersion.get("campaign"), "run": dispersion["run"]}


def _flight_line(summary: dict) -> str:
    law = f"{summary['controller']} ({summary['law']} law)"
    timing = f"{summary['mode']} at {summary['rate_hz']:g} Hz"
    c = summary.get("campaign_run")
    if c:  # its scenario case is only where the file settings came from
        return f"campaign run {c['run']} of {c['campaign']} (its dispersions), {law}, {timing}"
    return (
        f"scenario {summary['scenario']} ({summary['case_name']}), {law}, "
        f"u = {summary['uncertainty']:+g}, {timing}"
    )


def _fmt(v, spec: str) -> str:
    return format(v, spec) if isinstance(v, (int, float)) and not isinstance(v, bool) else "-"


def _outcome_rows(summary: dict) -> list[tuple[str, str]]:
    return [
        ("flight", _flight_line(summary)),
        (
            "result",
            (
                (
                    f"stopped after {summary['flown_s']:.1f} sim s (flight until stopped)"
                    if summary.get("reason") == "stopped"
                    else "completed"
                )
                if summary["completed"]
                else f"NOT COMPLETED: {summary.get('reason')}"
            )
            + (_failsafe_text(fs) if (fs := summary.get("failsafe")) else ""),
        ),
        *(
            [("went wrong", "; ".join(_problem(e) for e in problems[:SUMMARY_EVENTS]) + _more(len(problems)))]
            if (problems := summary.get("problems"))
            else []
        ),
        (
            "logs",
            ", ".join(
                f"{n} {v['rows']} rows, {v['bytes'] / 1e6:.1f} MB"
                + (f", {v['rows_lost']} lost" if v.get("rows_lost") else "")
                for n, v in summary["logs"].items()
                if v
            )
            or "-",
        ),
    ]


def _tracking_rows(summary: dict) -> list[tuple[str, str]]:
    m = summary["metrics"]
    return [
        (
            "tracking",
            f"rms {_fmt(m.get('rms_err_deg'), '.4f')} deg, max {_fmt(m.get('max_abs_err_deg'), '.4f')} deg, "
            f"settle {_fmt(m.get('settle_s'), '.3f')} s",
        ),
        (
            "elevator",
            f"travel {_fmt(m.get('elev_tv_deg_per_s'), '.1f')} deg/s (total variation: degrees moved per "
            f"second, t >= 1 s), max {_fmt(m.get('max_abs_elev_deg'), '.2f')} deg",
        ),
    ]


def _timing_rows(summary: dict) -> list[tuple[str, str]]:
    lat, comp, s2a = summary["wake_lateness_us"], summary["tick_compute_us"], summary["sensor_to_actuator_us"]
    return [
        (
            "ticks",
            f"{summary['ticks']}, deadline misses {summary['deadline_misses']}, overruns "
            f"{summary['overruns']}"
            f"; plant: deadline misses {summary.get('plant_loop', {}).get('deadline_misses')}",
        ),
        (
            "wake-up late",
            f"p50 {_fmt(lat.get('p50'), '.1f')}, p99 {_fmt(lat.get('p99'), '.1f')}, "
            f"p99.9 {_fmt(lat.get('p999'), '.1f')}, max {_fmt(lat.get('max'), '.1f')} us",
        ),
        (
            "tick compute",
            f"p50 {_fmt(comp.get('p50'), '.1f')}, p99 {_fmt(comp.get('p99'), '.1f')}, "
            f"max {_fmt(comp.get('max'), '.1f')} us",
        ),
        *(
            (f"cpu {node}", _budget_line(groups))
            for node, groups in summary.get("rate_groups", {}).items()
            if groups
        ),
        (
            "sensor->act",
            f"p50 {_fmt(s2a.get('p50'), '.1f')}, p99 {_fmt(s2a.get('p99'), '.1f')}, "
            f"max {_fmt(s2a.get('max'), '.1f')} us"
            + (
                f"; {summary.get('commands_stale', 0)} commands refused as older than "
                f"{_fmt(summary.get('command_max_age_us'), '.0f')} us, {summary.get('commands_late', 0)} late"
                if summary["mode"] == "realtime"
                else ""
            ),
        ),
    ]


def _link_rows(summary: dict) -> list[tuple[str, str]]:
    return [
        ("frames", ", ".join(f"{k} {v}" for k, v in summary["frames"].items() if k != "reasons")),
        *(
            [
                (
                    "hub",
                    "; ".join(
                        f"{r['kind']} @{r['t_s']:g}s, flight and log resumed after "
                        f"{_fmt(r['resumed_s'], '.3f')} s"
                        for r in summary["bus"]["hub_restarts"]
                    )
                    + f"; {summary['bus']['tx_lost_bus_down']} frames not sent while down",
                )
            ]
            if summary["bus"]["hub_restarts"]
            else []
        ),
    ]


def _process_rows(summary: dict, verbose: bool) -> list[tuple[str, str]]:
    return [
        (
            "start-up",
            (
                f"{summary['startup_s']:.2f} s from launch to the first tick"
                + (
                    " ("
                    + ", ".join(f"{k} {v:.2f}" for k, v in summary["startup_stages_s"].items())
                    + " s; fsw: "
                    + ", ".join(f"{k} {v:.2f}" for k, v in summary.get("startup_fsw_s", {}).items())
                    + " s)"
                    if verbose
                    else ""
                )
            )
            if summary.get("startup_s") is not None
            else "-",
        ),
        (
            "real time",
            f"factor {summary['real_time_factor']:.2f} (sim s per wall s); "
            f"{summary['sched']['policy']} on cpus {summary['sched']['cpus']}",
        ),
        (
            "events",
            "; ".join(items[:SUMMARY_EVENTS]) + _more(len(items))
            if (items := collapse_events([e for e in summary["events"] if e["kind"] in ROUTINE_EVENTS]))
            else "none",
        ),
    ]


def print_summary(summary: dict, out: Path, verbose: bool = False) -> None:
    rows = [
        *_outcome_rows(summary),
        *_tracking_rows(summary),
        *_timing_rows(summary),
        *_link_rows(summary),
        *_process_rows(summary, verbose),
        ("output", str(out)),
    ]
    width = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"{k:>{width}}  {v}")
