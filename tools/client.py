"""The client side of the protocol (docs/protocol.md): commands with the lazy-pirate pattern, telemetry.

``Client.call(cmd, **args)`` sends one request on a REQ socket and waits ``timeout_s``; on silence it
closes the socket (LINGER 0), opens a new one and tries again, ``attempts`` times in all, then raises
DaemonUnavailable naming the endpoint. An error reply raises CommandFailed with the daemon's code and
message. Every command has a typed method (TypedCommands, built on ``call``): ``Client.status()`` gives a
tools.status_reply.StatusReply, ``load_model(path)`` a tools.replies.LoadModelReply and so on, each reply a
frozen dataclass (a tools.replies.ReplyError for a reply without a key every daemon sends); ``call`` stays
the low-level way, its result the map as sent. ``Telemetry`` subscribes to topics and yields decoded messages.

Only pyzmq, msgpack and the pure protocol and endpoint modules are imported here: `dnctl status` starts
fast (the typed methods import tools.status_reply or tools.replies, with the modes and the values the
replies carry).
"""
from __future__ import annotations

import grp
import os
import secrets
from typing import TYPE_CHECKING, Optional, Sequence

import zmq

from daemon import protocol, runtime_lock
from daemon.config import DEFAULT_MAX_MESSAGE_BYTES
from daemon.endpoints import ClientCurve, Endpoints, apply_client_curve, client_curve, resolve
from drivers.errors import DnctlError

if TYPE_CHECKING:
    from tools.replies import (CaptureBackgroundReply, CaptureTargetReply, ControlReply, LoadModelReply,
                               RecordReply, ResetFaultReply, SetTargetReply, StopReply)
    from tools.status_reply import StatusReply

# Per-command reply timeouts (s) beyond the default: these do real work before answering.
# reset_fault: longer than daemon.loop.RESET_FAULT_MAX_S (30 s), or a slow reconnect would be retried and
# the retry refused (bad_state) after a reset that worked.
SLOW_COMMANDS = {"load_model": 60.0, "record": 10.0, "set_target": 5.0, "reset_fault": 35.0}


class DaemonUnavailable(DnctlError):
    """No daemon answered at the endpoint."""


class RequestTooLarge(DnctlError):
    """A request over the daemon's ``max_message_bytes``: ZeroMQ would drop it unread and no reply would
    come, so it is not sent."""


class CommandFailed(DnctlError):
    """The daemon refused a command. ``code`` is the protocol error code."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{message} [{code}]")
        self.code = code
        self.message = message


# A request this large that goes unanswered may have been over the daemon's daemon.max_message_bytes (this
# client's may be higher): it asks the daemon's status, within PROBE_TIMEOUT_S, for the limit.
PROBE_ABOVE_BYTES = 64 * 1024
PROBE_TIMEOUT_S = 2.0


def _size(count: int) -> str:
    return f"{count / 2**20:.1f} MiB" if count >= 2**20 else f"{count / 1024:.0f} KiB"


def _closed_to_us(path: str) -> Optional[str]:
    """Why this user cannot reach the daemon's ipc socket ``path`` though it may be there (a socket must be
    writable to connect; the unit's runtime directory is open to the daemon's group only); None when it can
    be tried, or is simply missing."""
    try:
        os.stat(path)
    except PermissionError:
        denied = os.path.dirname(path)  # the directory cannot be searched
    except OSError:  # no such file, or a file where a directory of the path should be: not a permission
        return None
    else:
        if os.access(path, os.W_OK):
            return None
        denied = path
    try:
        gid = os.stat(denied).st_gid
    except OSError:
        return f"{denied} is not open to you (permission denied): run as a member of the daemon's group"
    try:
        group = grp.getgrgid(gid).gr_name
    except KeyError:
        group = str(gid)
    return (f"{denied} is not open to you (permission denied): a daemon's socket is reachable by its group "
            f"({group}) only; join it (`sudo usermod -aG {group} $USER`, then log in again) or run as that user")


def _ipc_path(endpoint: str) -> Optional[str]:
    if endpoint.startswith("ipc://") and not endpoint.startswith("ipc://@"):
        return endpoint[len("ipc://"):]
    return None


class TypedCommands:
    """One typed method per command of docs/protocol.md, each sending it through ``self.call(cmd, **args)``
    (CommandFailed for a refusal) and typing the result map; a reply without a key every daemon sends is a
    tools.replies.ReplyError naming the command and the key. Client has them, and so has any class with them
    as a base that implements ``call`` alone (a test's scripted daemon)."""

    def call(self, cmd: str, **args) -> dict:
        raise NotImplementedError

    def status(self) -> StatusReply:
        """The daemon's `status`, typed (StatusReplyError for a reply without a key every daemon sends).
        ``call("status")`` gives the map as sent."""
        from tools.status_reply import StatusReply

        return StatusReply.from_wire(self.call("status"))

    def set_target(self, png: bytes) -> SetTargetReply:
        """`set_target` with the PNG ``png`` (an S x S mask or a frame of the daemon's camera): a
        SetTargetReply (pixels, control, mode). Control starts toward it where a model is loaded and the
        daemon is in IDLE or CONTROL."""
        from tools.replies import SetTargetReply

        return SetTargetReply.from_wire(self.call("set_target", png=png))

    def control(self) -> ControlReply:
        """`control`: CONTROL toward the stored target; a ControlReply (mode)."""
        from tools.replies import ControlReply

        return ControlReply.from_wire(self.call("control"))

    def capture_target(self) -> CaptureTargetReply:
        """`capture_target`: a CaptureTargetReply (png: the current binary image; frame_number)."""
        from tools.replies import CaptureTargetReply

        return CaptureTargetReply.from_wire(self.call("capture_target"))

    def capture_background(self) -> CaptureBackgroundReply:
        """`capture_background`: the newest frame becomes the perception background; a
        CaptureBackgroundReply (frame_number, kept)."""
        from tools.replies import CaptureBackgroundReply

        return CaptureBackgroundReply.from_wire(self.call("capture_background"))

    def record(self, minutes: float, out_dir: str = "") -> RecordReply:
        """`record` for ``minutes`` into ``out_dir`` (absolute; "" for the daemon's
        ``<state_dir>/recordings``): a RecordReply (path, frames). It answers at once; the recording runs in
        the loop, its end a `record_done` event."""
        from tools.replies import RecordReply

        return RecordReply.from_wire(self.call("record", minutes=minutes, out_dir=out_dir))

    def stop(self) -> StopReply:
        """`stop`: RECORD or CONTROL -> IDLE, torque off; a StopReply (mode after, stopped: the mode before)."""
        from tools.replies import StopReply

        return StopReply.from_wire(self.call("stop"))

    def load_model(self, path: str, method: Optional[str] = None) -> LoadModelReply:
        """`load_model` of the exported model at ``path`` (absolute), planning with the initialiser ``method``
        (None or "": the daemon's planner.method; then not sent, as a daemon before ``method`` takes no such
        argument): a LoadModelReply (model: daemon.status.ModelInfo, perception_matches, beats_copy)."""
        from tools.replies import LoadModelReply

        chosen = {"method": method} if method else {}
        return LoadModelReply.from_wire(self.call("load_model", path=path, **chosen))

    def reset_fault(self) -> ResetFaultReply:
        """`reset_fault`: FAULT -> IDLE once the devices reopen; a ResetFaultReply (mode: IDLE, or FAULT where
        a device still fails: `status`'s fault says why). It can take seconds."""
        from tools.replies import ResetFaultReply

        return ResetFaultReply.from_wire(self.call("reset_fault"))

    def debug_stall(self, seconds: float) -> None:
        """`debug_stall` (a daemon with ``daemon.test_hooks = true`` only): the control thread stalls
        ``seconds``. Its result is ``{}``: nothing to return."""
        self.call("debug_stall", seconds=seconds)


class Client(TypedCommands):
    """endpoints: daemon.endpoints.Endpoints. curve: ClientCurve or None. timeout_s: per attempt.
    max_message_bytes: the daemon's limit (daemon.max_message_bytes); a larger request is refused here.
    The typed methods (status, set_target, ..., reset_fault) are TypedCommands'."""

    def __init__(self, endpoints: Endpoints, curve: Optional[ClientCurve] = None, timeout_s: float = 3.0,
                 attempts: int = 3, context: Optional[zmq.Context] = None, runtime_dir: Optional[str] = None,
                 max_message_bytes: Optional[int] = None):
        self.endpoints = endpoints
        self._max_message_bytes = max_message_bytes
        self._runtime_dir = runtime_dir  # where a local daemon's lock says whether one runs (ipc endpoints)
        self._curve = curve
        self._timeout_s = float(timeout_s)
        self._attempts = max(1, int(attempts))
        self._context = context or zmq.Context.instance()
        self._socket: Optional[zmq.Socket] = None
        self._next_id = 0
        self._retry_keys = True  # off once a daemon from before retry_key refuses it
        self.retries = 0  # attempts that timed out and were retried on a new socket

    @classmethod
    def from_config(cls, config, **kwargs) -> "Client":
        return cls(resolve(config.daemon), client_curve(config.daemon),
                   timeout_s=kwargs.pop("timeout_s", config.daemon.command_timeout_s + 1.0),
                   runtime_dir=config.daemon.runtime_dir, max_message_bytes=config.daemon.max_message_bytes,
                   **kwargs)

    def _open(self) -> zmq.Socket:
        socket = self._context.socket(zmq.REQ)
        socket.setsockopt(zmq.LINGER, 0)
        if self._curve is not None:
            apply_client_curve(socket, self._curve)
        socket.connect(self.endpoints.command)
        return socket

    def _reset(self) -> None:
        if self._socket is not None:
            self._socket.close(linger=0)
            self._socket = None

    def close(self) -> None:
        self._reset()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def _unavailable(self, detail: str, size: Optional[int] = None) -> DaemonUnavailable:
        """size: the bytes of the request that went unanswered, where one was sent."""
        # Silence besides a daemon that is not there or stalled: ZeroMQ drops an oversize request unread (this
        # client's limit may be above the daemon's), and a CURVE server ignores a key it does not know.
        causes = []
        if size is not None and size > DEFAULT_MAX_MESSAGE_BYTES:
            causes.append(f"dropped this {_size(size)} request unread (one over its daemon.max_message_bytes, "
                          f"default {_size(DEFAULT_MAX_MESSAGE_BYTES)}, gets no answer)")
        if self._curve is not None:
            causes.append("refused this client's CURVE key (not in its daemon.curve_clients_dir)")
        maybe = f"it may have {' or '.join(causes)}" if causes else ""
        pid = self._local_daemon()
        if pid is not None and pid != runtime_lock.UNKNOWN:
            return DaemonUnavailable(f"the dnctl daemon (pid {pid}) at {self.endpoints.command} does not answer "
                                     f"({detail}): {maybe + ', or ' if maybe else ''}it is stalled or stopped; its "
                                     "log (`journalctl -u dnctl`) says more")
        return DaemonUnavailable(f"no dnctl daemon answers at {self.endpoints.command} ({detail}); start one "
                                 "with `dnctl daemon` (or `systemctl start dnctl`), or check --config"
                                 + (f"; if one runs there, {maybe}" if maybe else ""))

    def _local_dir(self) -> Optional[str]:
        """The runtime dir where the command endpoint is an ipc socket in it, else None (a daemon elsewhere:
        its lock is not ours to see)."""
        path = _ipc_path(self.endpoints.command)
        if path is None or self._runtime_dir is None or os.path.dirname(path) != os.path.normpath(self._runtime_dir):
            return None
        return self._runtime_dir

    def _local_daemon(self) -> Optional[str]:
        """runtime_lock.holder of the local runtime dir; UNKNOWN for a daemon elsewhere."""
        directory = self._local_dir()
        return runtime_lock.UNKNOWN if directory is None else runtime_lock.holder(directory)

    def request(self, data: bytes, timeout_s: Optional[float] = None) -> protocol.Reply:
        """Send raw request bytes and return the decoded reply (lazy pirate retries on silence)."""
        if self._max_message_bytes is not None and len(data) > self._max_message_bytes:
            raise RequestTooLarge(f"the request is {_size(len(data))}, over daemon.max_message_bytes "
                                  f"({_size(self._max_message_bytes)}): the daemon would drop it unread. "
                                  "Send a smaller PNG, or raise the limit in the daemon's config and restart it")
        path = _ipc_path(self.endpoints.command)
        if path is not None:
            closed = _closed_to_us(path)
            if closed is not None:
                raise DaemonUnavailable(closed)
            if not os.path.exists(path):
                raise self._unavailable(f"{path} does not exist")
        local = self._local_dir()
        if local is not None and runtime_lock.left_behind(local):
            # a killed daemon's socket file beside its unheld lock: nobody can answer, no retries
            raise self._unavailable(f"{path} is left from a daemon that ended")
        timeout_ms = int(1000 * (timeout_s or self._timeout_s))
        for attempt in range(self._attempts):
            if self._socket is None:
                self._socket = self._open()
            try:
                # A REQ socket with no connected peer blocks in send: between a CURVE server's refusal of this
                # key (or of a plain client) and ZeroMQ's reconnect there is none, and `dnctl` would hang.
                self._socket.setsockopt(zmq.SNDTIMEO, timeout_ms)
                self._socket.send(data)
                if self._socket.poll(timeout_ms, zmq.POLLIN):
                    return protocol.decode_reply(self._socket.recv())
            except zmq.Again:
                pass  # no peer took the request within the timeout: as silence
            except BaseException:
                self._reset()  # interrupted (Ctrl-C) between send and reply: the next call needs a new socket
                raise
            self._reset()  # a REQ socket that lost its reply cannot send again: make a new one
            if attempt == 0 and len(data) > PROBE_ABOVE_BYTES:
                self._refuse_if_over_the_daemons_limit(len(data))
            if attempt + 1 < self._attempts:
                self.retries += 1
        raise self._unavailable(f"no reply after {self._attempts} attempts of {timeout_ms / 1000:g} s", len(data))

    def _refuse_if_over_the_daemons_limit(self, size: int) -> None:
        """A large request went unanswered: ask the daemon's own limit (status, on a fresh socket) and raise
        RequestTooLarge where the request was over it (ZeroMQ dropped it unread: retrying cannot help)."""
        socket = self._open()
        socket.setsockopt(zmq.SNDTIMEO, int(1000 * PROBE_TIMEOUT_S))
        try:
            try:
                socket.send(protocol.encode_request("status", {}, request_id=0))
            except zmq.Again:
                return  # as silence, below
            if not socket.poll(int(1000 * PROBE_TIMEOUT_S), zmq.POLLIN):
                return  # stalled, gone, or a CURVE key refused: the usual message says so
            reply = protocol.decode_reply(socket.recv())
        finally:
            socket.close(linger=0)
        limit = reply.result.get("max_message_bytes") if reply.ok else None
        if isinstance(limit, int) and size > limit:
            raise RequestTooLarge(f"the daemon at {self.endpoints.command} answers, but dropped this {_size(size)} "
                                  f"request unread: its daemon.max_message_bytes is {_size(limit)}. Send a smaller "
                                  "PNG, or raise the limit in the daemon's config and restart it")

    def call(self, cmd: str, **args) -> dict:
        """Run ``cmd`` with ``args``; the reply's result map, or CommandFailed / DaemonUnavailable."""
        self._next_id += 1
        # Every copy of this request that a retry sends carries the same key: a copy that reaches the daemon
        # after one that ran (queued behind a slow command) is answered with that one's reply, not run again.
        # status changes nothing and needs none.
        keyed = self._retry_keys and cmd != "status"
        data = protocol.encode_request(cmd, args, request_id=self._next_id,
                                       retry_key=secrets.token_hex(16) if keyed else None)
        reply = self.request(data, timeout_s=max(self._timeout_s, SLOW_COMMANDS.get(cmd, 0.0)))
        if keyed and not reply.ok and reply.error.code == protocol.ErrorCode.BAD_MESSAGE \
                and "'retry_key'" in reply.error.message:
            self._retry_keys = False  # a daemon from before retry_key: it refused the request unread
            return self.call(cmd, **args)
        if not reply.ok:
            raise CommandFailed(reply.error.code, reply.error.message)
        return reply.result


class Telemetry:
    """A SUB socket on the daemon's telemetry endpoint. topics: subset of (b"cycle", b"image", b"event")."""

    def __init__(self, endpoints: Endpoints, topics: Sequence[bytes] = protocol.TOPICS,
                 curve: Optional[ClientCurve] = None, context: Optional[zmq.Context] = None, hwm: int = 10000):
        self._socket = (context or zmq.Context.instance()).socket(zmq.SUB)
        self._socket.setsockopt(zmq.LINGER, 0)
        self._socket.setsockopt(zmq.RCVHWM, hwm)
        if curve is not None:
            apply_client_curve(self._socket, curve)
        for topic in topics:
            self._socket.setsockopt(zmq.SUBSCRIBE, topic)
        self._socket.connect(endpoints.telemetry)

    @classmethod
    def from_config(cls, config, topics: Sequence[bytes] = protocol.TOPICS, **kwargs) -> "Telemetry":
        return cls(resolve(config.daemon), topics, client_curve(config.daemon), **kwargs)

    def receive(self, timeout_s: float) -> Optional[tuple[str, dict]]:
        """(topic, message) or None after ``timeout_s`` of silence."""
        if not self._socket.poll(int(timeout_s * 1000), zmq.POLLIN):
            return None
        topic, payload = self._socket.recv_multipart()
        return topic.decode(), protocol.unpack(payload)

    def close(self) -> None:
        self._socket.close(linger=0)

    def __enter__(self) -> "Telemetry":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
