"""One daemon per runtime directory: ``DIR/daemon.lock``, held (flock) for the daemon's lifetime and
holding its pid. The kernel drops a flock when its process dies, however it dies, so a lock file that is
not held means no daemon runs there, whatever files a killed one left behind."""
from __future__ import annotations

import fcntl
import os
import time
from pathlib import Path
from typing import Optional

from drivers.errors import ConfigError

LOCK_NAME = "daemon.lock"
UNKNOWN = "?"
# holder() takes a shared lock for an instant to look; a daemon starting in that instant tries again.
ACQUIRE_RETRY_S = 1.0


def acquire(directory: Path) -> int:
    """Hold ``directory/daemon.lock`` and write our pid into it; the open descriptor (close it to release).
    Raises ConfigError naming the holder if another daemon has it. Without the lock a second daemon's ipc
    bind would silently take the sockets of the first."""
    fd = os.open(Path(directory) / LOCK_NAME, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o640)
    deadline = time.monotonic() + ACQUIRE_RETRY_S
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            if time.monotonic() < deadline:
                time.sleep(0.01)
                continue
            holder_pid = os.pread(fd, 32, 0).decode(errors="replace").strip() or UNKNOWN
            os.close(fd)
            raise ConfigError("daemon.runtime_dir", f"another dnctl daemon (pid {holder_pid}) is running with "
                                                    f"{directory}; stop it or give this one another "
                                                    "runtime_dir") from None
    os.fchmod(fd, 0o640)  # also a file an older dnctl made 0600: the group's clients may look (holder)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def holder(directory: Path) -> Optional[str]:
    """The pid (as written) of the daemon running with ``directory``; None when no daemon holds the lock
    (no lock file, or one a finished daemon left); UNKNOWN when that cannot be told (the lock file is not
    readable by us, or holds no pid yet)."""
    try:
        fd = os.open(Path(directory) / LOCK_NAME, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        return None
    except OSError:
        return UNKNOWN
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)  # granted only if no daemon holds it exclusively
        except BlockingIOError:
            return os.pread(fd, 32, 0).decode(errors="replace").strip() or UNKNOWN
        return None
    finally:
        os.close(fd)  # releases the shared lock, if we got it


def left_behind(directory: Path) -> bool:
    """True when ``directory`` has a lock file that no daemon holds: the daemon that made it has ended (a
    missing lock file proves nothing: a cleaner may have taken it, or the daemon uses another directory)."""
    return (Path(directory) / LOCK_NAME).exists() and holder(directory) is None
