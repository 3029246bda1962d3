"""Errors that turret raises for bad input. Each message names the problem and the fix."""


class TurretError(Exception):
    """Base class of every error turret raises on purpose."""


class UnknownEnvError(TurretError, KeyError):
    """An env id that turret does not know."""

    def __str__(self) -> str:  # KeyError would otherwise quote the message
        return str(self.args[0])


class UnsupportedModelError(TurretError, ValueError):
    """An MJCF model that cannot become a turret robot (and why)."""


class ConfigError(TurretError, ValueError):
    """An invalid configuration value."""


class CheckpointError(TurretError, ValueError):
    """A missing, corrupt or mismatched checkpoint or run directory."""


class MJCFNotFoundError(TurretError, FileNotFoundError):
    """An MJCF path that does not exist."""
