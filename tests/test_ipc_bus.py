"""The hmw_ipc bus (link/wire/ipc_bus.py) and its hub (`hmw hub --transport ipc`): delivery,
CAN semantics, bounded queues with counted drops, the bus log in bus order for python-can
and cantools, a hub that dies and comes back, python-can's logger, Unix sockets only."""

import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from link.wire.can_db import database
from link.wire.frames import TxFrame
from link.wire.ipc_bus import IpcBus, channel_dir
from link.wire.transport import NodeBus, bus_config


def _frame(i: int, fid: int = 0x100) -> can.Message:
    return can.Message(arbitration_id=fid, data=bytes([i & 0xFF, i >> 8 & 0xFF]), is_extended_id=False)


def _until(cond, timeout_s: float = 5.0) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < t_end, "condition not met in time"
        time.sleep(0.01)


def _buses(channel, n: int, **kw) -> list[IpcBus]:
    buses = [can.Bus(interface="hmw_ipc", channel=str(channel), **kw) for _ in range(n)]
    time.sleep(0.06)      # past SCAN_S: every member has looked at the directory since the last joined
    return buses


def _drain(bus, timeout_s: float = 0.2) -> list[can.Message]:
    out = []
    while (m := bus.recv(timeout_s)) is not None:
        out.append(m)
    return out


def test_every_member_gets_every_frame_but_its_own(tmp_path):
    a, b, c = _buses(tmp_path / "bus", 3)
    try:
        a.send(_frame(1, 0x10))
        b.send(can.Message(arbitration_id=0x1ABCDE, data=b"\x01" * 8, is_extended_id=True))
        for bus, want in ((a, [0x1ABCDE]), (b, [0x10]), (c, [0x10, 0x1ABCDE])):
            got = _drain(bus)
            assert [m.arbitration_id for m in got] == want
        assert a.recv(0.05) is None and b.recv(0.05) is None     # nothing echoed to its sender
        assert a.counts()["tx"] == 1 and c.counts()["rx"] == 2 and c.counts()["members"] == 2
    finally:
        for bus in (a, b, c):
            bus.shutdown()
    assert not list((tmp_path / "bus").glob("*.member"))     # shut down: gone from the channel


def test_frames_keep_their_fields_and_own_messages_on_request(tmp_path):
    a, b = _buses(tmp_path / "bus", 2)
    own = can.Bus(interface="hmw_ipc", channel=str(tmp_path / "bus"), receive_own_messages=True)
    time.sleep(0.06)
    try:
        fd = can.Message(arbitration_id=0x123, data=bytes(range(64)), is_fd=True, bitrate_switch=True,
                         is_extended_id=False)
        a.send(fd)
        m = b.recv(1.0)
        assert m.is_fd and m.bitrate_switch and not m.is_extended_id and bytes(m.data) == bytes(range(64))
        assert m.dlc == 64 and m.is_rx and abs(m.timestamp - time.time()) < 5
        assert own.recv(1.0).is_fd                                   # a's frame ...
        own.send(_frame(7))
        assert bytes(own.recv(1.0).data) == b"\x07\x00"            # ... and its own, asked for
        assert bytes(b.recv(1.0).data) == b"\x07\x00"
        assert a.recv(0.0) is not None and a.recv(0.0) is None      # fd from a is not echoed to a
    finally:
        for bus in (a, b, own):
            bus.shutdown()


def test_recv_has_a_real_timeout_and_a_file_descriptor(tmp_path):
    a, b = _buses(tmp_path / "bus", 2)
    try:
        t0 = time.monotonic()
        assert b.recv(0.15) is None
        assert 0.14 <= time.monotonic() - t0 < 1.0
        assert b.recv(0) is None
        assert select.select([b.fileno()], [], [], 0)[0] == []
        a.send(_frame(3))
        assert select.select([b.fileno()], [], [], 1.0)[0] == [b.fileno()]
        assert b.recv(0) is not None
        b.set_filters([{"can_id": 0x200, "can_mask": 0x7FF}])
        a.send(_frame(1, 0x100))
        a.send(_frame(2, 0x200))
        assert b.recv(1.0).arbitration_id == 0x200 and b.recv(0.05) is None
    finally:
        a.shutdown()
        b.shutdown()


def test_a_reader_that_never_reads_stalls_nothing_and_its_losses_are_counted(tmp_path):
    sender, reader, stalled = _buses(tmp_path / "bus", 3)
    got = []
    stop = threading.Event()

    def read():
        while not stop.is_set():
            m = reader.recv(0.05)
            if m is not None:
                got.append(m)

    t = threading.Thread(target=read)
    t.start()
    try:
        t0 = time.monotonic()
        for i in range(2000):
            sender.send(_frame(i))
            if i % 4 == 3:
                time.sleep(0.0002)           # four frames a tick, as the plant sends
        assert time.monotonic() - t0 < 5.0    # never blocked on the stalled member
        _until(lambda: len(got) + reader.rx_dropped >= 2000)
        stop.set()
        t.join()
        queued = _drain(stalled, 0.0)
        # the stalled member's queue is the kernel's, bounded; it kept the oldest frames
        assert 1 <= len(queued) <= 64
        assert [bytes(m.data) for m in queued] == [bytes(_frame(i).data) for i in range(len(queued))]
        sender.send(_frame(2000))                   # a frame after the gap: the receiver sees the gap
        assert stalled.recv(1.0) is not None
        dropped = 2000 - len(queued)
        assert stalled.rx_dropped == dropped
        assert sender.tx_dropped == dropped + reader.rx_dropped   # each drop counted by sender and receiver
        assert len(got) + reader.rx_dropped == 2000
    finally:
        stop.set()
        for bus in (sender, reader, stalled):
            bus.shutdown()


def test_gone_members_are_dropped_from_the_channel(tmp_path):
    a, b = _buses(tmp_path / "bus", 2)
    child = subprocess.run([sys.executable, "-c", "import can, os\n"
                            f"bus = can.Bus(interface='hmw_ipc', channel={str(tmp_path / 'bus')!r})\n"
                            "os._exit(0)"], timeout=60)
    assert child.returncode == 0
    assert len(list((tmp_path / "bus").glob("node-*.member"))) == 3    # a stale marker: it died unclean
    try:
        time.sleep(0.06)
        a.send(_frame(1))
        assert b.recv(1.0) is not None
        assert a.counts()["pruned"] == 1 and len(list((tmp_path / "bus").glob("node-*.member"))) == 2
    finally:
        a.shutdown()
        b.shutdown()


def test_a_member_that_requires_the_log_sends_nothing_the_log_misses(tmp_path):
    """require_tap (a lockstep node of hmw run): no tap, no bus; while a tap is up every
    frame is in its log; once it stops, a send fails before any member gets the frame,
    and a member without require_tap just drops the tap and goes on."""
    from link.wire.ipc_bus import IpcTap

    ch = tmp_path / "bus"
    with pytest.raises(can.CanInitializationError, match="no bus log tap"):
        can.Bus(interface="hmw_ipc", channel=str(ch), require_tap=True)
    assert not list(ch.glob("node-*.member"))                  # it left no member behind
    tap = IpcTap(str(ch))
    logged, stop = [], threading.Event()

    def poll():
        while not stop.wait(0.002):
            logged.extend(tap.poll())

    t = threading.Thread(target=poll)
    t.start()
    strict = can.Bus(interface="hmw_ipc", channel=str(ch), require_tap=True)
    loose, peer = _buses(ch, 2)
    try:
        got = []
        for i in range(200):  # the peer reads as it goes (its queue: 10 frames)
            strict.send(_frame(i))
            loose.send(_frame(i, 0x200))
            got += [peer.recv(1.0), peer.recv(1.0)]
        assert sum(m.arbitration_id == 0x100 for m in got if m is not None) == 200
        stop.set()
        t.join()
        logged.extend(tap.poll(final=True))  # the tap stops: copies refused from now on
        assert [bytes(m.data) for m in logged if m.arbitration_id == 0x100] == [
            bytes(_frame(i).data) for i in range(200)
        ]
        assert tap.counts()["dropped"] == 0 and strict.counts()["tap_dropped"] == 0
        with pytest.raises(can.CanOperationError, match="tap"):
            strict.send(_frame(999))
        loose._next_scan = float("inf")  # no directory look before this send (a slow machine may be due one):
        loose.send(_frame(1000, 0x200))      # no require_tap: the send itself finds the tap dead and drops it
        later = _drain(peer, 0.3)
        assert [m.arbitration_id for m in later] == [0x200]    # frame 999 reached no member
        assert loose.counts()["taps"] == 0 and loose.counts()["pruned"] >= 1
    finally:
        stop.set()
        t.join()
        tap.close()
        for bus in (strict, loose, peer):
            bus.shutdown()


def _hub(channel: Path, log: Path, *extra: str) -> subprocess.Popen:
    ready = log.parent / "hub.ready"
    ready.unlink(missing_ok=True)
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tools.cli",
            "hub",
            "--transport",
            "ipc",
            "--channel",
            str(channel),
            "--log",
            str(log),
            "--stats",
            str(log.parent / "hub.json"),
            "--ready-file",
            str(ready),
            *extra,
        ],
        stdout=subprocess.DEVNULL,
    )
    _until(lambda: ready.exists() or p.poll() is not None, 60.0)
    assert p.poll() is None
    info = json.loads(ready.read_text())
    assert info["transport"] == "ipc" and info["interface"] == "hmw_ipc" and info["channel"] == str(channel)
    return p


def _echo_child(channel: Path, n: int) -> subprocess.Popen:
    """A node in another process: answers each frame 0x010 with a frame 0x020 (same data)."""
    code = ("import can\n"
            f"bus = can.Bus(interface='hmw_ipc', channel={str(channel)!r})\n"
            "print('up', flush=True)\n"
            f"for _ in range({n}):\n"
            "    m = bus.recv(10)\n"
            "    if m is None: break\n"
            "    bus.send(can.Message(arbitration_id=0x020, data=m.data, is_extended_id=False))\n"
            "bus.shutdown()\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "up"
    return p


def test_the_bus_log_has_every_frame_in_bus_order_for_python_can_and_cantools(tmp_path):
    channel, log = tmp_path / "hmw", tmp_path / "can.log"
    hub = _hub(channel, log)
    echo = _echo_child(channel, 200)
    node = can.Bus(interface="hmw_ipc", channel=str(channel))
    tick = TxFrame("SIM_TICK")
    try:
        time.sleep(0.1)
        for k in range(200):
            tick.values[:] = [k % 4096]
            tick.send(node)
            answer = node.recv(5.0)
            assert answer is not None and bytes(answer.data) == bytes(tick.msg.data)
        echo.wait(30)
        time.sleep(0.1)
    finally:
        node.shutdown()
        hub.send_signal(signal.SIGTERM)
        hub.wait(30)
    stats = json.loads((tmp_path / "hub.json").read_text())
    assert stats == {"frames": 400, "dropped": 0, "late": 0, "logged": 400}
    frames = list(can.LogReader(str(log)))
    db = database()
    tick_id = db.get_message_by_name("SIM_TICK").frame_id
    assert [m.arbitration_id for m in frames] == [tick_id, 0x020] * 200     # each tick, then its answer
    ticks = [db.decode_message(m.arbitration_id, bytes(m.data))["tick"] for m in frames[::2]]
    assert ticks == list(range(200))                # cantools reads what python-can wrote
    assert all(frames[i].timestamp <= frames[i + 1].timestamp for i in range(len(frames) - 1))


def test_lockstep_logs_are_byte_identical_between_reruns(tmp_path):
    logs = []
    for run in ("a", "b"):
        channel, log = tmp_path / run / "hmw", tmp_path / run / "can.log"
        log.parent.mkdir()
        hub = _hub(channel, log, "--sim-rate", "1000")
        echo = _echo_child(channel, 50)
        node = can.Bus(interface="hmw_ipc", channel=str(channel))
        tick = TxFrame("SIM_TICK")
        time.sleep(0.1)
        for k in range(50):
            tick.values[:] = [k]
            tick.send(node)
            assert node.recv(5.0) is not None
        echo.wait(30)
        node.shutdown()
        time.sleep(0.05)
        hub.send_signal(signal.SIGTERM)
        hub.wait(30)
        logs.append(log.read_bytes())
    assert logs[0] == logs[1] and logs[0].count(b"\n") == 100
    assert logs[0].splitlines()[2].startswith(b"(0.001000) hmw 020#")      # simulated time, not wall time


def test_nodes_fly_on_through_a_hub_kill_and_restart(tmp_path):
    channel, log = tmp_path / "hmw", tmp_path / "can.log"
    hub = _hub(channel, log)
    a = NodeBus.open("hmw_ipc", str(channel))
    b = NodeBus.open("hmw_ipc", str(channel))
    time.sleep(0.1)
    try:
        def exchange(k0: int, n: int) -> None:
            for k in range(k0, k0 + n):
                assert a.send(_frame(k))
                m = b.recv(2.0)
                assert m is not None and bytes(m.data) == bytes(_frame(k).data)

        exchange(0, 50)
        time.sleep(0.2)                                # written out (a kill loses the last ~30 ms of the log)
        hub.send_signal(signal.SIGKILL)
        hub.wait(10)
        exchange(50, 50)                               # no hub: the nodes do not need one
        before = json.loads((tmp_path / "hub.json").read_text()) if (tmp_path / "hub.json").exists() else None
        assert before is None                           # killed: no counts
        hub = _hub(channel, log, "--append")
        time.sleep(0.1)
        exchange(100, 50)
        assert a.up and b.up and a.outages == 0 and a.tx_lost == 0
        assert a.counts()["bus"]["pruned"] == 1          # the dead hub's tap, found gone
        assert a.counts()["bus"]["taps"] == 1
    finally:
        a.shutdown()
        b.shutdown()
        hub.send_signal(signal.SIGTERM)
        hub.wait(30)
    lines = log.read_text().splitlines()
    logged = [int.from_bytes(bytes.fromhex(line.split("#")[1][:4]), "little") for line in lines]
    assert logged[:50] == list(range(50))               # up to the kill: all of it
    assert logged[-50:] == list(range(100, 150))        # the new hub appended the rest
    stats = json.loads((tmp_path / "hub.json").read_text())
    assert stats["frames"] == 50 and stats["dropped"] == 0


def _sigint_default() -> None:
    """In the child before exec: SIGINT to its default, so that Python installs its
    KeyboardInterrupt handler even when the suite runs with SIGINT ignored (a shell's
    background job: the logger would then never stop)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_python_can_logger_records_the_bus(tmp_path):
    channel, out = tmp_path / "hmw", tmp_path / "recorded.log"
    logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "hmw_ipc", "-c", str(channel),
                               "-f", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              preexec_fn=_sigint_default)
    _until(lambda: channel.exists() and list(channel.glob("*.member")) or logger.poll() is not None, 60.0)
    node = can.Bus(interface="hmw_ipc", channel=str(channel))
    try:
        for k in range(20):
            node.send(_frame(k, 0x101))
            time.sleep(0.002)
        time.sleep(0.3)
    finally:
        node.shutdown()
        logger.send_signal(signal.SIGINT)
        _, err = logger.communicate(timeout=120)    # a busy machine imports python-can slowly
    got = list(can.LogReader(str(out)))
    assert [bytes(m.data) for m in got] == [bytes(_frame(k).data) for k in range(20)], err.decode()[-500:]
    assert all(m.arbitration_id == 0x101 for m in got)


def _socket_inodes(pid: int) -> set[str]:
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    return inodes


def _inodes_in(table: str) -> set[str]:
    try:
        lines = Path(f"/proc/net/{table}").read_text().splitlines()[1:]
    except OSError:
        return set()
    col = 6 if table == "unix" else 9
    return {line.split()[col] for line in lines if len(line.split()) > col}


def test_only_unix_sockets_no_network_address(tmp_path):
    channel, log = tmp_path / "hmw", tmp_path / "can.log"
    hub = _hub(channel, log)
    a, b = _buses(channel, 2)
    try:
        a.send(_frame(1))
        assert b.recv(1.0) is not None
        time.sleep(0.05)                           # the tap has connected its sockets
        inet = set().union(*(_inodes_in(t) for t in ("tcp", "tcp6", "udp", "udp6", "raw", "raw6")))
        unix = _inodes_in("unix")
        for pid in (hub.pid, os.getpid()):
            mine = _socket_inodes(pid)
            assert not mine & inet, f"process {pid} has a network socket"
        hub_sockets = _socket_inodes(hub.pid)
        assert len(hub_sockets & unix) >= 3        # its own, one per member
    finally:
        a.shutdown()
        b.shutdown()
        hub.send_signal(signal.SIGTERM)
        hub.wait(30)


def test_bus_config_names_the_channel_directory(tmp_path):
    assert bus_config("hmw_ipc", str(tmp_path / "x")) == {
        "interface": "hmw_ipc",
        "channel": str(tmp_path / "x"),
    }
    assert bus_config("hmw_ipc", "hmw")["channel"] == str(channel_dir("hmw"))
    assert channel_dir("hmw").name == "hmw" and channel_dir("hmw").parent.name == f"hmw-ipc-{os.getuid()}"
    with pytest.raises(Exception, match="channel"):
        bus_config("hmw_ipc", ".")


def test_the_study_measures_each_candidate_against_raw():
    from tools.studies.bus_study import study

    res = study(n=60, candidates=("raw", "ipc"), placements=("unpinned",), rounds=2, progress=False)
    rows = {r["candidate"]: r for r in res["rows"]}
    assert set(rows) == {"raw", "ipc"} and rows["raw"]["p50_vs_raw"] == 1.0
    for r in rows.values():
        assert r["n"] == 60 and 0 < r["p50"] <= r["p99"] <= r["max"]
    assert rows["ipc"]["p50_vs_raw"] == pytest.approx(rows["ipc"]["p50"] / rows["raw"]["p50"])


def test_a_lockstep_log_keeps_its_order_when_a_sender_is_held_up(tmp_path, monkeypatch):
    """A sender preempted between stamping a frame and sending it (a busy machine): in
    lockstep the tap writes a frame only once every sender has sent past it, so the late
    frame still goes in its place; realtime's 10 ms hold would have written it late."""
    import types

    from link.wire import ipc_bus
    from link.wire.ipc_bus import IpcTap

    clock = [time.monotonic_ns()]
    fake = types.SimpleNamespace(**{k: getattr(time, k) for k in dir(time) if not k.startswith("_")})
    fake.monotonic_ns = lambda: clock[0]
    monkeypatch.setattr(ipc_bus, "time", fake)
    ch = tmp_path / "bus"
    tap = IpcTap(str(ch), sim=True)
    a, b = _buses(ch, 2)
    try:
        logged = []
        tap.poll()                                        # the tap connects to both members

        def send(bus, i, at_ms):
            clock[0] = t0 + at_ms * 1_000_000
            bus.send(_frame(i))
            clock[0] = t0 + 100 * 1_000_000              # the tap polls after all of it (10 ms hold: past)
            logged.extend(tap.poll())

        t0 = clock[0]
        send(a, 0, 0)
        send(b, 1, 10)
        send(b, 2, 70)                                    # a stamped frame 3 at 50 ms but was held up ...
        send(a, 3, 50)                                    # ... and sends it only now
        send(a, 4, 90)
        logged.extend(tap.poll(final=True))
        assert [m.data[0] for m in logged] == [0, 1, 3, 2, 4]
        assert tap.counts()["late"] == 0
    finally:
        a.shutdown()
        b.shutdown()


class _CountingSocket:
    """A member's socket, its reads counted (every other call passed on)."""

    def __init__(self, sock):
        self.sock, self.reads = sock, 0

    def recv_into(self, *args):
        self.reads += 1
        return self.sock.recv_into(*args)

    def __getattr__(self, name):
        return getattr(self.sock, name)


def test_a_lockstep_member_reads_its_socket_only_when_a_datagram_in_it_could_matter(tmp_path):
    """Lockstep on CAN's timing: the plant queues air data and SIM_TICK at 0, SIM_TICK carrying
    its promise of 1 ms. The FSW at its 250 us phase reads the two datagrams (up to the one
    whose promise reaches 250 us) and takes both frames in bus order with their last bits'
    instants; then its drain ends without a read (nothing the plant has not yet sent can
    have crossed by 250 us: it promised 1 ms). Before, each ended on an empty read that
    raised: 4 reads instead of 2."""
    kw = {"bitrate": 1e6, "bus_clock": "sim"}
    plant, fsw = IpcBus(str(tmp_path / "c"), **kw), IpcBus(str(tmp_path / "c"), **kw)
    try:
        plant.recv(0.05)  # the FSW's hello: the plant's next send finds it
        fsw.advance(250_000)
        plant.set_time_ns(0)
        air = bytes.fromhex("841384bb471bc6")
        plant.send(can.Message(arbitration_id=0x100, data=air, is_extended_id=False))
        plant.promise_next(1_000_000)
        plant.send(can.Message(arbitration_id=0x020, data=b"\x01\x02\x03", is_extended_id=False))
        fsw._sock = counted = _CountingSocket(fsw._sock)
        assert fsw.reached(250_000) and fsw.known_ns() == 1_000_000
        fsw.set_time_ns(250_000)
        got = []
        while (m := fsw.recv(0.0)) is not None:
            got.append(m)
        assert [m.arbitration_id for m in got] == [0x020, 0x100]  # SIM_TICK wins the bus first
        assert got[0].timestamp < got[1].timestamp <= 250e-6
        assert counted.reads == 2
    finally:
        fsw._sock = getattr(fsw._sock, "sock", fsw._sock)
        plant.shutdown()
        fsw.shutdown()
