"""The flight recording: both nodes' traces in one Rerun recording, read back."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from flightsw.schema import F_COMPUTE
from link.runtime.logstream import log_path, read_array
from tools.system.flight import Flight, FlightSpec
from tools.system.recorder import DECIMATE, FSW_SERIES, FULL_RATE, JOINED_SERIES, PLANT_SERIES

DURATION = 3.0


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    s = Flight(FlightSpec(out=out, duration_s=DURATION, quiet=True, fsw={"mavlink": "off"})).fly()
    return out, s


def _read(path: Path) -> dict[str, dict]:
    """entity -> {"tick": array, "value": array}, from the recording's chunks."""
    out: dict[str, dict] = {}
    for chunk in rr.chunk.RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        if "Scalars:scalars" not in batch.schema.names:
            continue
        e = out.setdefault(chunk.entity_path, {"tick": [], "value": []})
        e["tick"].extend(batch.column("tick").to_pylist())
        e["value"].extend(v[0] for v in batch.column("Scalars:scalars").to_pylist())
    return {
        k: {"tick": np.array(v["tick"]), "value": np.array(v["value"], dtype=float)} for k, v in out.items()
    }


def test_recording_holds_each_entity_at_its_rate(flight):
    """FULL_RATE entities at every tick; the others one point per DECIMATE ticks."""
    out, s = flight
    assert s["completed"] and s["artifacts"]["rrd"] == "flight.rrd"
    data = _read(out / "flight.rrd")
    n = int(DURATION * 1000) + 1
    for entity in list(FSW_SERIES) + list(PLANT_SERIES) + list(JOINED_SERIES):
        ticks = np.sort(data[f"/{entity}"]["tick"])
        last = n - 1 if entity in JOINED_SERIES else n         # the last sample has no flown period
        want = np.arange(last) if entity in FULL_RATE else np.arange(0, last, DECIMATE)
        assert np.array_equal(ticks, want), entity


def test_decimated_timing_keeps_the_worst_tick(flight):
    """A timing entity's point is the worst of its DECIMATE ticks in the full-rate log."""
    out, _ = flight
    data = _read(out / "flight.rrd")["/timing/tick_compute_us"]
    fsw = read_array(log_path(out, "fsw"))
    full = fsw[:, F_COMPUTE]
    order = np.argsort(data["tick"])
    ticks, values = data["tick"][order], data["value"][order]
    want = [np.nanmax(full[k:k + DECIMATE]) for k in ticks]
    assert np.allclose(values, want)
    assert values.max() == pytest.approx(np.nanmax(full))


def test_recording_agrees_with_the_summary(flight):
    out, s = flight
    data = _read(out / "flight.rrd")
    err = data["/error/alpha_deg"]
    late = err["tick"] >= 1000                                  # the metrics start at t = 1 s
    assert np.max(np.abs(err["value"][late])) == pytest.approx(s["metrics"]["max_abs_err_deg"], rel=1e-9)
    assert np.max(np.abs(data["/elevator/position_deg"]["value"])) == pytest.approx(
        s["metrics"]["max_abs_elev_deg"], rel=1e-6)


def test_recording_verifies_and_carries_a_blueprint(flight):
    out, _ = flight
    rerun = Path(sys.executable).with_name("rerun")
    r = subprocess.run([str(rerun), "rrd", "verify", str(out / "flight.rrd")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    blueprints = rr.chunk.RrdReader(str(out / "flight.rrd")).blueprints()
    assert [b.application_id for b in blueprints] == ["hmw_flight"]


@pytest.mark.skipif(not Path("/usr/bin/chromium").exists(),
                    reason="needs Debian's chromium (apt-get install chromium; see README)")
def test_the_web_viewer_shows_the_blueprint_in_chromium(flight, tmp_path):
    """The recording served by `hmw view --web`'s server, in headless Chromium: the viewer
    runs without crashing and its active blueprint has every view of ours."""
    from tools.studies.browser_check import _views, check
    from tools.system.recorder import blueprint

    out, s = flight
    r = check(out, tmp_path / "viewer.png", timeout_s=240.0)
    assert {v.name for v in _views(blueprint())} <= set(r["views"])
    png = (tmp_path / "viewer.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 50_000      # a page with plots, not a blank one


def test_bench_reports_recording_and_log_size_per_simulated_minute(flight):
    from tools.studies.bench import _sizes

    out, s = flight
    rows = {r["name"]: r for r in _sizes(out)}
    minutes = s["flown_s"] / 60.0
    rec = rows["recording_mb_per_sim_min"]
    assert rec["project"] == pytest.approx((out / "flight.rrd").stat().st_size / 1e6 / minutes)
    for node in ("fsw", "plant"):
        r = rows[f"log_{node}_mb_per_sim_min"]
        assert r["project"] == pytest.approx(log_path(out, node).stat().st_size / 1e6 / minutes)
        assert 0 < r["ratio"] < 1.0  # zstd: smaller than the raw float64 rows
    assert rec["reference"] == pytest.approx(
        sum(rows[f"log_{n}_mb_per_sim_min"]["project"] for n in ("fsw", "plant"))
    )


def _feed(out: Path, ticks: int, step: int, chunk_points: int, monkeypatch) -> tuple[dict, int]:
    """A Recorder in this process over two rings filled with ``ticks`` rows, ``step`` rows
    between its reads; returns what flight.rrd holds and the chunks sent."""
    import tools.system.recorder as recorder
    from tools.studies.recorder_memory import finish, node_rings, publish, synthetic_rows

    monkeypatch.setattr(recorder, "CHUNK_POINTS", chunk_points)
    with node_rings(out, 6_000) as rings:
        rec = recorder.Recorder(out, "save")
        for lo in range(0, ticks, step):
            publish(rings, np.arange(lo, min(ticks, lo + step)), synthetic_rows)
            rec.flush()
        finish(rec, rings)
    assert rec.lost == {"fsw": 0, "plant": 0}
    return _read(out / "flight.rrd"), rec.chunks


def test_saving_sends_each_entity_in_chunks_of_fixed_size_whatever_the_read_cadence(tmp_path, monkeypatch):
    """The .rrd footer holds an entry per chunk in the recorder's memory until the file is
    closed: the chunks are CHUNK_POINTS points of one entity however the rings are read
    (every few hundred rows, or thousands at once after a stall), and every tick of every
    entity is recorded, across the chunk boundaries and in the partial chunks sent at the end."""
    ticks, points = 25_000, 1_000
    counts = set()
    for step in (730, 5_900):
        out = tmp_path / f"step{step}"
        out.mkdir()
        data, chunks = _feed(out, ticks, step, points, monkeypatch)
        want_chunks = 0
        for entity in list(FSW_SERIES) + list(PLANT_SERIES) + list(JOINED_SERIES):
            want = np.arange(ticks) if entity in FULL_RATE else np.arange(0, ticks, DECIMATE)
            assert np.array_equal(data[f"/{entity}"]["tick"], want), (step, entity)
            want_chunks += -(-len(want) // points)
        assert chunks == want_chunks, step
        counts.add(chunks)
        rerun = Path(sys.executable).with_name("rerun")
        assert (
            subprocess.run(
                [str(rerun), "rrd", "verify", str(out / "flight.rrd")], capture_output=True
            ).returncode
            == 0
        )
    assert len(counts) == 1


def test_the_recorder_loads_rerun_with_its_allocator_returning_freed_pages_at_once():
    """rerun's mimalloc kept the pages the recorder's chunks freed resident with its delayed
    purge (docs/performance.md, "Long flights"): the recorder's process loads rerun with
    MIMALLOC_PURGE_DELAY=0, as rerun's mimalloc itself reports (MIMALLOC_VERBOSE), a user's
    own value kept, and the environment given back for the processes it starts (a viewer)."""
    import os

    code = (
        "import os, sys; import tools.cli; from tools.system.recorder import import_rerun; "
        "assert 'rerun' not in sys.modules; import_rerun(); print(os.environ.get('MIMALLOC_PURGE_DELAY'))"
    )
    base = {k: v for k, v in os.environ.items() if not k.startswith("MIMALLOC_")}
    for given, want in ((None, "0"), ("250", "250")):
        env = {**base, "MIMALLOC_VERBOSE": "1", **({"MIMALLOC_PURGE_DELAY": given} if given else {})}
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                           cwd=Path(__file__).resolve().parents[1])
        assert r.returncode == 0, r.stderr[-2000:]
        assert f"mimalloc: option 'purge_delay': {want} " in r.stderr, given   # rerun's ("mimalloc: ")
        assert r.stdout.strip() == str(given), given


def _listening(port: int) -> set[str]:
    """The local addresses (hex, as /proc/net/tcp* writes them) listening on ``port``."""
    found = set()
    for name in ("tcp", "tcp6"):
        for line in Path(f"/proc/net/{name}").read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.rsplit(":", 1)
            if state == "0A" and int(p, 16) == port:
                found.add(addr)
    return found


def test_rerun_spawn_streams_to_the_venvs_viewer_on_the_loopback_and_still_saves(tmp_path):
    import json
    import os
    import signal

    from tools.system.viewer import HEADLESS_ENV, viewer_command

    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", HEADLESS_ENV)}
    cmd = [sys.executable, "-m", "tools.cli", "run", "--rerun", "spawn", "--mavlink", "off", "--quiet"]
    r = subprocess.run([*cmd, "--out", str(tmp_path / "refused")], capture_output=True, text=True, env=env)
    assert r.returncode == 2 and "no display" in r.stderr and "hmw view DIR --web" in r.stderr, r.stderr
    assert not (tmp_path / "refused").exists()                    # refused before anything started
    exe = Path(viewer_command(1)[0])
    assert exe.is_file() and exe.resolve().is_relative_to(
        Path(sys.prefix).resolve()
    )  # the venv's, not PATH's
    out = tmp_path / "live"  # no display in CI: the viewer's gRPC server without its window
    r = subprocess.run(
        [*cmd, "--duration", "1", "--out", str(out)],
        capture_output=True,
        text=True,
        env={**env, HEADLESS_ENV: "1", "PATH": "/usr/bin:/bin"},
    )      # nothing of the venv on PATH
    info = json.loads((out / "viewer.json").read_text())
    try:
        assert r.returncode == 0, r.stdout + (out / "record.log").read_text()
        port = int(info["url"].rsplit(":", 1)[1].split("/")[0])
        assert info["url"].startswith("rerun+http://127.0.0.1:") and _listening(port) == {"0100007F"}
        assert (
            subprocess.run(
                [str(Path(sys.executable).with_name("rerun")), "rrd", "verify", str(out / "flight.rrd")],
                capture_output=True,
                env={**env, "CI": "1"},
            ).returncode
            == 0
        )
        assert "streaming to the viewer at rerun+http://127.0.0.1:" in (out / "record.log").read_text()
    finally:
        os.kill(info["pid"], signal.SIGTERM)


def test_each_line_has_its_own_colour_within_a_view_and_chi_a_fixed_range(flight):
    """Measured and sent alpha, the disturbances' true and estimated parts: told apart by
    colour (the recording's static SeriesLines); chi's view does not zoom a constant."""
    from tools.system.recorder import SERIES_COLORS, blueprint

    colours = {}
    for chunk in rr.chunk.RrdReader(str(flight[0] / "flight.rrd")).stream():
        batch = chunk.to_record_batch()
        col = next((n for n in batch.schema.names if n.endswith("SeriesLines:colors")), None)
        if col is not None:
            colours[chunk.entity_path.lstrip("/")] = batch.column(col).to_pylist()[0][0]
    assert set(colours) == set(SERIES_COLORS)
    from tools.studies.browser_check import _views

    for entity, rgba in colours.items():
        r, g, b = SERIES_COLORS[entity]
        assert rgba == (r << 24) | (g << 16) | (b << 8) | 0xFF, entity
    for view in _views(blueprint()):                  # the lines one view shows: no two alike
        roots = [c.split("/")[1] for c in view.contents]
        shown = [rgba for e, rgba in colours.items() if e.split("/")[0] in roots]
        assert len(set(shown)) == len(shown), (view.name, shown)
    assert colours["alpha/measured_deg"] != colours["alpha/sensor_sent_deg"]
    assert colours["d_omega/estimate_rad_s2"] != colours["d_omega/true_rad_s2"]
    views = {str(v.name): v for v in _views(blueprint())}
    assert "F_S" not in views and "M_S" not in views and any("(N m)" in n for n in views)
    chi = next(v for n, v in views.items() if n.startswith("chi"))
    assert "[[-0.05, 1.05]]" in repr(chi.properties["ScalarAxis"]), chi.properties


def test_plots_read_against_time_in_seconds(flight):
    """Every chunk carries a sim_time timeline beside tick (tick / rate, in seconds), and the
    blueprint opens the recording on sim_time."""
    from tools.system.recorder import blueprint

    out, _ = flight
    seen = 0
    for chunk in rr.chunk.RrdReader(str(out / "flight.rrd")).stream():
        batch = chunk.to_record_batch()
        if "Scalars:scalars" not in batch.schema.names:
            continue
        ticks = np.array(batch.column("tick").to_pylist(), dtype=float)
        t = batch.column("sim_time").cast("int64").to_numpy() * 1e-9     # a duration, in ns
        np.testing.assert_allclose(t, ticks / 1000.0, atol=1e-9)
        seen += 1
    assert seen > 10
    assert blueprint().time_panel.timeline == "sim_time"
