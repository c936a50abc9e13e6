"""Typed errors. Library callers catch these; the CLI turns each into one line and an exit code."""


class RodservoError(Exception):
    """Base class of every error rodservo raises on purpose."""

    exit_code = 1


class ConfigError(RodservoError, ValueError):
    """Bad configuration or other bad input (file, key, value, what is allowed). Exit code 2."""

    exit_code = 2


class InputError(ConfigError):
    """A bad input file (model, dataset, target) or command-line value. Exit code 2."""


class RodUnreachable(RodservoError, ValueError):
    """The grippers' poses cannot hold an inextensible rod (too far apart for its length)."""


class Fault(RodservoError):
    """A fault that ends a run: the robots are stopped and the run exits 1 with this reason."""

    def __init__(self, reason: str, source: str = ""):
        super().__init__(reason)
        self.reason = reason
        self.source = source


class DriverError(Fault):
    """A robot or camera driver failed (lost connection, protective stop, timeout...)."""
