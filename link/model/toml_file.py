"""The one TOML loader of the project's data files (vehicle, scenarios, campaigns): a
document, checked for its schema version, or a DataFileError that names the file and the
field."""

from __future__ import annotations

import tomllib
from pathlib import Path

from link.errors import DataFileError


def load_toml(path: str | Path, schema: int | None = 1) -> dict:
    """The document in ``path``; ``schema``: the version its ``schema`` key must hold (None:
    no check)."""
    path = Path(path)
    source = path.name
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except (FileNotFoundError, IsADirectoryError):
        raise DataFileError(str(path), "(file)", "no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise DataFileError(source, "(syntax)", str(exc)) from None
    except UnicodeDecodeError as exc:
        raise DataFileError(source, "(encoding)", f"not UTF-8 text: {exc}") from None
    if schema is not None and doc.get("schema") != schema:
        raise DataFileError(source, "schema", f"expected {schema}, got {doc.get('schema')!r}")
    return doc
