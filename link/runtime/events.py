"""A node's events: bounded, rate-limited, in slots allocated at start-up.

An event is (t_s, kind, text): a mode change, a fault, a slip. A storm of one kind (a
slow machine slipping every tick, a bus dropping every frame) must neither grow memory
nor flood the log or the ground station, so each kind may record at most ``per_kind_per_s``
events per second of the node's own time; beyond that they are only counted. Callers on
the hot path ask ``admit(kind, t_s)`` before they format a text, so a refused event costs
a dict lookup and two integer updates and builds no string.

The last ``capacity`` recorded events are kept (a ring); every event, recorded or not, is
counted by kind, so the summary says what the ring no longer holds.
"""

from __future__ import annotations

DEFAULT_CAPACITY = 1024
DEFAULT_PER_KIND_PER_S = 10


class EventLog:
    __slots__ = ("capacity", "per_kind_per_s", "_slots", "seq", "_window", "counts", "suppressed")

    def __init__(self, capacity: int = DEFAULT_CAPACITY, per_kind_per_s: int = DEFAULT_PER_KIND_PER_S):
        self.capacity = max(1, capacity)
        self.per_kind_per_s = per_kind_per_s
        self._slots: list = [None] * self.capacity    # (t_s, kind, text), by seq % capacity
        self.seq = 0                                  # events recorded so far
        self._window: dict[str, list] = {}            # kind -> [window start (s), recorded in it]
        self.counts: dict[str, int] = {}              # kind -> every event of that kind
        self.suppressed: dict[str, int] = {}          # kind -> those not recorded (rate limit)

    def admit(self, kind: str, t_s: float) -> bool:
        """Count an event of ``kind`` at ``t_s``; True if it may be recorded (then call
        ``record``), False if the kind is over its rate (counted as suppressed)."""
        self.counts[kind] = self.counts.get(kind, 0) + 1
        w = self._window.get(kind)
        if w is None:
            w = self._window[kind] = [t_s, 0]
        elif t_s - w[0] >= 1.0 or t_s < w[0]:
            w[0], w[1] = t_s, 0
        if w[1] >= self.per_kind_per_s:
            self.suppressed[kind] = self.suppressed.get(kind, 0) + 1
            return False
        w[1] += 1
        return True

    def record(self, t_s: float, kind: str, text: str) -> None:
        """Store an admitted event."""
        self._slots[self.seq % self.capacity] = (t_s, kind, text)
        self.seq += 1

    def add(self, t_s: float, kind: str, text: str) -> bool:
        """admit + record, for events whose text costs nothing to build."""
        if self.admit(kind, t_s):
            self.record(t_s, kind, text)
            return True
        return False

    def get(self, i: int) -> tuple | None:
        """Event number ``i`` (0-based, in recording order), or None if the ring no longer has it."""
        if i < self.seq - self.capacity or i >= self.seq:
            return None
        return self._slots[i % self.capacity]

    def __len__(self) -> int:
        return self.seq

    def kept(self) -> list[dict]:
        """The recorded events still in the ring, oldest first, as the summaries write them."""
        lo = max(0, self.seq - self.capacity)
        return [{"t_s": e[0], "kind": e[1], "text": e[2]} for e in (self._slots[i % self.capacity]
                                                                   for i in range(lo, self.seq))]

    def report(self) -> dict:
        """The counts behind the list: every kind's total, and what was not kept."""
        return {"counts": dict(self.counts), "suppressed": dict(self.suppressed),
                "overwritten": max(0, self.seq - self.capacity)}
