"""The flight recorder (`hmw record`, started by `hmw run`): both nodes' per-tick logs,
read from their shared-memory rings (link.runtime.ring), into one Rerun recording.

Rerun never runs in a node's process: the FSW and the plant only write a row per tick
into preallocated shared memory, and this process sends the new rows every 200 ms with
`send_columns` (one call per entity, with the `sim_time`, `tick` and `wall_time`
timelines). The recording carries a default blueprint laid out like the paper's figures.
On SIGTERM (or when both nodes are done) it sends what is left and closes the recording,
so the file is complete even when the flight was interrupted.

Size budget: the entities of the paper's tracking figures (alpha, its error, the elevator:
FULL_RATE) go at every tick; every other entity at one point per DECIMATE ticks (100 Hz at
1 kHz), the timing ones as the worst value of those ticks, so a spike is never hidden.
The full-rate data of every channel is in the logs (DIR/fsw.arrows, DIR/plant.arrows).

Memory: a file sink keeps an index entry per chunk for the .rrd footer, in memory until the
file is closed (rerun's file sink, `write_footer`: about 260 bytes a chunk measured), and
every send_columns call is a chunk. Saving, the recorder therefore holds each entity's points
in a preallocated buffer of CHUNK_POINTS (touched at start) and sends the buffer as one chunk
when it is full: 30 s of flight for the FULL_RATE entities, 300 s for the decimated ones,
about 1 000 chunks per flown hour (5 900 with one chunk per entity every 20 s, 600 000 at
one per entity every 200 ms), and the recorder's memory does not depend on how far behind
it reads. It reads the rings every FLUSH_S, so a ring never laps it. On SIGTERM it sends
the partly filled buffers; a SIGKILL loses them (up to one chunk per entity; the logs have
every row). Streaming to a viewer (spawn, connect) it sends every FLUSH_S, as the rows come.
The small blocks each read allocates and frees leave holes in glibc's heap that it keeps:
after sending, the recorder gives the free pages back (link.runtime.rt.release_free_heap,
at most every RELEASE_S). Rerun's own side (its Rust code: the chunks, their encoding, the
file sink) allocates with the mimalloc linked into rerun-sdk (v3.1.5 in rerun 0.41), whose
delayed purge of freed pages does not run here: its freed pages stayed resident, +11 MB per
simulated hour in this process, more with larger chunks. The recorder imports rerun with
mimalloc purging at once (import_rerun: MIMALLOC_PURGE_DELAY=0, read when the library
loads); docs/performance.md "Long flights" has the measurements.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from pathlib import Path

import numpy as np

from flightsw import schema as fsw_app
from flightsw.onboard_model import lumped_disturbances
from link.model.vehicle import load_vehicle, vehicle_record
from link.runtime.ring import Ring, ring_name
from plant_sim import dynamics as dyn
from plant_sim import schema as plant_app
from tools.system.recorder_settings import RecorderSettings

APPLICATION_ID = "hmw_flight"
FLUSH_S = 0.2  # seconds between reads of the rings (they hold 60 s: link.runtime.logstream.RING_SECONDS)
RELEASE_S = 5.0               # at most this often, after chunks were sent: glibc's free heap pages returned
CHUNK_POINTS = 30_000         # saving: points per chunk of each entity (30 s at 1 kHz, 300 s decimated)
DECIMATE = 10                 # ticks per point of the entities not in FULL_RATE
FULL_RATE = ("alpha/measured_deg", "alpha/reference_deg", "alpha/truth_deg", "error/alpha_deg",
             "elevator/command_deg", "elevator/position_deg")
PEAK = ("timing/",)           # decimated as the worst of the DECIMATE ticks
DEG = 180.0 / math.pi
# rerun's allocator (mimalloc) as the recorder loads it: freed pages returned at once (a user's setting kept)
RERUN_ALLOCATOR_ENV = {"MIMALLOC_PURGE_DELAY": "0"}

# entity -> (node, column or function of the joined rows)
FSW_SERIES = {
    "alpha/measured_deg": lambda f, p: f[:, fsw_app.F_ALPHA] * DEG,
    "alpha/reference_deg": lambda f, p: f[:, fsw_app.F_ALPHA_REF] * DEG,
    "elevator/command_deg": lambda f, p: f[:, fsw_app.F_DELTA_CMD] * DEG,
    "d_alpha/estimate_rad_s": lambda f, p: f[:, fsw_app.F_DA_HAT],
    "d_omega/estimate_rad_s2": lambda f, p: f[:, fsw_app.F_DW_HAT],
    "control/omega_zc_virtual_rad_s": lambda f, p: f[:, fsw_app.F_WZC],
    "control/omega_zd_filter_rad_s": lambda f, p: f[:, fsw_app.F_WZD],
    "control/fault": lambda f, p: f[:, fsw_app.F_FAULT],
    "fsw/mode": lambda f, p: f[:, fsw_app.F_MODE],
    "wings/chi_command": lambda f, p: f[:, fsw_app.F_CHI_CMD],
    "timing/wake_lateness_us": lambda f, p: f[:, fsw_app.F_LATE],
    "timing/tick_compute_us": lambda f, p: f[:, fsw_app.F_COMPUTE],
    "timing/sensor_to_actuator_us": lambda f, p: f[:, fsw_app.F_S2A],
    "frames/rx": lambda f, p: f[:, fsw_app.F_RX],
    "frames/rejected": lambda f, p: f[:, fsw_app.F_REJECTED],
    "law/elevator_effectiveness": lambda f, p: f[:, fsw_app.F_THETA_HAT],    # F9, share of the model's
    "law/planner_on": lambda f, p: f[:, fsw_app.F_PLANNER],                  # F10
}
_X, _AUX = plant_app.TR_X, plant_app.TR_AUX
PLANT_SERIES = {
    "alpha/truth_deg": lambda p: p[:, _X + dyn.IALPHA] * DEG,
    "alpha/sensor_raw_deg": lambda p: p[:, plant_app.TR_RAW] * DEG,     # before quantization
    "alpha/sensor_sent_deg": lambda p: p[:, plant_app.TR_SENT] * DEG,   # as put on the bus
    "truth/omega_z_deg_s": lambda p: p[:, _X + dyn.IOMEGA] * DEG,
    "truth/theta_deg": lambda p: p[:, _X + dyn.ITHETA] * DEG,
    "truth/v_m_s": lambda p: p[:, _X + dyn.IV],
    "elevator/position_deg": lambda p: p[:, _X + dyn.IDELTA] * DEG,
    "wings/chi_left": lambda p: p[:, _X + dyn.ICHI1],
    "wings/chi_right": lambda p: p[:, _X + dyn.ICHI2],
    "forces/F_Sx_N": lambda p: p[:, _AUX + dyn.A_FSX],
    "forces/F_Sy_N": lambda p: p[:, _AUX + dyn.A_FSY],
    "moments/M_SG_Nm": lambda p: p[:, _AUX + dyn.A_MSG],
    "moments/M_SD_Nm": lambda p: p[:, _AUX + dyn.A_MSD],
    "disturbance/d_alpha_injected_rad_s": lambda p: p[:, _AUX + dyn.A_DALPHA],
    "disturbance/d_omega_injected_rad_s2": lambda p: p[:, _AUX + dyn.A_DOMEGA],
}
JOINED_SERIES = ("error/alpha_deg", "d_alpha/true_rad_s", "d_omega/true_rad_s2")


# the lines' colours: within a view no two alike (measured, sent, raw and true alpha; the
# disturbances' true, estimated and injected parts), the same part the same colour across views
BLUE, GREEN, ORANGE, RED, GREY, PURPLE = ((31, 119, 180), (44, 160, 44), (255, 127, 14), (214, 39, 40),
                                          (127, 127, 127), (148, 103, 189))
SERIES_COLORS = {
    "alpha/measured_deg": BLUE,
    "alpha/reference_deg": GREY,
    "alpha/truth_deg": GREEN,
    "alpha/sensor_raw_deg": ORANGE,
    "alpha/sensor_sent_deg": RED,
    "elevator/command_deg": BLUE,
    "elevator/position_deg": GREEN,
    "d_alpha/estimate_rad_s": BLUE,
    "d_alpha/true_rad_s": GREEN,
    "disturbance/d_alpha_injected_rad_s": GREY,
    "d_omega/estimate_rad_s2": BLUE,
    "d_omega/true_rad_s2": GREEN,
    "disturbance/d_omega_injected_rad_s2": GREY,
    "wings/chi_command": GREY,
    "wings/chi_left": BLUE,
    "wings/chi_right": ORANGE,
    "forces/F_Sx_N": BLUE,
    "forces/F_Sy_N": ORANGE,
    "moments/M_SG_Nm": BLUE,
    "moments/M_SD_Nm": ORANGE,
    "timing/wake_lateness_us": BLUE,
    "timing/tick_compute_us": ORANGE,
    "timing/sensor_to_actuator_us": PURPLE,
    "law/elevator_effectiveness": BLUE,
    "law/planner_on": ORANGE,
}


def import_rerun():
    """The rerun module, loaded with RERUN_ALLOCATOR_ENV (unless the environment sets those
    variables already); the environment is restored once it is loaded, so the processes this
    one starts (a spawned viewer) keep mimalloc's defaults. mimalloc reads its options when
    the library loads: in a process that imported rerun before, this changes nothing."""
    saved = {k: os.environ.get(k) for k in RERUN_ALLOCATOR_ENV}
    for k, v in RERUN_ALLOCATOR_ENV.items():
        os.environ.setdefault(k, v)
    try:
        import rerun
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
    return rerun


def blueprint():
    import rerun.blueprint as rrb

    ts = lambda name, *paths: rrb.TimeSeriesView(name=name, contents=[f"+ /{p}/**" for p in paths])  # noqa: E731
    return rrb.Blueprint(
        rrb.Grid(
            ts("alpha against alpha_ref (Fig. 3)", "alpha"),
            ts("tracking error (Fig. 4)", "error"),
            ts("elevator (Fig. 5)", "elevator"),
            ts("d_alpha against its estimate (Fig. 6)", "d_alpha"),
            ts("d_omega against its estimate (Fig. 7)", "d_omega"),
            rrb.TimeSeriesView(
                name="chi of each wing (0 stowed, 1 spread)",
                contents=["+ /wings/**"],
                axis_y=rrb.ScalarAxis(range=(-0.05, 1.05)),
            ),  # a constant chi is no 0.9999..1 zoom
            ts("moving-wing forces F_Sx, F_Sy (N)", "forces"),
            ts("moving-wing moments M_SG, M_SD (N m)", "moments"),
            ts("timing", "timing"),
            rrb.TimeSeriesView(
                name="flight law: elevator effectiveness estimate (F9), planner on (F10)",
                contents=["+ /law/**"],
                axis_y=rrb.ScalarAxis(range=(-0.05, 1.7)),
            ),
        ),
        rrb.TimePanel(state="collapsed", timeline="sim_time"),  # plots read against time in seconds
        collapse_panels=False,
    )


class PendingPoints:
    """One entity's points not sent yet, in preallocated arrays: ``tick``, ``sim_time`` (s),
    ``wall_time`` (s since the epoch, FSW entities only) and the value. ``add`` calls ``send``
    with the filled part each time the buffer fills, so a chunk holds ``capacity`` points."""

    def __init__(self, entity: str, capacity: int, wall: bool):
        self.entity = entity
        self.capacity = capacity
        # filled now, so every page is resident from the start: the recorder's memory is flat
        self.ticks = np.full(capacity, -1, dtype=np.int64)
        self.t = np.full(capacity, np.nan)
        self.values = np.full(capacity, np.nan)
        self.wall = np.full(capacity, np.nan) if wall else None
        self.n = 0

    def add(self, ticks, t, values, wall, send) -> None:
        i = 0
        while i < len(ticks):
            k = min(self.capacity - self.n, len(ticks) - i)
            a, b = self.n, self.n + k
            self.ticks[a:b], self.t[a:b], self.values[a:b] = ticks[i:i + k], t[i:i + k], values[i:i + k]
            if self.wall is not None:
                self.wall[a:b] = wall[i:i + k]
            self.n = b
            i += k
            if self.n == self.capacity:
                self.drain(send)

    def drain(self, send) -> None:
        """``send`` the points held (copies: the recording stream encodes them later), then empty."""
        if self.n:
            n = self.n
            send(self.entity, self.ticks[:n].copy(), self.t[:n].copy(), self.values[:n].copy(),
                 self.wall[:n].copy() if self.wall is not None else None)
            self.n = 0


class Recorder:
    def __init__(self, out: Path, mode: str, url: str | None = None):
        rr = import_rerun()
        self.rr = rr
        self.out = out
        self.mode = mode
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"hmw-{out.resolve().name}")
        bp = blueprint()
        if mode == "save":
            self.rec.save(out / "flight.rrd", default_blueprint=bp)
        elif mode == "spawn":        # the venv's viewer on 127.0.0.1, and the file as with save
            from tools.system.viewer import spawn_viewer

            pid, viewer_url = spawn_viewer(out / "viewer.log")
            (out / "viewer.json").write_text(json.dumps({"pid": pid, "url": viewer_url}))
            print(
                f"hmw record: streaming to the viewer at {viewer_url} (pid {pid}) and to "
                f"{out / 'flight.rrd'}",
                flush=True,
            )
            self.rec.set_sinks(
                rr.GrpcSink(viewer_url), rr.FileSink(str(out / "flight.rrd")), default_blueprint=bp
            )
        elif mode == "connect":
            self.rec.connect_grpc(url, default_blueprint=bp)
        for entity, color in SERIES_COLORS.items():  # static: each line's colour and legend name
            self.rec.log(
                entity, rr.SeriesLines(colors=[color], names=[entity.rsplit("/", 1)[1]]), static=True
            )
        self.rings: dict[str, Ring | None] = {"fsw": None, "plant": None}
        self.sent = {"fsw": 0, "plant": 0, "joined": 0}
        self.lost = {"fsw": 0, "plant": 0}      # rows the rings overwrote before they were sent
        self.veh = vehicle_record(load_vehicle())[0]
        self.stop_requested = False
        self.chunks = 0                          # send_columns calls: chunks in the recording
        self.pending = {e: PendingPoints(e, CHUNK_POINTS, wall=e in FSW_SERIES)
                        for e in (*FSW_SERIES, *PLANT_SERIES, *JOINED_SERIES)}

    def _attach(self) -> None:
        for node in self.rings:
            if self.rings[node] is None:
                try:
                    self.rings[node] = Ring.attach(ring_name(self.out, node))
                except (FileNotFoundError, ValueError):   # not there yet, or being created by its node
                    pass

    def _add(self, entity: str, ticks: np.ndarray, t: np.ndarray, values: np.ndarray, wall=None) -> None:
        if entity not in FULL_RATE:
            ticks, t, values, wall = _decimate(entity, ticks, t, values, wall)
        self.pending[entity].add(ticks, t, values, wall, self._send)

    def _send(self, entity: str, ticks: np.ndarray, t: np.ndarray, values: np.ndarray, wall) -> None:
        rr = self.rr
        self.chunks += 1
        idx = [rr.TimeColumn("tick", sequence=ticks), rr.TimeColumn("sim_time", duration=t)]
        if wall is not None:
            idx.append(rr.TimeColumn("wall_time", timestamp=wall))
        rr.send_columns(entity, indexes=idx, columns=rr.Scalars.columns(scalars=values), recording=self.rec)

    def flush(self, last: bool = False) -> None:
        """Take the rows published since the last call into the entities' pending points
        (a full buffer is sent as a chunk); until the ``last`` call, only up to a multiple of
        DECIMATE rows, so a decimation window never spans two calls. Streaming, or on the
        ``last`` call, every pending point is sent."""
        self._attach()
        fsw, plant = self.rings["fsw"], self.rings["plant"]
        def upto(n: int) -> int:
            return n if last else n - n % DECIMATE

        if fsw is not None:
            n = upto(fsw.published)
            lo = self.sent["fsw"]
            if n > lo:
                lo, f = fsw.read(lo, n)
                self.lost["fsw"] += lo - self.sent["fsw"]
                f = f[np.isfinite(f[:, fsw_app.F_TICK])]          # a missed deadline leaves its row empty
                ticks, t, wall = f[:, fsw_app.F_TICK], f[:, fsw_app.F_T], f[:, fsw_app.F_WALL]
                if len(f):
                    for entity, fn in FSW_SERIES.items():
                        self._add(entity, ticks, t, fn(f, None), wall)
                self.sent["fsw"] = n
        if plant is not None:
            n = upto(plant.published)
            lo = self.sent["plant"]
            if n > lo:
                lo, p = plant.read(lo, n)
                self.lost["plant"] += lo - self.sent["plant"]
                ticks = np.arange(lo, n)
                t = p[:, plant_app.TR_T]
                for entity, fn in PLANT_SERIES.items():
                    self._add(entity, ticks, t, fn(p))
                self.sent["plant"] = n
        if fsw is not None and plant is not None:       # what needs both: error, true d
            n = min(self.sent["fsw"], self.sent["plant"])
            lo = self.sent["joined"]
            if n > lo:
                lo_f, f = fsw.read(lo, n)
                lo_p, p = plant.read(lo, n)
                lo = max(lo_f, lo_p)
                f, p = f[lo - lo_f:], p[lo - lo_p:]
                ok = np.isfinite(p[:, plant_app.TR_DX + dyn.IALPHA]) & np.isfinite(f[:, fsw_app.F_ALPHA_REF])
                ticks = np.arange(lo, n)[ok]
                t = p[ok, plant_app.TR_T]
                err = (p[ok, _X + dyn.IALPHA] - f[ok, fsw_app.F_ALPHA_REF]) * DEG
                if len(ticks):
                    self._add("error/alpha_deg", ticks, t, err)
                    dec = ticks % DECIMATE == 0          # decimated entities: the model on their rows only
                    da, dw = self._true_disturbances(p[ok][dec])
                    self._add("d_alpha/true_rad_s", ticks[dec], t[dec], da)
                    self._add("d_omega/true_rad_s2", ticks[dec], t[dec], dw)
                self.sent["joined"] = n
        if last or self.mode != "save":
            for points in self.pending.values():
                points.drain(self._send)

    def _true_disturbances(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The lumped disturbances as the observers see them
        (flightsw.onboard_model.lumped_disturbances, as the flight log's writer has them)."""
        da = np.empty(len(p))
        dw = np.empty(len(p))
        for i, row in enumerate(p):
            x = row[_X:_X + 8]
            dx = row[plant_app.TR_DX:plant_app.TR_DX + 8]
            delta = row[_AUX + dyn.A_DELTA]
            da[i], dw[i] = lumped_disturbances(
                self.veh, x[dyn.IV], x[dyn.IALPHA], x[dyn.ITHETA], x[dyn.IOMEGA], delta, x[dyn.ICHI1],
                x[dyn.ICHI2], dx[dyn.IALPHA], dx[dyn.IOMEGA],
            )
        return da, dw

    def run(self) -> None:
        from link.runtime.rt import release_free_heap

        released = self.chunks
        t_release = time.monotonic()
        while not self.stop_requested:
            self.flush()
            now = time.monotonic()
            if self.chunks != released and now - t_release >= RELEASE_S:
                release_free_heap()                 # what sending the chunks freed
                released, t_release = self.chunks, now
            time.sleep(FLUSH_S)
        self.flush(last=True)
        for ring in self.rings.values():
            if ring is not None:
                ring.close()
        self.rec.flush()
        self.rec.disconnect()


def _decimate(entity: str, ticks, t, values, wall):
    """One point per DECIMATE ticks: the first of each window, or for PEAK entities the
    window's worst value (at its first tick)."""
    window = (ticks // DECIMATE).astype(np.int64)
    starts = np.flatnonzero(np.r_[True, window[1:] != window[:-1]]) if len(window) else window
    if entity.startswith(PEAK):
        values = np.fmax.reduceat(values, starts) if len(starts) else values[:0]
    else:
        starts = starts[ticks[starts] % DECIMATE == 0]
        values = values[starts]
    return ticks[starts], t[starts], values, (wall[starts] if wall is not None else None)


def main(settings: RecorderSettings) -> int:
    from link.runtime.rt import back_to_base_nice, return_large_allocations

    out, mode, ready_file = settings.out, settings.mode, settings.ready_file

    return_large_allocations()
    os.environ.setdefault("RERUN_FLUSH_NUM_BYTES", str(1 << 20))
    rec = Recorder(out, mode, settings.url)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: setattr(rec, "stop_requested", True))
    if ready_file is not None:
        ready_file.write_text("{}")
    back_to_base_nice()  # started before others (the first tick waits for it); now in the background
    rec.run()
    print(f"hmw record: {rec.sent['fsw']} FSW rows, {rec.sent['plant']} plant rows"
          + (f", {rec.lost} rows the rings overwrote first" if any(rec.lost.values()) else "")
          + (f" -> {out / 'flight.rrd'}" if mode in ("save", "spawn") else ""), flush=True)
    return 0
