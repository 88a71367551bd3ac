"""What `dnctl check` reports: one Finding per check, ok, warn or FAIL, with what was found and the fix.

Backends with set-up to check before they are opened (a serial port, a USB link) name a preflight hook in
drivers.registry; it takes the backend's config section and yields Findings.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass


class Level(enum.Enum):
    OK = "ok"
    WARN = "warn"
    FAIL = "FAIL"


@dataclass(frozen=True)
class Finding:
    level: Level
    topic: str
    text: str

    def line(self) -> str:
        return f"{self.level.value:<5} {self.topic:<9} {self.text}"


def described(error: Exception) -> str:
    """dnctl's own errors say what to do; any other names its type too."""
    from drivers.errors import DnctlError
    return str(error) if isinstance(error, DnctlError) else f"{type(error).__name__}: {error}"
