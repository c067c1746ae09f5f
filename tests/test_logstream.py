"""Per-tick logs: the wrapping shared-memory ring and the Arrow IPC stream it drains into."""

import numpy as np
import pyarrow as pa
import pytest

from link.runtime.logstream import drain, read_array, read_table
from link.runtime.ring import Ring


@pytest.fixture
def ring():
    r = Ring.create("hmw_test_logstream", 8, 3, ("tick", "a", "b"), tick_column=0)
    yield r
    r.close()


def _write(r: Ring, ticks) -> None:
    for k in ticks:
        row = r.slot(k)
        row[:] = (k, 10.0 * k, -k)
        r.publish(k + 1)


def test_ring_wraps_and_reads_what_it_still_holds(ring):
    _write(ring, range(21))
    assert ring.rows.shape == (8, 3) and ring.names == ("tick", "a", "b")
    first, rows = ring.read(0, 21)
    assert first == 14  # 21 - 8 + 1: the slot being refilled is not read
    assert np.array_equal(rows[:, 0], np.arange(14, 21)) and np.array_equal(
        rows[:, 1], 10.0 * np.arange(14, 21)
    )
    first, rows = ring.read(17, 21)
    assert first == 17 and np.array_equal(rows[:, 0], [17, 18, 19, 20])


def test_a_slot_left_from_the_last_lap_reads_as_nan(ring):
    _write(ring, range(10))
    _write(ring, [11, 12])           # tick 10 skipped (a slip): its slot still holds tick 2
    first, rows = ring.read(6, 13)
    assert first == 6
    assert np.isnan(rows[10 - 6]).all() and rows[11 - 6, 0] == 11


def test_drain_keeps_one_row_per_tick_and_counts_what_it_lost(ring, tmp_path):
    _write(ring, range(20))         # the writer is more than a lap behind
    ring.finish()
    counts = drain(ring, tmp_path / "x.arrows", [])
    assert counts["rows"] == 20 and counts["rows_lost"] == 13 and counts["batches"] == 1
    a = read_array(tmp_path / "x.arrows")
    assert a.shape == (20, 3)
    assert np.isnan(a[:13]).all() and np.array_equal(a[13:, 0], np.arange(13, 20))


def test_a_cut_stream_reads_up_to_its_last_complete_batch(tmp_path):
    path = tmp_path / "cut.arrows"
    schema = pa.schema([("tick", pa.float64()), ("v", pa.float64())])
    sizes = []
    with open(path, "wb") as sink:
        w = pa.ipc.new_stream(sink, schema)          # never closed: no end-of-stream marker (a killed writer)
        for i in range(3):
            t = np.arange(100 * i, 100 * (i + 1), dtype=float)
            w.write_batch(pa.record_batch([t, 2 * t], schema=schema))
            sink.flush()
            sizes.append(sink.tell())
    assert read_table(path).num_rows == 300
    with open(path, "r+b") as f:
        f.truncate(sizes[2] - 40)                     # the third batch cut short
    t = read_table(path)
    assert t.num_rows == 200 and t.column("tick").to_pylist() == list(range(200))
    assert read_array(path, ["v"]).shape == (200, 1)


def test_a_backlog_is_written_in_bounded_batches(tmp_path):
    from link.runtime.logstream import BATCH_ROWS

    r = Ring.create("hmw_test_logstream_big", 3 * BATCH_ROWS, 3, ("tick", "a", "b"), tick_column=0)
    try:
        _write(r, range(2 * BATCH_ROWS + 10))
        r.finish()
        counts = drain(r, tmp_path / "big.arrows", [])
    finally:
        r.close()
    assert counts["batches"] == 3 and counts["rows"] == 2 * BATCH_ROWS + 10 and counts["rows_lost"] == 0
    assert np.array_equal(read_array(tmp_path / "big.arrows", ["tick"])[:, 0], np.arange(2 * BATCH_ROWS + 10))


def test_every_log_column_is_named_and_carries_its_unit(tmp_path):
    from flightsw.schema import FSW_CHANNELS
    from link.runtime.logstream import unit_of
    from plant_sim.dynamics import AUX_NAMES, STATE_NAMES
    from plant_sim.schema import TRUTH_CHANNELS

    assert len(set(TRUTH_CHANNELS)) == len(TRUTH_CHANNELS) and len(set(FSW_CHANNELS)) == len(FSW_CHANNELS)
    assert not any(n.startswith(("x_", "dx_")) or n[4:].isdigit() for n in TRUTH_CHANNELS)    # no x_0, aux_0
    assert set(STATE_NAMES) <= set(TRUTH_CHANNELS) and {"f_sx_n", "m_sg_n_m", "q_pa"} <= set(AUX_NAMES)
    expected = {
        "alpha_rad": "rad",
        "omega_z_rad_s": "rad/s",
        "d_omega_hat_rad_s2": "rad/s^2",
        "v_m_s": "m/s",
        "dv_dt_m_s2": "m/s^2",
        "f_sx_n": "N",
        "m_sg_n_m": "N m",
        "q_pa": "Pa",
        "s2a_us": "us",
        "t_s": "s",
        "command_age_ticks": "tick",
        "chi_left": "1",
        "mode": "1",
        "dchi_left_dt_1_s": "1/s",
    }
    assert {n: unit_of(n) for n in expected} == expected
    names = ("t_s", "alpha_rad", "m_sg_n_m", "chi_left")
    r = Ring.create("hmw_test_units", 4, len(names), names, tick_column=0)
    try:
        r.slot(0)[:] = (0.0, 0.1, 2.0, 0.5)
        r.publish(1)
        r.finish()
        drain(r, tmp_path / "u.arrows", [])
    finally:
        r.close()
    schema = read_table(tmp_path / "u.arrows").schema                      # as a reader finds it on disk
    assert schema.names == list(names)
    assert [schema.field(n).metadata[b"unit"].decode() for n in names] == ["s", "rad", "N m", "1"]
