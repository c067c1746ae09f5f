"""One exception hierarchy for everything that crosses the interface.

Bad input from a file, an argument, the bus or the ground station is reported with one
of these, naming the field, and never as a bare traceback.
"""


class HmwError(Exception):
    """Base of every error this project raises on purpose."""


class BusDown(HmwError):
    """The bus went away (hub closed, adapter unplugged)."""


class DataFileError(HmwError, ValueError):
    """A data file (vehicle, scenario) is missing a field or holds a bad value.

    The message names the file and the field, e.g. ``vehicle.toml: mass.total_kg: ...``.
    """

    def __init__(self, source: str, field: str, problem: str):
        self.source = source
        self.field = field
        self.problem = problem
        super().__init__(f"{source}: {field}: {problem}")


class ParameterError(HmwError, ValueError):
    """A parameter value was refused (unknown name, non-finite, out of range)."""

    def __init__(self, name: str, problem: str):
        self.name = name
        self.problem = problem
        super().__init__(f"parameter {name}: {problem}")


class SettingsError(HmwError, ValueError):
    """A node's settings record holds a bad value; the message starts with the field."""
