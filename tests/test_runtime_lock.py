"""One daemon per runtime dir (daemon.runtime_lock), and what its lock tells the tools: torque-off does
not open a bus a daemon holds, and a client tells a daemon that ended from one that does not answer."""
from __future__ import annotations

import os

import pytest

from daemon import runtime_lock
from daemon.config import load_config
from drivers.errors import ConfigError
from tools.cli import main
from tools.client import Client, DaemonUnavailable


def private_dir(tmp_path):
    directory = tmp_path / "run"
    directory.mkdir(mode=0o700)
    return directory


def test_the_holder_is_the_locking_process_until_it_lets_go(tmp_path):
    directory = private_dir(tmp_path)
    assert runtime_lock.holder(directory) is None  # no lock file yet
    fd = runtime_lock.acquire(directory)
    assert runtime_lock.holder(directory) == str(os.getpid())
    with pytest.raises(ConfigError, match=f"another dnctl daemon \\(pid {os.getpid()}\\)"):
        runtime_lock.acquire(directory)
    os.close(fd)  # as the kernel does when the daemon dies, however it dies
    assert runtime_lock.holder(directory) is None  # the file stays, the lock does not
    assert runtime_lock.left_behind(directory)


def test_a_lock_file_an_older_dnctl_made_private_is_opened_to_the_group(tmp_path):
    directory = private_dir(tmp_path)
    (directory / runtime_lock.LOCK_NAME).touch(mode=0o600)
    os.close(runtime_lock.acquire(directory))
    assert oct((directory / runtime_lock.LOCK_NAME).stat().st_mode & 0o777) == "0o640"


def test_a_daemon_starting_while_a_client_looks_waits_for_it(tmp_path):
    import fcntl
    import threading
    directory = private_dir(tmp_path)
    os.close(runtime_lock.acquire(directory))
    looking = os.open(directory / runtime_lock.LOCK_NAME, os.O_RDONLY)
    fcntl.flock(looking, fcntl.LOCK_SH)  # what holder() holds for an instant, here for 0.2 s
    threading.Timer(0.2, os.close, (looking,)).start()
    os.close(runtime_lock.acquire(directory))  # no "another daemon is running"


def test_torque_off_refuses_while_a_daemon_holds_the_runtime_dir(tmp_path, capsys):
    directory = private_dir(tmp_path)
    fd = runtime_lock.acquire(directory)
    try:
        assert main(["--set", f"daemon.runtime_dir={directory}", "torque-off"]) == 2
        error = capsys.readouterr().err
        assert f"a dnctl daemon (pid {os.getpid()}) is running with {directory} and holds the motors" in error
    finally:
        os.close(fd)
    assert main(["--set", f"daemon.runtime_dir={directory}", "torque-off"]) == 0  # the sim bus, no daemon
    assert "torque off" in capsys.readouterr().out


def client_for(directory) -> Client:
    config = load_config(None, [f"daemon.runtime_dir={directory}"])
    return Client.from_config(config, timeout_s=0.2, attempts=2)


def test_a_client_tells_a_daemon_that_ended_from_one_that_does_not_answer(tmp_path):
    directory = private_dir(tmp_path)
    (directory / "command.sock").touch()  # what a killed daemon leaves: its socket file, an unheld lock
    fd = runtime_lock.acquire(directory)
    os.close(fd)
    with client_for(directory) as client, pytest.raises(DaemonUnavailable, match="left from a daemon that ended"):
        client.call("status")
    assert client.retries == 0  # no daemon can answer: nothing to wait for
    (directory / runtime_lock.LOCK_NAME).unlink()  # no lock file proves nothing (a cleaner took it): try
    with client_for(directory) as client, pytest.raises(DaemonUnavailable, match="no reply after 2 attempts"):
        client.call("status")
    fd = runtime_lock.acquire(directory)  # a daemon holds the dir but never answers (stalled, SIGSTOP)
    try:
        with client_for(directory) as client, pytest.raises(DaemonUnavailable) as unavailable:
            client.call("status")
        assert f"the dnctl daemon (pid {os.getpid()})" in str(unavailable.value)
        assert "does not answer (no reply after 2 attempts" in str(unavailable.value)
    finally:
        os.close(fd)
