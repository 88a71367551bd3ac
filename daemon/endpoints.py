"""Where the daemon listens, and who may connect: endpoint resolution, the private runtime directory, and
CURVE keys (daemon and client side). Pure functions of the config, shared by the daemon and `dnctl`.

Local by default: ipc sockets in a runtime directory only this user (or, at mode 0750, this group) can
enter. A socket that file permissions do not guard is refused unless CURVE is configured: any tcp endpoint
(a loopback address too: every local user can connect to it) and an abstract ``ipc://@name``. With CURVE
every connection must present a client key from ``curve_clients_dir`` (Ironhouse), enforced through a ZAP
handler on domain "dnctl".
"""
from __future__ import annotations

import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from daemon.config import DaemonConfig
from drivers.errors import ConfigError

IPC_PATH_MAX = 107  # sun_path is 108 bytes with the terminating NUL
ZAP_DOMAIN = b"dnctl"
LOCAL_ZAP_DOMAIN = b"dnctl-local"


@dataclass(frozen=True)
class Endpoints:
    command: str
    telemetry: str


def resolve(config: DaemonConfig) -> Endpoints:
    """The two endpoints: as configured, or ipc sockets in runtime_dir. Checks ipc path lengths."""
    runtime = Path(config.runtime_dir)
    endpoints = Endpoints(command=config.command_endpoint or f"ipc://{runtime / 'command.sock'}",
                          telemetry=config.telemetry_endpoint or f"ipc://{runtime / 'telemetry.sock'}")
    for key, endpoint in (("command_endpoint", endpoints.command), ("telemetry_endpoint", endpoints.telemetry)):
        if "://" not in endpoint:
            raise ConfigError(f"daemon.{key}", f"{endpoint!r} is not a ZeroMQ endpoint (ipc://PATH or "
                                               "tcp://HOST:PORT)")
        if endpoint.startswith("ipc://") and len(endpoint[6:].encode()) > IPC_PATH_MAX:
            raise ConfigError(f"daemon.{key}" if getattr(config, key) else "daemon.runtime_dir",
                              f"the ipc path {endpoint[6:]!r} is longer than {IPC_PATH_MAX} bytes")
    return endpoints


def is_local(endpoint: str) -> bool:
    """True where file permissions decide who connects: a filesystem ipc path, or inproc. Not tcp, loopback
    included (any local user can connect to 127.0.0.1), nor an abstract ``ipc://@name``."""
    scheme, _, rest = endpoint.partition("://")
    if scheme == "ipc":
        return not rest.startswith("@")
    return scheme == "inproc"


def prepare_runtime_dir(path: str) -> Path:
    """Create ``path`` with mode 0700 if missing; refuse one that other users can enter or that belongs to
    someone else."""
    directory = Path(path)
    try:
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        info = directory.stat()
    except OSError as error:
        raise ConfigError("daemon.runtime_dir", f"cannot create {directory}: {error.strerror}") from None
    if not stat.S_ISDIR(info.st_mode):
        raise ConfigError("daemon.runtime_dir", f"{directory} is not a directory")
    if info.st_uid != os.getuid():
        raise ConfigError("daemon.runtime_dir", f"{directory} belongs to uid {info.st_uid}, not to this user")
    if info.st_mode & 0o007:
        raise ConfigError("daemon.runtime_dir", f"{directory} has mode {stat.S_IMODE(info.st_mode):04o}: "
                                                "other users could reach the sockets (use 0700 or 0750)")
    return directory


@dataclass(frozen=True)
class ServerCurve:
    public_key: bytes
    secret_key: bytes
    clients_dir: str


@dataclass(frozen=True)
class ClientCurve:
    public_key: bytes
    secret_key: bytes
    server_public_key: bytes


def _load_secret(path: str, key: str) -> tuple[bytes, bytes]:
    import zmq.auth

    try:
        public, secret = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as error:
        raise ConfigError(key, f"cannot read the CURVE certificate {path}: {error}") from None
    if secret is None:
        raise ConfigError(key, f"{path} holds no secret key (give the .key_secret file)")
    return public, secret


def server_curve(config: DaemonConfig, endpoints: Endpoints) -> Optional[ServerCurve]:
    """The CURVE keys to serve with, or None when both endpoints are local and none are configured.
    Raises ConfigError for a non-local endpoint without keys, half a configuration, or keys it cannot read."""
    if not check_curve_settings(config, endpoints):
        return None
    if not Path(config.curve_clients_dir).is_dir():
        raise ConfigError("daemon.curve_clients_dir", f"{config.curve_clients_dir} is not a directory")
    public, secret = _load_secret(config.curve_server_secret_key, "daemon.curve_server_secret_key")
    return ServerCurve(public, secret, config.curve_clients_dir)


def check_curve_settings(config: DaemonConfig, endpoints: Endpoints) -> bool:
    """Whether CURVE is configured (both keys named); ConfigError for a non-local endpoint without keys or
    half a configuration. Reads no file (`dnctl config show` runs it as any user)."""
    exposed = [(key, endpoint) for key, endpoint in (("daemon.command_endpoint", endpoints.command),
                                                     ("daemon.telemetry_endpoint", endpoints.telemetry))
               if not is_local(endpoint)]
    configured = bool(config.curve_server_secret_key) + bool(config.curve_clients_dir)
    if configured == 1:
        raise ConfigError("daemon.curve_clients_dir" if config.curve_server_secret_key
                          else "daemon.curve_server_secret_key",
                          "CURVE needs both curve_server_secret_key and curve_clients_dir")
    if configured == 0:
        if exposed:
            key, endpoint = exposed[0]
            raise ConfigError(key, f"{endpoint} is reachable by other users or machines; that needs CURVE keys "
                                   "(daemon.curve_server_secret_key, daemon.curve_clients_dir; see "
                                   "docs/protocol.md)")
        return False
    return True


def client_curve(config: DaemonConfig) -> Optional[ClientCurve]:
    """The client's CURVE keys, or None when not configured."""
    if not config.curve_client_secret_key and not config.curve_server_public_key:
        return None
    if not (config.curve_client_secret_key and config.curve_server_public_key):
        raise ConfigError("daemon.curve_server_public_key", "a CURVE client needs both "
                                                            "curve_client_secret_key and curve_server_public_key")
    import zmq.auth

    public, secret = _load_secret(config.curve_client_secret_key, "daemon.curve_client_secret_key")
    try:
        server_public, _ = zmq.auth.load_certificate(config.curve_server_public_key)
    except (OSError, ValueError) as error:
        raise ConfigError("daemon.curve_server_public_key", f"cannot read {config.curve_server_public_key}: "
                                                            f"{error}") from None
    return ClientCurve(public, secret, server_public)


def apply_server_curve(socket, curve: ServerCurve) -> None:
    import zmq

    socket.setsockopt(zmq.CURVE_SERVER, 1)
    socket.setsockopt(zmq.CURVE_PUBLICKEY, curve.public_key)
    socket.setsockopt(zmq.CURVE_SECRETKEY, curve.secret_key)
    socket.setsockopt(zmq.ZAP_DOMAIN, ZAP_DOMAIN)
    socket.setsockopt(zmq.ZAP_ENFORCE_DOMAIN, 1)


def refuse_old_zmtp(socket) -> None:
    """Make libzmq refuse peers speaking ZMTP 1.0/2.0 (libzmq < 4.0, 2013) on a socket without CURVE.

    Why: raw bytes on the socket file parse as old-style ZMTP frames, and such a peer could leave the REP
    socket mid-envelope, so that the next real client's reply was lost (on a bare REP socket: 12 of 600
    random 1 KiB payloads; ``tests/test_daemon_bad_input.py`` has one that does it every time). libzmq
    refuses ZMTP 1.0 and 2.0 on any socket with a ZAP domain set. ZMTP 3 clients are admitted as before
    while no ZAP handler runs in the context (ZAP_ENFORCE_DOMAIN stays off): the daemon starts one only with
    CURVE, which replaces this. (A handler would be asked about every NULL peer, and a pyzmq allow/deny list
    would refuse them.)"""
    import zmq

    socket.setsockopt(zmq.ZAP_DOMAIN, LOCAL_ZAP_DOMAIN)


def bind_server_socket(context, kind: int, endpoint: str, max_message_bytes: int,
                       curve: Optional[ServerCurve], send_hwm: Optional[int] = None):
    """A socket of ``kind`` (zmq.REP for commands, zmq.PUB for telemetry) bound to ``endpoint`` the way both
    of the daemon's sockets are: no linger at close, incoming messages capped at ``max_message_bytes`` (a
    larger one drops the connection), CURVE when ``curve`` is given and otherwise no pre-ZMTP-3 peer."""
    import zmq

    socket = context.socket(kind)
    if send_hwm is not None:
        socket.setsockopt(zmq.SNDHWM, send_hwm)
    socket.setsockopt(zmq.LINGER, 0)
    socket.setsockopt(zmq.MAXMSGSIZE, max_message_bytes)
    if curve is not None:
        apply_server_curve(socket, curve)  # CURVE needs ZMTP 3: older peers are refused already
    else:
        refuse_old_zmtp(socket)
    socket.bind(endpoint)
    return socket


def apply_client_curve(socket, curve: ClientCurve) -> None:
    import zmq

    socket.setsockopt(zmq.CURVE_SERVERKEY, curve.server_public_key)
    socket.setsockopt(zmq.CURVE_PUBLICKEY, curve.public_key)
    socket.setsockopt(zmq.CURVE_SECRETKEY, curve.secret_key)


def start_authenticator(context, curve: ServerCurve):
    """A ZAP handler thread that admits only the client keys in ``curve.clients_dir``. Stop it at exit."""
    from zmq.auth.thread import ThreadAuthenticator

    authenticator = ThreadAuthenticator(context)
    authenticator.start()
    authenticator.configure_curve(domain=ZAP_DOMAIN.decode(), location=curve.clients_dir)
    return authenticator
