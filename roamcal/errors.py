"""Typed errors: one class per layer; the CLI turns any of them into one line and exit 2."""


class RoamcalError(Exception):
    """Base class of every error roamcal reports to the user as bad input."""


class ConfigError(RoamcalError):
    """The config file is wrong: names the file, the key path and what was expected."""

    def __init__(self, path: str, key: str, message: str) -> None:
        self.path = path
        self.key = key
        where = f"{path}: {key}" if key else path
        super().__init__(f"{where}: {message}")


class LogReadError(RoamcalError):
    """A log file (MCAP, bag, CSV) cannot be read as asked."""

    def __init__(self, path: str, message: str, topic: str | None = None) -> None:
        self.path = path
        self.topic = topic
        where = f"{path} [{topic}]" if topic else path
        super().__init__(f"{where}: {message}")


class SolveError(RoamcalError):
    """The log does not hold enough to solve (no motion, too short, degenerate)."""


class GateFailed(RoamcalError):
    """A quality gate failed (exit code 1, not 2)."""
