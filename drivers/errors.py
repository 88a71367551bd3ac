"""The project's one error root and the device errors built on it.

Device errors also subclass the matching builtin so callers that only know the standard library
(``except ConnectionError``, ``except TimeoutError``) still catch them.
"""
from __future__ import annotations


class DnctlError(Exception):
    """Root of every error dnctl raises on purpose."""


def shortened(text: str, limit: int) -> str:
    """``text`` cut to its first ``limit`` characters, marked, for a message that quotes what a client sent
    (a name or path can be kilobytes long)."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


class ConfigError(DnctlError, ValueError):
    """A configuration value is wrong. ``key`` is the dotted name of the offending field."""

    def __init__(self, key: str, reason: str):
        super().__init__(f"{key}: {reason}" if key else reason)
        self.key = key
        self.reason = reason

    def under(self, prefix: str) -> "ConfigError":
        """The same error with its key placed under a section name (``motors`` + ``tau_max``)."""
        return type(self)(f"{prefix}.{self.key}" if self.key else prefix, self.reason)


class UnknownKeyError(ConfigError):
    """A configuration key that no section has (a typo): said as such by a client, which would otherwise
    report it as a setting that does not reach the daemon."""


class LifecycleError(DnctlError, RuntimeError):
    """A device was asked to do something its lifecycle state does not allow (e.g. write while passive)."""


class DeviceError(DnctlError):
    """A camera or motor bus failed. The daemon turns torque off and enters FAULT on any of these."""


class DeviceConnectionError(DeviceError, ConnectionError):
    """The device cannot be reached or went away (unplugged, port busy, wrong model)."""


class DeviceTimeoutError(DeviceError, TimeoutError):
    """The device did not answer in time (more often than the configured tolerance)."""


class MissingExtraError(DnctlError, ImportError):
    """A vendor SDK is not installed; the message names the pip extra that brings it."""

    def __init__(self, module: str, extra: str):
        super().__init__(f"the Python module '{module}' is missing: install it with "
                         f"`pip install 'dnctl[{extra}]'` (or `pip install -e '.[{extra}]'` in a checkout)")
        self.module = module
        self.extra = extra


class MotorFault(DeviceError):
    """A motor reported a hardware error or stopped answering. ``motor_id`` names it."""

    def __init__(self, motor_id: int, reason: str):
        super().__init__(f"motor {motor_id}: {reason}")
        self.motor_id = motor_id
        self.reason = reason
