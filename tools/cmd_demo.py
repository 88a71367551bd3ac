"""dnctl subcommands of this group (filled in by the issue that owns it)."""
from __future__ import annotations


def register(subparsers, common) -> None:
    """Adds no subcommands yet."""
