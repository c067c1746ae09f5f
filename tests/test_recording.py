"""The flight recording: both nodes' traces in one Rerun recording, read back."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from tools.flight import Flight, FlightSpec
from tools.recorder import FSW_SERIES, JOINED_SERIES, PLANT_SERIES

DURATION = 3.0


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    s = Flight(FlightSpec(out=out, duration_s=DURATION, quiet=True, extra_fsw=["--mavlink", "off"])).fly()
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
    return {k: {"tick": np.array(v["tick"]), "value": np.array(v["value"], dtype=float)} for k, v in out.items()}


def test_recording_has_every_entity_at_the_tick_rate(flight):
    out, s = flight
    assert s["completed"] and s["artifacts"]["rrd"] == "flight.rrd"
    data = _read(out / "flight.rrd")
    n = int(DURATION * 1000) + 1
    for entity in list(FSW_SERIES) + list(PLANT_SERIES):
        assert f"/{entity}" in data, entity
        assert len(data[f"/{entity}"]["tick"]) == n, entity
        assert np.array_equal(np.sort(data[f"/{entity}"]["tick"]), np.arange(n))
    for entity in JOINED_SERIES:
        assert len(data[f"/{entity}"]["tick"]) == n - 1     # the last sample has no flown period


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
    from tools.browser_check import _views, check
    from tools.recorder import blueprint

    out, s = flight
    r = check(out, tmp_path / "viewer.png", timeout_s=240.0)
    assert {v.name for v in _views(blueprint())} <= set(r["views"])
    png = (tmp_path / "viewer.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 50_000      # a page with plots, not a blank one
