"""Real-time services both nodes use: the scheduling set-up and the wait for a deadline.

``setup_realtime`` asks for SCHED_FIFO, CPU affinity and locked memory, and falls back
gracefully: each request that fails is reported, none is fatal. ``wait_until`` sleeps to
a little before an absolute deadline on the monotonic clock, then spins to it (a Linux
sleep wakes 50-100 us late without a real-time policy; the spin takes the rest).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc
import os
import time

MCL_CURRENT, MCL_FUTURE = 1, 2
DEFAULT_SPIN_NS = 300_000


def setup_realtime(priority: int | None, cpus: list[int] | None, lock_memory: bool) -> dict:
    """Apply what is asked; return {"policy", "priority", "cpus", "mlock", "notes"}."""
    notes = []
    policy, prio = "SCHED_OTHER", 0
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            policy, prio = "SCHED_FIFO", priority
        except (PermissionError, OSError) as exc:
            notes.append(f"SCHED_FIFO {priority} refused ({exc.strerror or exc}); default scheduler")
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
        except OSError as exc:
            notes.append(f"affinity {cpus} refused ({exc.strerror or exc})")
    mlock = False
    if lock_memory:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
                mlock = True
            else:
                notes.append(f"mlockall refused ({os.strerror(ctypes.get_errno())})")
        except OSError as exc:
            notes.append(f"mlockall unavailable ({exc})")
    return {"policy": policy, "priority": prio, "cpus": sorted(os.sched_getaffinity(0)),
            "mlock": mlock, "notes": notes}


def freeze_gc() -> None:
    """After start-up: move every object to the permanent generation, no more collections
    of it in the loop (the loop itself creates no cycles)."""
    gc.collect()
    gc.freeze()
    gc.disable()


def wait_until(deadline_ns: int, spin_ns: int = DEFAULT_SPIN_NS) -> int:
    """Return at or just after ``deadline_ns`` (time.monotonic_ns); the wake-up time."""
    now = time.monotonic_ns()
    ahead = deadline_ns - now - spin_ns
    if ahead > 0:
        time.sleep(ahead * 1e-9)
    now = time.monotonic_ns()
    while now < deadline_ns:
        now = time.monotonic_ns()
    return now


def default_cpu(role: str) -> list[int] | None:
    """Pin the FSW to the last CPU and the plant to the first, when there are two or more."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        return None
    return [cpus[-1]] if role == "fsw" else [cpus[0]]


def apply_and_report(node: str, priority: int | None, cpus: list[int] | None) -> dict:
    """setup_realtime, with one log line saying what the node got (and why not, if not)."""
    sched = setup_realtime(priority, cpus, priority is not None)
    notes = "".join(f"; {n}" for n in sched["notes"])
    print(f"hmw {node}: {sched['policy']} priority {sched['priority']}, cpus {sched['cpus']}, "
          f"mlock {sched['mlock']}{notes}", flush=True)
    return sched


def die_with_parent() -> None:
    """In a child, before exec: have the kernel send SIGTERM if the parent dies
    (PR_SET_PDEATHSIG), so that no process of a run is ever left behind."""
    import signal

    try:
        ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True).prctl(1, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


ALLOWED_CPUS_ENV = "HMW_ALLOWED_CPUS"    # set by `hmw run`: the CPUs of the flight (a user's taskset)
BASE_NICE_ENV = "HMW_BASE_NICE"  # set by `hmw run`: its own niceness, which helper processes go back to


def become_background(node_cpus: set[int] | None = None) -> None:
    """A helper process (or thread) of a real-time node (telemetry, log writer): default
    policy, the launcher's niceness (``HMW_BASE_NICE``), off the node's CPU (``node_cpus``,
    else the CPUs it inherited) when the flight has another (``HMW_ALLOWED_CPUS`` from
    `hmw run`, else all), so it never takes time from the loop it serves."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
    back_to_base_nice()
    try:
        mine = set(node_cpus) if node_cpus else os.sched_getaffinity(0)
        allowed = {int(c) for c in os.environ.get(ALLOWED_CPUS_ENV, "").split(",") if c.strip().isdigit()}
        others = (allowed or set(range(os.cpu_count() or 1))) - mine
        if others:
            os.sched_setaffinity(0, others)
    except OSError:
        pass


def back_to_base_nice() -> None:
    """The niceness of `hmw run` (``HMW_BASE_NICE``), never below the present one: a
    process started at a lower niceness (topology: the nodes, the recorder's start) goes
    back once what the flight waits for is done, and its helpers do not inherit it."""
    base = os.environ.get(BASE_NICE_ENV, "")
    if base.lstrip("-").isdigit():
        try:
            os.setpriority(os.PRIO_PROCESS, 0, max(int(base), os.getpriority(os.PRIO_PROCESS, 0)))
        except OSError:
            pass


def process_start_monotonic() -> float:
    """When this process was created, on the monotonic clock (Linux: its start time in
    /proc/self/stat, in clock ticks since boot; CLOCK_BOOTTIME counts from boot too)."""
    import time
    from pathlib import Path

    try:
        fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        started = int(fields[19]) / os.sysconf("SC_CLK_TCK")
        age = time.clock_gettime(time.CLOCK_BOOTTIME) - started
        return time.monotonic() - age
    except (OSError, IndexError, ValueError):
        return time.monotonic()


@functools.lru_cache(maxsize=1)
def _libc():
    """The C library, found once (ctypes.util.find_library runs ldconfig)."""
    return ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)


def return_large_allocations() -> None:
    """A helper process that copies large blocks each batch (the log writer, the recorder):
    have glibc serve every allocation above 128 KiB with its own mapping, returned to the
    system when freed. By default glibc raises that threshold to the largest block freed so
    far, and later blocks of that size come from the heap, which does not shrink: resident
    memory that climbs with the batches (measured: docs/performance.md, long flights)."""
    try:
        _libc().mallopt(-3, 128 * 1024)   # M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        pass


def release_free_heap() -> None:
    """Give the free pages inside glibc's heap back to the system (malloc_trim(0)). A helper
    that allocates and frees many small blocks as it goes (the recorder: a few kB per
    entity and read) leaves free holes between the blocks still in use; glibc keeps them,
    and they add up to resident memory that climbs with the flight (docs/performance.md,
    60-minute soak). Costs a walk of the free lists: call it every few seconds, not per tick."""
    try:
        _libc().malloc_trim(0)
    except (OSError, AttributeError):
        pass
