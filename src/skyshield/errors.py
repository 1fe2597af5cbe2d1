"""Exceptions raised by SkyShield. The CLI turns each into one line and exit code 2."""


class SkyShieldError(Exception):
    """Base class of every error SkyShield raises on purpose."""


class ConfigError(SkyShieldError, ValueError):
    """An invalid configuration, scenario file, argument or value, named in the message."""


class CheckpointError(SkyShieldError):
    """A checkpoint that is missing, corrupted, truncated or does not match."""
