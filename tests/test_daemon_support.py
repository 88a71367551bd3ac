"""Helpers for the tests that run the real daemon process (no tests here).

``DaemonProcess`` writes a TOML config into a private directory (short /tmp path: ipc socket paths are
limited to 107 bytes), starts the daemon on it (tools.daemon_process, as the demo and the benchmarks do;
DNCTL_CONFIG points at it for the clients) and waits until its `status` is healthy. ``dnctl(...)`` runs
the real command-line client against it.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Optional

from tools.daemon_process import DNCTL, ROOT
from tools.daemon_process import DaemonProcess as ShippedDaemonProcess

START_TIMEOUT_S = 90.0


def toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return repr(value)


def write_config(path: Path, sections: dict) -> None:
    lines = []
    for section, values in sections.items():
        lines.append(f"[{section}]")
        lines += [f"{key} = {toml_value(value)}" for key, value in values.items()]
        lines.append("")
    path.write_text("\n".join(lines))


class DaemonProcess:
    """One daemon on the sim. ``sections`` are merged over the defaults below (clock, dirs, sockets)."""

    def __init__(self, clock: str = "lockstep", sections: Optional[dict] = None, env: Optional[dict] = None):
        self.home = Path(tempfile.mkdtemp(prefix="dnt", dir="/tmp"))
        self.runtime = self.home / "run"
        self.state = self.home / "state"
        config = {"sim": {"clock": clock}, "daemon": {"runtime_dir": str(self.runtime),
                                                     "state_dir": str(self.state)}}
        for section, values in (sections or {}).items():
            config.setdefault(section, {}).update(values)
        self.config_path = self.home / "dnctl.toml"
        write_config(self.config_path, config)
        self.env = {**os.environ, "DNCTL_CONFIG": str(self.config_path), "PYTHONUNBUFFERED": "1", **(env or {})}
        self.log_path = self.home / "daemon.log"
        self.process: Optional[subprocess.Popen] = None
        self._daemon: Optional[ShippedDaemonProcess] = None

    @property
    def config(self):
        from daemon.config import load_config
        return load_config(self.config_path)

    def start(self, wait: bool = True) -> "DaemonProcess":
        self._daemon = ShippedDaemonProcess(self.config_path, self.log_path, env=self.env,
                                            start_timeout_s=START_TIMEOUT_S, stop_timeout_s=30.0, healthy=True)
        self.process = self._daemon.start().process
        if wait:
            self.wait_ready()
        return self

    def wait_ready(self) -> None:
        """Until it serves and the control thread cycles (`status` healthy)."""
        self._daemon.wait_ready()

    def client(self, **kwargs):
        from tools.client import Client
        return Client.from_config(self.config, **kwargs)

    def telemetry(self, topics=(b"cycle", b"image", b"event")):
        from tools.client import Telemetry
        return Telemetry.from_config(self.config, topics=topics)

    def status(self) -> dict:
        with self.client() as client:
            return client.call("status")

    def dnctl(self, *args, timeout: float = 120, check: bool = False, **kwargs) -> subprocess.CompletedProcess:
        result = subprocess.run(DNCTL + list(args), cwd=ROOT, env=self.env, capture_output=True, text=True,
                                timeout=timeout, **kwargs)
        if check and result.returncode != 0:
            raise AssertionError(f"dnctl {' '.join(args)} failed ({result.returncode}):\n{result.stdout}\n"
                                 f"{result.stderr}")
        return result

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def signal(self, signum: int = signal.SIGTERM, timeout: float = 60) -> int:
        self.process.send_signal(signum)
        return self.process.wait(timeout)

    def stop(self) -> None:
        if self._daemon is not None:
            self._daemon.stop()

    def cleanup(self) -> None:
        exited_early = self.process is not None and self.process.poll() is not None
        self.stop()
        # Shown by pytest only when a test of this daemon failed.
        tail = "\n".join(self.log().splitlines()[-40:])
        print(f"--- daemon log ({'exited early, ' if exited_early else ''}{self.log_path}) ---\n{tail}")
        shutil.rmtree(self.home, ignore_errors=True)


def wait_until(condition, timeout: float, interval: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(interval)
    return bool(condition())


def png_bytes(image) -> bytes:
    import cv2
    import numpy as np

    ok, data = cv2.imencode(".png", np.asarray(image))
    assert ok
    return data.tobytes()
