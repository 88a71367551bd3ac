"""tools.daemon_process: the child-process daemon the demo, the benchmarks and the end-to-end tests run."""
import shutil
import tempfile
from pathlib import Path

import pytest

from test_daemon_support import write_config
from tools.client import Client
from tools.daemon_process import DaemonProcess, DaemonStartError


@pytest.fixture
def home():
    path = Path(tempfile.mkdtemp(prefix="dnp", dir="/tmp"))  # short: ipc socket paths are limited
    yield path
    shutil.rmtree(path, ignore_errors=True)


def config_in(home: Path) -> Path:
    path = home / "dnctl.toml"
    write_config(path, {"sim": {"clock": "lockstep"},
                        "daemon": {"runtime_dir": str(home / "run"), "state_dir": str(home / "state")}})
    return path


@pytest.mark.parametrize("healthy", [False, True])
def test_ready_means_it_answers_and_a_stop_is_sigterms_clean_exit(home, healthy):
    from daemon.config import load_config

    daemon = DaemonProcess(config_in(home), home / "daemon.log", healthy=healthy)
    with daemon:
        with Client.from_config(load_config(daemon.config_path), timeout_s=2.0, attempts=1) as client:
            status = client.call("status")  # at once: ready is never before the socket serves
        assert status["mode"] == "IDLE" and (status["healthy"] or not healthy)
    assert daemon.process.returncode == 0 and "serving" in daemon.log()


def test_a_daemon_that_exits_while_starting_is_an_error_with_its_log(home):
    (home / "blocker").write_text("a file where the runtime directory's parent goes")
    config = home / "dnctl.toml"
    write_config(config, {"sim": {"clock": "lockstep"}, "daemon": {"runtime_dir": str(home / "blocker" / "run"),
                                                                   "state_dir": str(home / "state")}})
    with pytest.raises(DaemonStartError, match="exited with") as raised:
        with DaemonProcess(config, home / "daemon.log", start_timeout_s=60):
            pass
    assert "blocker" in str(raised.value)  # the log's tail says why
