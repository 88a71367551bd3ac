"""Where the daemon listens and who may connect: local by default, CURVE (zmq.auth) for tcp and abstract ipc."""
from __future__ import annotations

import os
import socket
import subprocess

import pytest
import zmq.auth

from daemon.config import DaemonConfig
from daemon.endpoints import is_local, prepare_runtime_dir, resolve, server_curve
from drivers.errors import ConfigError
from test_daemon_support import DNCTL, ROOT, DaemonProcess


def test_default_endpoints_are_ipc_sockets_in_the_runtime_dir(tmp_path):
    endpoints = resolve(DaemonConfig(runtime_dir=str(tmp_path)))
    assert endpoints.command == f"ipc://{tmp_path}/command.sock"
    assert endpoints.telemetry == f"ipc://{tmp_path}/telemetry.sock"
    custom = resolve(DaemonConfig(command_endpoint="tcp://127.0.0.1:5555", telemetry_endpoint="ipc:///t/x"))
    assert custom.command == "tcp://127.0.0.1:5555" and custom.telemetry == "ipc:///t/x"


def test_too_long_ipc_paths_and_non_endpoints_are_config_errors():
    with pytest.raises(ConfigError, match="longer than"):
        resolve(DaemonConfig(runtime_dir="/" + "d" * 120))
    with pytest.raises(ConfigError, match="command_endpoint"):
        resolve(DaemonConfig(command_endpoint="localhost:5555"))


@pytest.mark.parametrize("endpoint,local", [
    ("ipc:///run/dnctl/command.sock", True), ("inproc://dnctl", True), ("ipc://@dnctl", False),
    # loopback tcp: any local user can connect, as to an abstract ipc socket
    ("tcp://127.0.0.1:5555", False), ("tcp://127.8.9.1:5555", False), ("tcp://localhost:5555", False),
    ("tcp://[::1]:5555", False),
    ("tcp://0.0.0.0:5555", False), ("tcp://*:5555", False), ("tcp://192.168.1.5:5555", False),
    ("tcp://eth0:5555", False), ("tcp://lab-pc:5555", False), ("pgm://eth0;239.0.0.1:5555", False),
])
def test_what_counts_as_local(endpoint, local):
    assert is_local(endpoint) is local


def test_runtime_dir_is_created_private_and_open_ones_are_refused(tmp_path):
    made = prepare_runtime_dir(str(tmp_path / "a" / "run"))
    assert (made.stat().st_mode & 0o777) == 0o700
    group = tmp_path / "group"
    group.mkdir(mode=0o750)
    os.chmod(group, 0o750)
    prepare_runtime_dir(str(group))
    open_dir = tmp_path / "open"
    open_dir.mkdir()
    os.chmod(open_dir, 0o777)
    with pytest.raises(ConfigError, match="other users"):
        prepare_runtime_dir(str(open_dir))


def test_binding_beyond_localhost_needs_curve(tmp_path):
    config = DaemonConfig(command_endpoint="tcp://0.0.0.0:5999", telemetry_endpoint="tcp://0.0.0.0:5998")
    with pytest.raises(ConfigError, match="CURVE"):
        server_curve(config, resolve(config))
    loopback = DaemonConfig(runtime_dir=str(tmp_path), command_endpoint="tcp://127.0.0.1:5999")
    with pytest.raises(ConfigError, match="^daemon.command_endpoint: tcp://127.0.0.1:5999 is reachable by other "
                                          "users"):
        server_curve(loopback, resolve(loopback))
    with pytest.raises(ConfigError, match="both"):
        server_curve(DaemonConfig(curve_clients_dir=str(tmp_path)), resolve(config))
    assert server_curve(DaemonConfig(), resolve(DaemonConfig(runtime_dir=str(tmp_path)))) is None


@pytest.mark.parametrize("key,endpoint", [("command_endpoint", "tcp://0.0.0.0:5997"),
                                          ("telemetry_endpoint", "tcp://0.0.0.0:57240")])
def test_the_daemon_refuses_to_start_exposed_without_keys(tmp_path, key, endpoint):
    process = subprocess.run(DNCTL + ["daemon", "--set", f"daemon.runtime_dir={tmp_path}/run",
                                      "--set", f"daemon.{key}={endpoint}"],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert process.returncode == 2 and "needs CURVE keys" in process.stderr
    assert f"daemon.{key}: {endpoint} is reachable" in process.stderr  # the key that was set, not the other


def test_a_second_daemon_on_the_same_runtime_dir_is_refused():
    first = DaemonProcess().start()
    try:
        second = subprocess.run(DNCTL + ["daemon"], cwd=ROOT, env=first.env, capture_output=True, text=True,
                                timeout=60)
        assert second.returncode == 2 and "another dnctl daemon" in second.stderr
        assert first.status()["mode"] == "IDLE"  # the first one keeps its sockets
    finally:
        first.cleanup()


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def curve_daemon(tmp_path_factory):
    keys = tmp_path_factory.mktemp("keys")
    clients = keys / "clients"
    clients.mkdir()
    server_public, server_secret = zmq.auth.create_certificates(str(keys), "server")
    allowed_public, allowed_secret = zmq.auth.create_certificates(str(keys), "allowed")
    _, stranger_secret = zmq.auth.create_certificates(str(keys), "stranger")
    os.replace(allowed_public, clients / "allowed.key")
    command, telemetry = free_port(), free_port()
    # loopback: the test needs no other machine, and loopback tcp needs CURVE like any other
    daemon = DaemonProcess(sections={"daemon": {
        "command_endpoint": f"tcp://127.0.0.1:{command}", "telemetry_endpoint": f"tcp://127.0.0.1:{telemetry}",
        "curve_server_secret_key": server_secret, "curve_clients_dir": str(clients),
        "curve_client_secret_key": allowed_secret, "curve_server_public_key": server_public,
        "command_timeout_s": 1.0}})
    daemon.start()
    yield daemon, {"server_public": server_public, "stranger_secret": stranger_secret}
    daemon.cleanup()


def test_an_allowed_key_gets_commands_and_telemetry(curve_daemon):
    daemon, _ = curve_daemon
    assert daemon.dnctl("status", check=True).stdout.startswith("mode      IDLE")
    with daemon.telemetry(topics=(b"cycle",)) as telemetry:
        item = telemetry.receive(10.0)
    assert item is not None and item[0] == "cycle"


def test_no_key_or_an_unknown_key_gets_nothing(curve_daemon):
    from dataclasses import replace

    from tools.client import Client, DaemonUnavailable, Telemetry

    daemon, keys = curve_daemon
    config = daemon.config
    plain = replace(config.daemon, curve_client_secret_key="", curve_server_public_key="")
    stranger = replace(config.daemon, curve_client_secret_key=keys["stranger_secret"])
    for daemon_config in (plain, stranger):
        with Client.from_config(replace(config, daemon=daemon_config), timeout_s=1.0, attempts=2) as client:
            with pytest.raises(DaemonUnavailable):
                client.call("status")
        # telemetry too: a cycle goes out every period, and none reaches them in 2 s (the allowed key
        # gets one within 10 s above, typically at once)
        with Telemetry.from_config(replace(config, daemon=daemon_config), topics=(b"cycle", b"event")) as sub:
            assert sub.receive(2.0) is None
    assert daemon.status()["mode"] == "IDLE"
