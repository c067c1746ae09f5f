"""The slow-target check (tools.studies.slow_target): the FSW confined to a fraction of one CPU by
real-time group scheduling, or a clear reason why this machine cannot do it."""

import subprocess
import sys
import time

import pytest

from tools.studies import slow_target as st

_BUSY = """
import os, sys, time
os.sched_setaffinity(0, {0})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
print("ready", flush=True)
sys.stdin.readline()
t0, c0 = time.monotonic(), time.process_time()
while time.monotonic() - t0 < 0.5:
    pass
print((time.process_time() - c0) / (time.monotonic() - t0), flush=True)
"""


def test_without_real_time_bandwidth_the_study_says_why(monkeypatch, tmp_path):
    monkeypatch.setattr(st, "CPU_V1", tmp_path / "no-such-controller")
    res = st.study([1.0, 0.25], 1.0, 1000, tmp_path)
    assert res["rows"] == [] and res["method"] is None
    assert "real-time group scheduling" in res["why_not"]


def test_the_group_gives_a_fifo_task_its_fraction_of_a_cpu():
    """A SCHED_FIFO busy loop moved into a group of 25 % of 1 ms gets about a quarter of its
    CPU (a loaded machine may give it less, never more), and the group goes away after."""
    root, why = st.rt_bandwidth_root()
    if root is None:
        pytest.skip(why)
    p = subprocess.Popen(
        [sys.executable, "-c", _BUSY], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    group = st.RtGroup(root, 0.25, 1000)
    try:
        if p.stdout.readline().strip() != "ready":
            pytest.skip("SCHED_FIFO refused here")
        group.add(p.pid)
        assert str(p.pid) in (group.path / "cgroup.procs").read_text().split()
        p.stdin.write("go\n")
        p.stdin.flush()
        share = float(p.stdout.readline())
    finally:
        p.kill()
        p.wait()
        group.remove()
    assert 0.0 < share <= 0.25 + 0.05, share
    assert not group.path.exists()


def test_a_confined_flight_reports_its_misses(tmp_path):
    """A 1 s realtime flight with the FSW on half a CPU: it was moved into the group before
    its first tick and flew; its row has the figures of the table (generous: only that
    they are there and the flight ran)."""
    root, why = st.rt_bandwidth_root()
    if root is None:
        pytest.skip(why)
    t0 = time.monotonic()
    res = st.study([0.5], 1.0, 1000, tmp_path)
    (r,) = res["rows"]
    assert r["confined"] and r["error"] is None and r["rt_runtime_us"] == 500 and r["rt_period_us"] == 1000
    assert r["ticks"] + r["deadline_misses"] >= 1001 and r["completed"]
    assert r["compute_p99_us"] > 0 and r["lateness_p999_us"] is not None
    assert not any(p.name.startswith("hmw-slow-target-") for p in root.iterdir())   # cleaned up
    assert time.monotonic() - t0 < 120
