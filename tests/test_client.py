"""tools.client.Client against a stand-in daemon (a REP socket in this process): an interrupted call, an
oversize request."""
from __future__ import annotations

import threading

import pytest
import zmq

from daemon import protocol
from daemon.endpoints import Endpoints
from tools.client import Client, RequestTooLarge


class Interrupting:
    """A REQ socket whose first poll raises KeyboardInterrupt, as Ctrl-C does in the middle of a call."""

    def __init__(self, socket):
        self._socket = socket
        self.interrupted = False

    def poll(self, *args):
        if not self.interrupted:
            self.interrupted = True
            raise KeyboardInterrupt
        return self._socket.poll(*args)

    def __getattr__(self, name):
        return getattr(self._socket, name)


def stand_in_daemon(directory):
    """(context, endpoint, REP socket bound at DIRECTORY/command.sock): a daemon's command socket, served
    by the test itself."""
    context = zmq.Context()
    endpoint = f"ipc://{directory}/command.sock"
    socket = context.socket(zmq.REP)
    socket.bind(endpoint)
    return context, endpoint, socket


def test_a_call_interrupted_between_request_and_reply_leaves_the_client_usable(tmp_path):
    context = zmq.Context()
    server = context.socket(zmq.REP)
    server.setsockopt(zmq.LINGER, 0)
    endpoint = f"ipc://{tmp_path}/command.sock"
    server.bind(endpoint)

    def serve() -> None:  # owns ``server`` from here on; ends when the context is terminated
        try:
            while True:
                request = protocol.unpack(server.recv())
                server.send(protocol.pack({"v": protocol.PROTOCOL_VERSION, "ok": True, "cmd": request["cmd"],
                                           "id": request.get("id"), "result": {"cmd": request["cmd"]}}))
        except zmq.ContextTerminated:
            server.close(linger=0)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    sockets = []

    class Flaky(Client):
        def _open(self):
            socket = super()._open()
            sockets.append(Interrupting(socket) if not sockets else socket)
            return sockets[-1]

    client = Flaky(Endpoints(command=endpoint, telemetry=f"ipc://{tmp_path}/telemetry.sock"), timeout_s=5.0,
                   attempts=1, context=context)
    try:
        try:
            client.call("status")
            raise AssertionError("the interrupt did not propagate")
        except KeyboardInterrupt:
            pass
        # The first REQ socket still waits for its reply and could not send again: a new one is used.
        assert client.call("stop") == {"cmd": "stop"}
        assert len(sockets) == 2 and sockets[0].interrupted
    finally:
        client.close()
        context.term()
        thread.join(5)


def test_a_request_over_the_daemons_limit_is_refused_before_it_is_sent(tmp_path):
    context, endpoint, server = stand_in_daemon(tmp_path)
    try:
        client = Client(Endpoints(command=endpoint, telemetry=f"ipc://{tmp_path}/t.sock"), context=context,
                        timeout_s=0.5, attempts=1, max_message_bytes=1024)
        with pytest.raises(RequestTooLarge, match=r"over daemon.max_message_bytes \(1 KiB\)"):
            client.call("set_target", png=b"\0" * 2048)
        assert not server.poll(200)  # nothing reached the daemon
        client.close()
    finally:
        server.close(linger=0)
        context.term()


def test_a_socket_whose_directory_this_user_cannot_search_names_the_directory_and_its_group(tmp_path,
                                                                                            monkeypatch):
    """What the root-only test below checks through the kernel, for any user: os.stat of the socket fails
    with EACCES (the 0750 runtime directory of another group), and the message names that directory and
    its group, not a missing daemon."""
    import grp
    import os

    import tools.client as client_module

    runtime = tmp_path / "run"
    runtime.mkdir()
    socket_path = str(runtime / "cmd.sock")
    real_stat = os.stat

    def stat(path, *args, **kwargs):
        if str(path) == socket_path:
            raise PermissionError(13, "Permission denied", str(path))
        return real_stat(path, *args, **kwargs)

    monkeypatch.setattr(client_module.os, "stat", stat)
    message = client_module._closed_to_us(socket_path)
    group = grp.getgrgid(real_stat(runtime).st_gid).gr_name
    assert message.startswith(f"{runtime} is not open to you (permission denied)"), message
    assert f"group ({group}) only" in message and f"usermod -aG {group}" in message
    monkeypatch.setattr(client_module.os, "stat", real_stat)
    assert client_module._closed_to_us(socket_path) is None  # missing, not closed: "no daemon" is right


CLOSED_SOCKET_CHILD = """
import os, sys
from daemon.endpoints import Endpoints
from tools.client import Client, DaemonUnavailable
# nobody, not in the directory's group; after the imports (the interpreter's files may be closed to nobody)
os.setgid(65534); os.setgroups([]); os.setuid(65534)
client = Client(Endpoints(command=sys.argv[1], telemetry=sys.argv[2]), timeout_s=0.5, attempts=1)
try:
    client.call("status")
except DaemonUnavailable as error:
    print(error)
"""


def test_a_socket_closed_to_this_user_is_reported_as_a_permission_not_as_no_daemon():
    # As the unit runs it: the socket in a 0750 directory of the daemon's group. A user outside the group
    # cannot even see the socket; "no daemon answers, start one" would send them to start a second one.
    import os
    import subprocess
    import sys

    from tools.daemon_process import ROOT

    import shutil
    import tempfile
    from pathlib import Path

    if os.geteuid() != 0:
        pytest.skip("needs root to run a client as another user")
    home = Path(tempfile.mkdtemp(prefix="dnt", dir="/tmp"))  # searchable by all, as /run is
    os.chmod(home, 0o755)
    runtime = home / "run"
    runtime.mkdir(mode=0o750)  # root:root, as /run/dnctl is dnctl:dnctl
    context, endpoint, server = stand_in_daemon(runtime)
    try:
        done = subprocess.run([sys.executable, "-c", CLOSED_SOCKET_CHILD, endpoint, f"ipc://{runtime}/t.sock"],
                              cwd=ROOT, capture_output=True, text=True, timeout=60)
    finally:
        server.close(linger=0)
        context.term()
        shutil.rmtree(home, ignore_errors=True)
    assert done.returncode == 0, done.stderr
    message = done.stdout.strip()
    assert message.startswith(f"{runtime} is not open to you (permission denied)"), message
    assert "group (root) only" in message and "usermod -aG root" in message
    assert "start one" not in message


def test_a_request_retried_while_its_first_copy_waits_runs_once(tmp_path):
    # The daemon's server is busy (another client's slow load_model): the client gives up on the first
    # copy and sends another on a new socket; both reach the server, which runs the command once.
    from daemon.protocol import COMMANDS
    from daemon.server import CommandServer

    context, endpoint, socket = stand_in_daemon(tmp_path)
    runs = []

    def control(args):
        runs.append(args)
        if len(runs) == 1:
            threading.Event().wait(1.2)  # longer than the client's 0.5 s timeout: it retries meanwhile
        return {"mode": "CONTROL"}

    server = CommandServer(socket, {name: control for name in COMMANDS}, COMMANDS, ()).start()
    # attempts: the first copy's 1.2 s run needs 3 of them; the rest are room for a loaded machine
    client = Client(Endpoints(command=endpoint, telemetry=f"ipc://{tmp_path}/t.sock"), context=context,
                    timeout_s=0.5, attempts=12)
    try:
        assert client.call("control") == {"mode": "CONTROL"}
        assert client.retries >= 1
        client.call("status")
    finally:
        client.close()
        server.stop()
        context.term()
    assert len(runs) == 2, runs  # control once (its copies answered from the first run), then status


def test_a_daemon_from_before_retry_key_is_asked_again_without_it(tmp_path):
    # An installed daemon older than the client refuses the key as an unknown top-level key, unread.
    import msgpack

    context, endpoint, socket = stand_in_daemon(tmp_path)
    seen = []

    def old_daemon():
        for _ in range(3):
            message = msgpack.unpackb(socket.recv())
            seen.append(sorted(message))
            if "retry_key" in message:
                reply = {"v": 1, "ok": False, "cmd": message["cmd"], "id": message.get("id"), "error": {
                    "code": "bad_message",
                    "message": "unknown top-level key 'retry_key' (allowed: v, cmd, args, id)"}}
            else:
                reply = {"v": 1, "ok": True, "cmd": message["cmd"], "id": message.get("id"), "result": {"mode": "IDLE"}}
            socket.send(msgpack.packb(reply))

    server = threading.Thread(target=old_daemon)
    server.start()
    client = Client(Endpoints(command=endpoint, telemetry=f"ipc://{tmp_path}/t.sock"), context=context,
                    timeout_s=2.0, attempts=1)
    try:
        assert client.call("stop") == {"mode": "IDLE"}
        assert client.call("control") == {"mode": "IDLE"}  # no key from then on
    finally:
        server.join(5)
        client.close()
        socket.close(linger=0)
        context.term()
    assert seen == [["cmd", "id", "retry_key", "v"], ["cmd", "id", "v"], ["cmd", "id", "v"]]


def test_an_unanswered_request_over_the_daemons_default_limit_is_said_to_be_maybe_dropped(tmp_path):
    # This client's own limit (256 MiB) lets a 5 MiB PNG go; a daemon at the default 4 MiB drops it unread.
    import os

    from daemon import runtime_lock
    from daemon.config import DEFAULT_MAX_MESSAGE_BYTES
    from tools.client import DaemonUnavailable

    os.chmod(tmp_path, 0o700)
    context, endpoint, server = stand_in_daemon(tmp_path)
    server.setsockopt(zmq.MAXMSGSIZE, DEFAULT_MAX_MESSAGE_BYTES)
    fd = runtime_lock.acquire(tmp_path)  # a local daemon whose pid the client can name
    client = Client(Endpoints(command=endpoint, telemetry=f"ipc://{tmp_path}/t.sock"), context=context,
                    timeout_s=0.3, attempts=1, runtime_dir=str(tmp_path), max_message_bytes=256 * 2**20)
    try:
        with pytest.raises(DaemonUnavailable) as big:
            client.request(b"\0" * (5 * 2**20))
        with pytest.raises(DaemonUnavailable) as small:
            client.request(b"\0" * 1024)  # queued, never answered: as by a stalled daemon
    finally:
        client.close()
        os.close(fd)
        server.close(linger=0)
        context.term()
    assert f"(pid {os.getpid()})" in str(big.value)
    assert ("it may have dropped this 5.0 MiB request unread (one over its daemon.max_message_bytes, default "
            "4.0 MiB, gets no answer), or it is stalled or stopped") in str(big.value)
    assert "does not answer (no reply after 1 attempts of 0.3 s): it is stalled or stopped;" in str(small.value)


def test_an_unanswered_curve_client_is_told_its_key_may_be_refused(tmp_path):
    import socket

    from daemon.endpoints import ClientCurve
    from tools.client import DaemonUnavailable

    with socket.socket() as probe:  # a port nobody listens on: as silent as a CURVE server refusing the key
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    server_public, _ = zmq.curve_keypair()
    public, secret = zmq.curve_keypair()
    endpoints = Endpoints(command=f"tcp://127.0.0.1:{port}", telemetry=f"tcp://127.0.0.1:{port + 1}")
    for curve, refused in ((ClientCurve(public, secret, server_public), True), (None, False)):
        with Client(endpoints, curve, timeout_s=0.2, attempts=1) as client, \
                pytest.raises(DaemonUnavailable) as unavailable:
            client.call("status")
        message = str(unavailable.value)
        assert message.startswith(f"no dnctl daemon answers at tcp://127.0.0.1:{port}"), message
        assert ("if one runs there, it may have refused this client's CURVE key (not in its "
                "daemon.curve_clients_dir)" in message) is refused, message


def test_a_large_request_the_daemon_dropped_for_its_size_is_told_so_at_once(tmp_path):
    # This client's limit (256 MiB) lets a 2 MiB request go; the daemon's (1 MiB) drops it unread. Instead of
    # retrying and then blaming a stalled daemon, the client asks the daemon's status for its limit.
    from daemon.protocol import COMMANDS
    from daemon.server import CommandServer

    context, endpoint, socket = stand_in_daemon(tmp_path)
    socket.close(linger=0)
    socket = context.socket(zmq.REP)
    socket.setsockopt(zmq.MAXMSGSIZE, 2**20)
    socket.bind(endpoint)
    answers = {name: (lambda args: {"max_message_bytes": 2**20}) for name in COMMANDS}  # status is what is asked
    server = CommandServer(socket, answers, COMMANDS, ()).start()
    client = Client(Endpoints(command=endpoint, telemetry=f"ipc://{tmp_path}/t.sock"), context=context,
                    timeout_s=0.5, attempts=3, max_message_bytes=256 * 2**20)
    try:
        with pytest.raises(RequestTooLarge, match=r"answers, but dropped this 2\.0 MiB request unread: its "
                                                  r"daemon\.max_message_bytes is 1\.0 MiB"):
            client.request(b"\0" * (2 * 2**20))
        assert client.retries == 0  # a retry could not have helped
    finally:
        client.close()
        server.stop()
        context.term()


class NoPeer:
    """A REQ socket with no connected peer, as between a CURVE server's refusal of the client's key and
    ZeroMQ's reconnect: send waits up to SNDTIMEO, then raises zmq.Again (without a SNDTIMEO it would wait
    for ever)."""

    def __init__(self, socket):
        self._socket = socket
        self.send_timeouts = []

    def setsockopt(self, option, value):
        if option == zmq.SNDTIMEO:
            self.send_timeouts.append(value)
        self._socket.setsockopt(option, value)

    def send(self, data):
        if not self.send_timeouts or self.send_timeouts[-1] < 0:
            raise AssertionError("send without a timeout: with no peer it never returns")
        raise zmq.Again()

    def __getattr__(self, name):
        return getattr(self._socket, name)


def test_a_request_no_peer_takes_is_silence_not_a_hang(tmp_path):
    from tools.client import DaemonUnavailable

    context, endpoint, server = stand_in_daemon(tmp_path)
    sockets = []

    class Refused(Client):
        def _open(self):
            sockets.append(NoPeer(super()._open()))
            return sockets[-1]

    client = Refused(Endpoints(command=endpoint, telemetry=f"ipc://{tmp_path}/telemetry.sock"), timeout_s=0.2,
                     attempts=2, context=context)
    try:
        with pytest.raises(DaemonUnavailable, match="no reply after 2 attempts of 0.2 s"):
            client.call("status")
        assert len(sockets) == 2 and all(socket.send_timeouts == [200] for socket in sockets)
    finally:
        client.close()
        server.close(linger=0)
        context.term()
