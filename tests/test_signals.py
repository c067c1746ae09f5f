"""Frame signals by name (link.wire.signals): every frame of the DBC, each signal at its
codec's position, and the nodes never index a frame's values by a bare number."""

import re
from pathlib import Path

from link.wire import signals
from link.wire.can_db import database
from link.wire.codec import codec

ROOT = Path(__file__).resolve().parents[1]


def test_every_frame_names_its_signals_in_codec_order():
    assert set(signals.FRAMES) == {m.name for m in database().messages}
    for name, f in signals.FRAMES.items():
        assert getattr(signals, name) is f
        assert [getattr(f, s) for s in codec(name).signals] == list(range(len(codec(name).signals)))
        assert "counter" not in f.names and "checksum" not in f.names


def test_the_nodes_name_every_signal_they_read_or_write():
    positional = re.compile(r"\.values\[\d")
    found = [
        f"{p.relative_to(ROOT)}:{i}"
        for pkg in ("flightsw", "plant_sim")
        for p in sorted((ROOT / pkg).rglob("*.py"))
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if positional.search(line)
    ]
    assert found == []
