"""A scripted MAVProxy session (the ground station users have) against a lockstep flight:
heartbeat, parameter download, a set applied and echoed, a refused one with its reason,
commands answered, messages for another system ignored."""

import math
import os
import queue
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from flightsw.params import PARAMS  # noqa: E402
from tools.system.flight import Flight, FlightSpec  # noqa: E402

MAVPROXY = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent)) or shutil.which("mavproxy.py")
pytestmark = pytest.mark.skipif(
    MAVPROXY is None, reason="MAVProxy is not installed (pip install -e '.[test]')"
)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class MavProxy:
    """mavproxy.py as a child, fed commands on stdin, its output read line by line."""

    def __init__(self, port: int, workdir: Path):
        self.p = subprocess.Popen([sys.executable, MAVPROXY, f"--master=udpin:127.0.0.1:{port}",
                                   "--default-modules=param,cmdlong,misc,ftp", f"--state-basedir={workdir}"],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True, cwd=workdir)
        self.lines: queue.Queue = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            self.lines.put(line.rstrip())

    def send(self, command: str) -> None:
        self.p.stdin.write(command + "\n")
        self.p.stdin.flush()

    def wait_for(self, text: str, timeout_s: float) -> str:
        for line in self.seen:
            if text in line:
                return line
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                continue
            self.seen.append(line)
            if text in line:
                return line
        raise AssertionError(f"MAVProxy never printed {text!r}; it printed:\n" + "\n".join(self.seen[-40:]))

    def close(self):
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(10)
            except subprocess.TimeoutExpired:
                self.p.kill()


def _ground_log(tlog: Path) -> list:
    log = mavutil.mavlink_connection(str(tlog), dialect="common")
    out = []
    while (m := log.recv_match()) is not None:
        out.append(m)
    return out


def test_mavproxy_session_during_a_lockstep_flight(tmp_path):
    port = _free_port()
    gcs = MavProxy(port, tmp_path)
    spec = FlightSpec(out=tmp_path / "flight", duration_s=60.0, quiet=True, rerun="off",
                      fsw={"mavlink": f"udpout:127.0.0.1:{port}"},
                      servo_wn_rad_s=600.0, servo_rate_deg_s=2000.0)
    flight = Flight(spec)
    session: dict = {}

    def script():                                    # the user at the MAVProxy prompt
        try:
            gcs.wait_for("Detected vehicle 1:1", 240)
            gcs.wait_for(f"Received {len(PARAMS)} parameters", 30)
            gcs.send("param set CTL_A1 12")
            gcs.wait_for("param-set: CTL_A1 = 12", 10)
            gcs.send("param show CTL_A1")
            gcs.wait_for("CTL_A1           12.0", 10)
            gcs.send("param set CTL_A1 5000")
            session["refused"] = gcs.wait_for("param-refused: CTL_A1", 10)
            gcs.send("long GET_HOME_POSITION")
            gcs.send("long REQUEST_MESSAGE 148")
            gcs.send("long SET_MESSAGE_INTERVAL 30 20000")
            time.sleep(1.0)
            gcs.send("set target_system 42")         # from now on MAVProxy talks to another vehicle
            gcs.send("long REQUEST_MESSAGE 148")
            time.sleep(1.0)
        except AssertionError as exc:
            session["error"] = exc
        finally:
            flight.stopping = True                   # end the flight early, as Ctrl-C does

    user = threading.Thread(target=script, daemon=True)
    user.start()
    try:
        summary = flight.fly()                       # signal handlers: the main thread
        user.join(30)
    finally:
        gcs.close()
    if "error" in session:
        raise session["error"]
    refused = session["refused"]
    assert "outside [0.0, 1000.0]" in refused or "outside" in " ".join(gcs.seen), refused
    msgs = _ground_log(tmp_path / "mav.tlog")        # MAVProxy's own log: what it sent and received
    kinds = lambda t: [m for m in msgs if m.get_type() == t]  # noqa: E731
    # Promptness in the flight's own time (ATTITUDE's time_boot_ms around the instants), not
    # the wall's: a lockstep flight on a busy machine flies slower than real time.
    att = [(m._timestamp, m.time_boot_ms) for m in kinds("ATTITUDE")]
    after = lambda ts: min((b for a, b in att if a >= ts), default=math.inf)  # noqa: E731
    before = lambda ts: max((b for a, b in att if a <= ts), default=after(ts))  # noqa: E731 - or the next one
    ask = kinds("PARAM_REQUEST_LIST")[0]._timestamp
    got = [m._timestamp for m in kinds("PARAM_VALUE") if m._timestamp >= ask]
    names = {m.param_id for m in kinds("PARAM_VALUE")}
    assert names == {p.name for p in PARAMS} and after(got[len(PARAMS) - 1]) - before(ask) <= 1000
    # no FTP wait: every FTP request of MAVProxy's addressed to the vehicle is NAKed at once
    ftp_out = [
        m for m in kinds("FILE_TRANSFER_PROTOCOL") if m.get_srcSystem() == 255 and m.target_system == 1
    ]
    ftp_in = [m for m in kinds("FILE_TRANSFER_PROTOCOL") if m.get_srcSystem() == 1]
    assert ftp_in and len(ftp_in) >= len(ftp_out)
    assert all(bytes(m.payload)[3] == 129 for m in ftp_in)
    assert max(after(b._timestamp) - before(a._timestamp) for a, b in zip(ftp_out, ftp_in)) < 500
    # the set was applied and echoed
    assert any(m.param_id == "CTL_A1" and m.param_value == 12.0 for m in kinds("PARAM_VALUE"))
    acks = {(m.command, m.result) for m in kinds("COMMAND_ACK")}
    M = mavutil.mavlink
    assert {
        (M.MAV_CMD_GET_HOME_POSITION, M.MAV_RESULT_UNSUPPORTED),
        (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_RESULT_ACCEPTED),
    } <= acks
    assert kinds("AUTOPILOT_VERSION")
    tm = summary["telemetry"]
    assert tm["foreign"] >= 1 and tm["commands"]["accepted"] >= 2  # the one for system 42: ignored, counted
    assert (
        len(kinds("COMMAND_ACK"))
        == tm["commands"]["accepted"] + tm["commands"]["denied"] + tm["commands"]["unsupported"]
    )
