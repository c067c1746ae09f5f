"""Settings records: a process's settings as one checked dataclass, handed over as one file.

Every process of a flight takes its settings this way: the nodes (link.runtime.settings
NodeSettings and its flightsw / plant_sim records), the hub (link.wire.hub.HubSettings),
the telemetry (flightsw.telemetry.TelemetrySettings), the log writers
(link.runtime.logstream.LogWriterSettings) and the recorder
(tools.system.recorder.RecorderSettings). The parent builds the record from the flight's
description, ``check()``s it (a SettingsError naming the field) and ``save``s it; the child
``load``s it (checked again: a hand-edited file is input too) and runs it as it is. No value
crosses a process boundary as a re-parsed command-line string.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any

from link.errors import SettingsError


class Record:
    """The file side of a settings dataclass: ``to_dict`` / ``save`` / ``from_dict`` /
    ``load``. Fields annotated ``Path`` or ``Path | None`` travel as strings."""

    def check(self):
        """Every field checked; SettingsError names the first bad one. Records override it."""
        return self

    def to_dict(self) -> dict[str, Any]:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self).items()}

    def save(self, path: Path) -> Path:
        """Written whole or not at all (a temporary file renamed over ``path``)."""
        path = Path(path)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=1))
        tmp.replace(path)
        return path

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise SettingsError(f"{unknown[0]}: not a setting of {cls.__name__}")
        paths = _path_fields(cls)
        return cls(**{k: (Path(v) if k in paths and v is not None else v) for k, v in d.items()})

    @classmethod
    def load(cls, path: Path):
        """The record a parent saved, checked again."""
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise SettingsError(f"--settings: cannot read {str(path)!r}: {exc}") from None
        if not isinstance(d, dict):
            raise SettingsError(f"--settings: {str(path)!r}: expected a JSON object")
        return cls.from_dict(d).check()


    @classmethod
    def from_command_line(cls, argv, prog: str, description: str | None = None):
        """A helper process's only argument, ``--settings FILE``: the record in FILE. A bad
        file is one line naming the field on stdout (its log) and exit 2."""
        import argparse
        import sys

        p = argparse.ArgumentParser(prog=f"python -m {prog}", description=description)
        p.add_argument("--settings", type=Path, required=True, help=f"its {cls.__name__} (JSON)")
        try:
            return cls.load(p.parse_args(argv).settings)
        except SettingsError as exc:
            print(f"{prog}: {exc}", flush=True)
            sys.exit(2)


def _path_fields(cls) -> set[str]:
    hints = typing.get_type_hints(cls)
    out = set()
    for f in dataclasses.fields(cls):
        t = hints.get(f.name)
        if t is Path or (isinstance(t, types.UnionType) and Path in typing.get_args(t)):
            out.add(f.name)
    return out
