"""The command server: a ZeroMQ REP socket served on its own thread, never on the control thread.

Every request that arrives gets exactly one reply. Decoding and validation (daemon.protocol) and the
handler (daemon.commands) run here; an exception becomes an error reply through the ``error_codes`` table
(first matching type wins; ProtocolError and ModeError carry their own code), anything unexpected is
``internal`` and logged with its traceback. Requests over ``max_message_bytes`` never reach us: ZeroMQ
(MAXMSGSIZE) drops that peer's connection.
"""
from __future__ import annotations

import dataclasses
import hashlib
import logging
import threading
from collections import OrderedDict
from typing import Any, Callable, NamedTuple, Optional, Sequence

import zmq

from daemon.protocol import ErrorCode, ProtocolError, Reply, decode_request, pack

log = logging.getLogger("dnctl.server")

POLL_MS = 100
# Replies kept for a retried request (retry_key): as many as a few clients' retries can need, each small
# (a capture_target PNG is not kept: its retry is harmless, and it would hold megabytes). status changes
# nothing, so it is not kept either: pollers would push out the replies that matter.
RETRY_REPLIES = 64
RETRY_REPLY_MAX_BYTES = 64 * 1024
NOT_KEPT = frozenset({"status"})


class _Ran(NamedTuple):
    """A request that ran, kept under its retry_key: its command, a digest of its arguments (a copy has the
    same; a PNG is not kept whole), and its result."""

    cmd: str
    args: bytes
    result: dict


def _digest(args) -> bytes:
    plain = dataclasses.asdict(args) if dataclasses.is_dataclass(args) else args
    return hashlib.blake2b(pack(plain), digest_size=16).digest()


class CommandServer:
    """socket: a bound REP socket, used only by this server's thread from ``start()`` on.
    handlers: command name -> handler(args) -> result map; commands: command name -> argument type."""

    def __init__(self, socket: zmq.Socket, handlers: dict[str, Callable[[Any], dict]],
                 commands: dict[str, type], error_codes: Sequence[tuple[type, str]]):
        if set(handlers) != set(commands):
            raise ValueError(f"handlers and commands differ: {sorted(set(handlers) ^ set(commands))}")
        self._socket = socket
        self._handlers = handlers
        self._commands = commands
        self._error_codes = tuple(error_codes)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="dnctl-commands", daemon=True)
        self.error: Optional[BaseException] = None  # what ended the thread before stop(), if anything
        # retry_key -> a request that ran, newest last: a retried copy is not run again
        self._ran: OrderedDict[str, _Ran] = OrderedDict()

    def start(self) -> "CommandServer":
        self._thread.start()
        return self

    def is_serving(self) -> bool:
        """Whether the thread runs (started and not ended). The daemon supervises it: a daemon that can no
        longer be commanded exits (status 1; systemd restarts it) rather than run on unreachable."""
        return self._thread.is_alive()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.ident is not None:
            self._thread.join()  # the thread closes the socket
        else:
            self._socket.close(linger=0)

    def _run(self) -> None:
        poller = zmq.Poller()
        poller.register(self._socket, zmq.POLLIN)
        try:
            while not self._stop.is_set():
                if not poller.poll(POLL_MS):
                    continue
                try:
                    # Every frame of the message: a REP socket that still holds some cannot send (EFSM).
                    frames = self._socket.recv_multipart(zmq.NOBLOCK)
                except zmq.Again:
                    continue
                reply = self.handle(frames[0]) if len(frames) == 1 else pack(Reply.failure(
                    ErrorCode.BAD_MESSAGE, f"a request is one frame, got {len(frames)}").to_wire())
                try:
                    self._socket.send(reply)
                except zmq.ZMQError as error:  # the peer is gone, or sent garbage: the next one is served
                    log.warning("command reply not sent: %s", error)
                    continue
        except BaseException as error:  # the socket itself failed (handle() never raises)
            self.error = error
            log.exception("the command server failed")
        finally:
            self._socket.close(linger=0)

    def handle(self, data: bytes) -> bytes:
        """One request's bytes -> one reply's bytes. Never raises."""
        cmd = request_id = keep = None
        try:
            request = decode_request(data, self._commands)
            cmd, request_id = request.cmd, request.id
            ran = self._ran.get(request.retry_key) if request.retry_key is not None else None
            digest = _digest(request.args) if request.retry_key is not None else b""
            if ran is not None and (ran.cmd, ran.args) != (cmd, digest):
                # A client that reuses a key would otherwise get another request's result and run nothing.
                other = "with other arguments" if ran.cmd == cmd else f"request, not a {cmd}"
                raise ProtocolError(ErrorCode.INVALID_ARGUMENT,
                                    f"retry_key {request.retry_key!r} belongs to an earlier {ran.cmd} {other}: draw "
                                    "a new key for every request")
            if ran is not None:  # a copy of a request that ran: its reply, not a second run
                reply = Reply.success(request, ran.result)
            else:
                reply = Reply.success(request, self._handlers[cmd](request.args))
                keep = request.retry_key if cmd not in NOT_KEPT else None
        except ProtocolError as error:  # ModeError included: refused with its own code
            reply = Reply.failure(error.code, error.message, cmd=cmd or error.cmd,
                                  id=request_id if request_id is not None else error.id)
        except Exception as error:
            reply = Reply.failure(*self._classify(error), cmd=cmd, id=request_id)
        try:
            packed = pack(reply.to_wire())
        except Exception as error:  # a result that msgpack cannot carry is a bug: still answer
            log.exception("reply to %s could not be encoded", reply.cmd)
            return pack(Reply.failure(ErrorCode.INTERNAL, f"reply could not be encoded: {error}",
                                      cmd=reply.cmd, id=reply.id).to_wire())
        # Only successes are kept: a refusal ran nothing, and its retry is decided again.
        if keep is not None and len(packed) <= RETRY_REPLY_MAX_BYTES:
            self._ran[keep] = _Ran(cmd, digest, reply.result)
            while len(self._ran) > RETRY_REPLIES:
                self._ran.popitem(last=False)
        return packed

    def _classify(self, error: Exception) -> tuple[str, str]:
        for kind, mapped in self._error_codes:
            if isinstance(error, kind):
                return mapped, str(error)
        log.exception("command failed unexpectedly")
        return ErrorCode.INTERNAL, f"{type(error).__name__}: {error}"
