"""`dnctl daemon` as a child process: started on a config file, waited for until it serves, stopped with
SIGTERM as systemd stops it (torque off, the recording closed). The demo, the benchmarks and the end-to-end
tests run the daemon through it.
"""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Mapping, Optional

from drivers.errors import DnctlError

ROOT = Path(__file__).resolve().parents[1]
DNCTL = [sys.executable, "-m", "tools.cli"]


class DaemonStartError(DnctlError, RuntimeError):
    """The daemon exited, or did not answer in time, while starting; the message ends with its log's tail."""


class DaemonProcess:
    """One daemon process on ``config_path``, its stdout and stderr in ``log_path``.

    env: the child's whole environment (None: this one's). ``start()`` launches it; ``wait_ready()`` waits
    until `status` answers, and, with ``healthy``, until the control thread cycles too; ``stop()`` sends
    SIGTERM and waits (a kill after ``stop_timeout_s``). Usable as a context manager (start, wait, stop).
    """

    def __init__(self, config_path: Path, log_path: Path, env: Optional[Mapping[str, str]] = None,
                 start_timeout_s: float = 120.0, stop_timeout_s: float = 60.0, healthy: bool = False):
        self.config_path, self.log_path = Path(config_path), Path(log_path)
        self.env = None if env is None else dict(env)
        self.start_timeout_s, self.stop_timeout_s = start_timeout_s, stop_timeout_s
        self.healthy = healthy
        self.process: Optional[subprocess.Popen] = None
        self._log = None

    def start(self) -> "DaemonProcess":
        self._log = open(self.log_path, "wb")
        self.process = subprocess.Popen(DNCTL + ["daemon", "--config", str(self.config_path)], cwd=ROOT,
                                        env=self.env, stdout=self._log, stderr=subprocess.STDOUT)
        return self

    def wait_ready(self) -> None:
        """Returns once the daemon serves (and is healthy, where asked); DaemonStartError if it exits first
        or takes longer than ``start_timeout_s``."""
        from daemon.config import load_config
        from tools.client import Client, DaemonUnavailable

        config = load_config(self.config_path)
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise DaemonStartError(f"the daemon exited with {self.process.returncode}; the end of "
                                       f"{self.log_path}:\n{self.log_tail()}")
            try:
                with Client.from_config(config, timeout_s=1.0, attempts=1) as client:
                    status = client.status()  # raises DaemonUnavailable until it serves
                if status.healthy or not self.healthy:
                    return
            except DaemonUnavailable:
                pass
            time.sleep(0.2)
        raise DaemonStartError(f"the daemon did not answer within {self.start_timeout_s:g} s; the end of "
                               f"{self.log_path}:\n{self.log_tail()}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def log_tail(self, lines: int = 40) -> str:
        return "\n".join(self.log().splitlines()[-lines:])

    def stop(self) -> Optional[int]:
        """SIGTERM, then a kill after ``stop_timeout_s``; its exit status (None if it never started)."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        if self._log is not None:
            self._log.close()
            self._log = None
        return None if self.process is None else self.process.returncode

    def __enter__(self) -> "DaemonProcess":
        self.start()
        try:
            self.wait_ready()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc_info) -> None:
        self.stop()
