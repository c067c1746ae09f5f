"""The CAN database (link/data/hmw.dbc): the single source of truth for every frame; its CAN FD
variant (link/data/hmw_fd.dbc, link.wire.packed) packs a tick's plant frames into one."""

from functools import lru_cache
from importlib import resources
from pathlib import Path

import cantools

from link.wire.can_timing import Frame, fd_worst_case_bits, response_times, worst_case_bits
from link.wire.protocol import DEFAULT_RATE_HZ

DBC_FILE = Path(str(resources.files("link") / "data" / "hmw.dbc"))
FD_DBC_FILE = Path(str(resources.files("link") / "data" / "hmw_fd.dbc"))


@lru_cache(maxsize=1)
def database() -> cantools.database.can.Database:
    return cantools.database.load_file(str(DBC_FILE))


@lru_cache(maxsize=1)
def fd_database() -> cantools.database.can.Database:
    return cantools.database.load_file(str(FD_DBC_FILE))


def _all_messages():
    """Every frame of both DBCs (their ids are the same frame or distinct)."""
    return {m.frame_id: m for db in (fd_database(), database()) for m in db.messages}.values()


@lru_cache(maxsize=1)
def frame_names() -> dict[int, str]:
    """Frame id -> the DBCs' name (the classic DBC's frames and the FD DBC's packed one)."""
    return {m.frame_id: m.name for m in _all_messages()}


@lru_cache(maxsize=1)
def frame_transmitters() -> dict[int, str]:
    """Frame id -> the node that sends it (the DBCs' transmitter: FSW, PLANT)."""
    return {m.frame_id: m.senders[0] for m in _all_messages() if m.senders}


def signal_resolution(frame: str, signal: str) -> float:
    """Scale (one LSB, in the signal's unit) of a signal of the DBC."""
    return float(database().get_message_by_name(frame).get_signal_by_name(signal).scale)


def cycle_time_s(frame: str) -> float:
    """The frame's GenMsgCycleTime, in seconds."""
    return database().get_message_by_name(frame).cycle_time * 1e-3


def bus_load(control_rate_hz: float = DEFAULT_RATE_HZ, lockstep: bool = True, bitrate: float = 1e6) -> dict:
    """Worst-case bus load at the configured rates: each frame at its GenMsgCycleTime, the
    control-rate frames (cycle 1 ms) at the control rate; SIM_TICK only in lockstep."""
    rows = []
    for m in sorted(database().messages, key=lambda m: m.frame_id):
        if m.name == "SIM_TICK" and not lockstep:
            continue
        rate = control_rate_hz if m.cycle_time == 1 else 1000.0 / m.cycle_time
        bits = worst_case_bits(m.length)
        rows.append(
            {
                "id": m.frame_id,
                "name": m.name,
                "dlc": m.length,
                "cycle_ms": m.cycle_time,
                "rate_hz": rate,
                "bits": bits,
                "bit_s": bits * rate,
            }
        )
    total = sum(r["bit_s"] for r in rows)
    return {"rows": rows, "bit_s": total, "load": total / bitrate}


SENSOR_FRAMES = ("PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS")  # the FSW's inputs of a tick
PACKED_SENSORS = "PLANT_SENSORS_FD"  # the FD DBC's frame holding them (link.wire.packed)


def dbc_database(dbc: str = "classic") -> cantools.database.can.Database:
    """The CAN database of ``dbc``: classic (link/data/hmw.dbc) or fd (link/data/hmw_fd.dbc)."""
    return fd_database() if dbc == "fd" else database()


def schedule(
    bitrate: float = 1e6,
    fd: bool = False,
    data_bitrate: float = 5e6,
    lockstep: bool = False,
    control_rate_hz: float = DEFAULT_RATE_HZ,
    dbc: str = "classic",
) -> dict:
    """The DBC's frames at their rates (GenMsgCycleTime; the 1 ms frames at the control
    rate; SIM_TICK only in lockstep): worst-case transmission time, response time against
    the period as deadline, utilisation, and the smallest FSW phase offset after the plant's
    tick at which every sensor frame of the tick has arrived (their worst-case response).
    ``dbc``: the classic DBC's frames, or the FD DBC's (its packed frame holds the sensors)."""
    frames = []
    for m in sorted(dbc_database(dbc).messages, key=lambda m: m.frame_id):
        if m.name == "SIM_TICK" and not lockstep:
            continue
        period = 1.0 / control_rate_hz if m.cycle_time == 1 else m.cycle_time * 1e-3
        if fd:
            nom, dat = fd_worst_case_bits(m.length)
            c = nom / bitrate + dat / data_bitrate
        else:
            c = worst_case_bits(m.length) / bitrate
        frames.append(Frame(m.name, m.frame_id, period, c, period, 0.0, (m.senders or [""])[0]))
    r = response_times(frames, 1.0 / bitrate)
    inputs = (*SENSOR_FRAMES, PACKED_SENSORS)
    sensors = [r[f.name] for f in frames if f.name in inputs]
    burst = sum(f.c_s for f in frames if f.name in inputs)  # the tick's own sensor frames alone
    rows = [
        {
            "name": f.name,
            "id": f.can_id,
            "sender": f.sender,
            "period_s": f.period_s,
            "c_s": f.c_s,
            "response_s": r[f.name],
            "deadline_s": f.deadline_s,
            "meets": r[f.name] <= f.deadline_s + 1e-12,
        }
        for f in frames
    ]
    return {
        "bitrate": bitrate,
        "fd": fd,
        "dbc": dbc,
        "data_bitrate": data_bitrate if fd else None,
        "lockstep": lockstep,
        "control_rate_hz": control_rate_hz,
        "utilisation": sum(f.c_s / f.period_s for f in frames),
        "rows": rows,
        "sensor_offset_s": max(sensors) if sensors else 0.0,
        "sensor_burst_s": burst,
        "missing": [x["name"] for x in rows if not x["meets"]],
    }


def _print_table() -> None:
    """`python -m link.wire.can_db`: the frame table and the bus-load budget (docs/link.md)."""
    for lockstep in (True, False):
        b = bus_load(lockstep=lockstep)
        print(
            f"\n{'lockstep' if lockstep else 'realtime'} at 1 kHz, classic CAN 1 Mbit/s, worst-case stuffing"
        )
        print(f"{'id':>6} {'frame':<18} {'dlc':>3} {'cycle':>6} {'rate':>6} {'bits':>5} {'kbit/s':>7}")
        for r in b["rows"]:
            print(
                f"0x{r['id']:03X} {r['name']:<18} {r['dlc']:>3} {r['cycle_ms']:>4}ms {r['rate_hz']:>6.0f} "
                f"{r['bits']:>5} {r['bit_s'] / 1e3:>7.2f}"
            )
        print(f"total {b['bit_s'] / 1e3:.2f} kbit/s = {100 * b['load']:.1f} % of 1 Mbit/s")


if __name__ == "__main__":
    _print_table()
