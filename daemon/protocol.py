"""The wire protocol (docs/protocol.md is the contract; this module implements it for both sides).

Messages are msgpack maps. A request decodes into a ``Request`` whose ``args`` is the frozen dataclass the
command table names for that command, every field type-checked and range-checked here, so handlers only
ever see valid values. Failures are ``ProtocolError(code, message)``: the server turns them into error
replies (errors as data). Nothing here touches sockets or the loop.
"""
from __future__ import annotations

import dataclasses
import math
import os
import typing
from dataclasses import dataclass, field
from typing import Any, Optional, Union

import msgpack

from drivers.errors import DnctlError, shortened

PROTOCOL_VERSION = 1
MAX_STRING = 4096
# Characters of what a client sent quoted in a refusal: a key or a version can be megabytes, a path 4096.
SHOWN_NAME, SHOWN_PATH = 40, 200
MAX_RECORD_MINUTES = 24 * 60.0
MAX_STALL_S = 30.0
TOPIC_CYCLE, TOPIC_IMAGE, TOPIC_EVENT = b"cycle", b"image", b"event"
TOPICS = (TOPIC_CYCLE, TOPIC_IMAGE, TOPIC_EVENT)


class ErrorCode:
    """The error codes of docs/protocol.md (plain strings on the wire)."""

    BAD_MESSAGE = "bad_message"
    UNSUPPORTED_VERSION = "unsupported_version"
    UNKNOWN_COMMAND = "unknown_command"
    INVALID_ARGUMENT = "invalid_argument"
    BAD_STATE = "bad_state"
    NO_MODEL = "no_model"
    NO_TARGET = "no_target"
    NO_FRAME = "no_frame"
    MODEL_ERROR = "model_error"
    MODEL_MISMATCH = "model_mismatch"
    IO_ERROR = "io_error"
    DEVICE_ERROR = "device_error"
    BUSY = "busy"
    INTERNAL = "internal"


class ProtocolError(DnctlError):
    """A request was refused. ``code`` is one of ErrorCode; the message is for a human."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code
        self.message = message
        self.cmd: Optional[str] = None  # the request's command and id, once known (echoed in the reply)
        self.id = None


def _invalid(name: str, reason: str) -> ProtocolError:
    return ProtocolError(ErrorCode.INVALID_ARGUMENT, f"{name}: {reason}")


def _require(condition: bool, name: str, reason: str) -> None:
    if not condition:
        raise _invalid(name, reason)


def _absolute_path(value: str, name: str, allow_empty: bool) -> None:
    if value == "" and allow_empty:
        return
    _require(value != "", name, "must not be empty")
    _require("\x00" not in value, name, "must not contain NUL")
    _require(os.path.isabs(value), name, f"must be an absolute path (got {shortened(value, SHOWN_PATH)!r}); "
                                         "the daemon's working directory is not the client's")


# --- command arguments (one frozen dataclass per command) --------------------------------------------
@dataclass(frozen=True)
class NoArgs:
    """Commands without arguments."""


@dataclass(frozen=True)
class SetTargetArgs:
    """png: PNG bytes, an S x S binary mask (S = perception.size) or a camera-like image (checked by
    perception)."""

    png: bytes

    def __post_init__(self):
        _require(len(self.png) > 0, "png", "must not be empty")


def recording_frames(minutes: float, rate_hz: float) -> int:
    """The frames a `record` of ``minutes`` holds at ``rate_hz`` (its reply's ``frames``; docs/protocol.md)."""
    return max(1, round(minutes * 60.0 * rate_hz))


@dataclass(frozen=True)
class RecordArgs:
    """minutes: recording length (0, 1440]. out_dir: absolute directory, "" = <state_dir>/recordings."""

    minutes: float
    out_dir: str = ""

    def __post_init__(self):
        _require(0 < self.minutes <= MAX_RECORD_MINUTES, "minutes", f"must be in (0, {MAX_RECORD_MINUTES:g}]")
        _absolute_path(self.out_dir, "out_dir", allow_empty=True)


@dataclass(frozen=True)
class LoadModelArgs:
    """path: absolute path of an exported model. method: the planner's initialiser for it (one of
    model.config.PLANNER_METHODS), "" = the daemon's planner.method."""

    path: str
    method: str = ""

    def __post_init__(self):
        from model.config import PLANNER_METHODS
        _absolute_path(self.path, "path", allow_empty=False)
        _require(self.method in ("",) + PLANNER_METHODS, "method", "one of " + ", ".join(PLANNER_METHODS)
                 + ', or "" for the daemon\'s planner.method')


@dataclass(frozen=True)
class StallArgs:
    """seconds: how long the control thread blocks (test hook)."""

    seconds: float

    def __post_init__(self):
        _require(0 < self.seconds <= MAX_STALL_S, "seconds", f"must be in (0, {MAX_STALL_S:g}]")


# name -> argument type. The server's handler table must have exactly these names (checked at start).
COMMANDS: dict[str, type] = {
    "status": NoArgs,
    "set_target": SetTargetArgs,
    "control": NoArgs,
    "capture_target": NoArgs,
    "capture_background": NoArgs,
    "record": RecordArgs,
    "stop": NoArgs,
    "load_model": LoadModelArgs,
    "reset_fault": NoArgs,
}
# Accepted only when the daemon runs with daemon.test_hooks = true.
TEST_COMMANDS: dict[str, type] = {"debug_stall": StallArgs}


@dataclass(frozen=True)
class Request:
    cmd: str
    args: Any
    id: Optional[Union[int, str]] = None
    retry_key: Optional[str] = None  # the same on every copy of one request that a client retries


@dataclass(frozen=True)
class ErrorInfo:
    code: str
    message: str


@dataclass(frozen=True)
class Reply:
    """ok with ``result`` (a map), or not ok with ``error``."""

    ok: bool
    cmd: Optional[str]
    id: Optional[Union[int, str]] = None
    result: dict = field(default_factory=dict)
    error: Optional[ErrorInfo] = None

    def to_wire(self) -> dict:
        message = {"v": PROTOCOL_VERSION, "ok": self.ok, "cmd": self.cmd, "id": self.id}
        if self.ok:
            message["result"] = self.result
        else:
            message["error"] = {"code": self.error.code, "message": self.error.message}
        return message

    @staticmethod
    def success(request: Request, result: dict) -> "Reply":
        return Reply(ok=True, cmd=request.cmd, id=request.id, result=result)

    @staticmethod
    def failure(code: str, message: str, cmd: Optional[str] = None, id=None) -> "Reply":
        return Reply(ok=False, cmd=cmd, id=id, error=ErrorInfo(code, message))


# --- msgpack ------------------------------------------------------------------------------------------
def _refuse_ext(code: int):
    raise ProtocolError(ErrorCode.BAD_MESSAGE, f"msgpack extension types are not accepted (type {code})")


@dataclasses.dataclass(frozen=True)
class _Extension:
    """An extension value kept in place while a request is decoded, refused once its id is known."""
    code: int


def _keep_ext(code: int, data: bytes) -> _Extension:
    return _Extension(code)


def pack(message: dict) -> bytes:
    return msgpack.packb(message, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """Decode one msgpack object, refusing extension types, trailing bytes and map keys that are neither str
    nor bin (msgpack's strict_map_key; the request and args parsers then require str keys).

    msgpack bounds every length by ``len(data)`` (a forged length cannot allocate) and limits nesting.
    """
    message = _decode(data)
    _refuse_extensions(message)
    return message


def _decode(data: bytes) -> Any:
    """One msgpack object; extension values are left in it as _Extension / msgpack.Timestamp."""
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_keep_ext, timestamp=0)
    except Exception as error:  # FormatError, StackError, ExtraData, ValueError, UnicodeDecodeError, ...
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"not a msgpack message: {_why_undecodable(error)}") from None


# A request holds about ten values (the envelope and its args; bytes and strings count one each). Decoding
# holds the interpreter lock, and msgpack turns 4 MiB of one-byte containers into 4 million objects in
# about a second, during which the control thread cannot run: a request with more values than this is
# refused before it is decoded.
MAX_REQUEST_VALUES = 256

# Bytes after a msgpack type byte: fixed-size values (ints, floats, nil, bools and the fixext types,
# type byte included) ...
_FIXED = {**{b: 1 for b in (0xC0, 0xC2, 0xC3)}, 0xCA: 5, 0xCB: 9, 0xCC: 2, 0xCD: 3, 0xCE: 5, 0xCF: 9,
          0xD0: 2, 0xD1: 3, 0xD2: 5, 0xD3: 9, 0xD4: 3, 0xD5: 4, 0xD6: 6, 0xD7: 10, 0xD8: 18}
# ... and sized ones: (bytes of the length field, extra bytes before the payload) for str, bin and ext ...
_SIZED = {0xD9: (1, 0), 0xDA: (2, 0), 0xDB: (4, 0), 0xC4: (1, 0), 0xC5: (2, 0), 0xC6: (4, 0),
          0xC7: (1, 1), 0xC8: (2, 1), 0xC9: (4, 1)}
# ... and containers: (bytes of the count field, children per counted item).
_CONTAINERS = {0xDC: (2, 1), 0xDD: (4, 1), 0xDE: (2, 2), 0xDF: (4, 2)}


def count_values(data: bytes, limit: int) -> int:
    """How many msgpack values ``data`` holds (containers count themselves and their items), reading only
    type and length bytes and stopping at ``limit`` + 1. A message that is cut short or malformed is
    counted as far as it goes: msgpack itself then says what is wrong with it."""
    view, pos, pending, count = memoryview(data), 0, 1, 0
    while pending and count <= limit and pos < len(view):
        byte = view[pos]
        count += 1
        pending -= 1
        if byte <= 0x7F or byte >= 0xE0:  # positive and negative fixint
            pos += 1
        elif byte <= 0x8F:  # fixmap
            pending += 2 * (byte & 0x0F)
            pos += 1
        elif byte <= 0x9F:  # fixarray
            pending += byte & 0x0F
            pos += 1
        elif byte <= 0xBF:  # fixstr
            pos += 1 + (byte & 0x1F)
        elif byte in _FIXED:
            pos += _FIXED[byte]
        elif byte in _SIZED:
            width, extra = _SIZED[byte]
            pos += 1 + width + extra + int.from_bytes(view[pos + 1:pos + 1 + width], "big")
        elif byte in _CONTAINERS:
            width, per_item = _CONTAINERS[byte]
            pending += per_item * int.from_bytes(view[pos + 1:pos + 1 + width], "big")
            pos += 1 + width
        else:  # 0xC1, never used
            break
    return count


def _why_undecodable(error: Exception) -> str:
    """A client author's reason for msgpack's exception (its type names say little to them)."""
    from msgpack.exceptions import ExtraData, FormatError, StackError

    if isinstance(error, ExtraData):
        return "bytes after the first object (one msgpack object per frame)"
    if isinstance(error, StackError):
        return "nested too deeply"
    if isinstance(error, FormatError):
        return "a byte that starts no msgpack type"
    if isinstance(error, UnicodeDecodeError):
        return "a str that is not UTF-8 (send bytes as bin)"
    if "map key" in str(error):
        return "a map key that is not a str"
    if "incomplete" in str(error):
        return "empty or cut short"
    return f"malformed ({type(error).__name__})"


def _refuse_extensions(message: Any) -> None:
    """Any extension value in ``message`` is bad_message. The timestamp (type -1) is decoded by msgpack
    itself, never passed to ext_hook, so the decoded message is walked for both."""
    pending = [message]
    while pending:
        item = pending.pop()
        if isinstance(item, _Extension):
            _refuse_ext(item.code)
        if isinstance(item, msgpack.Timestamp):
            _refuse_ext(-1)
        if isinstance(item, dict):
            pending.extend(item.values())
        elif isinstance(item, list):
            pending.extend(item)


def _string_keys(table: dict, where: str) -> None:
    for key in table:
        if not isinstance(key, str):
            raise ProtocolError(ErrorCode.BAD_MESSAGE, f"{where}: map keys must be strings, got "
                                                       f"{type(key).__name__}")


# --- field validation from type hints -----------------------------------------------------------------
def _check_value(value: Any, hint: Any, name: str) -> Any:
    if hint is float:
        _require(isinstance(value, (int, float)) and not isinstance(value, bool), name,
                 f"expected a number, got {type(value).__name__}")
        value = float(value)
        _require(math.isfinite(value), name, "must be finite")
        return value
    if hint is int:
        _require(isinstance(value, int) and not isinstance(value, bool), name,
                 f"expected an integer, got {type(value).__name__}")
        return value
    if hint is bool:
        _require(isinstance(value, bool), name, f"expected true or false, got {type(value).__name__}")
        return value
    if hint is str:
        _require(isinstance(value, str), name, f"expected a string, got {type(value).__name__}")
        _require(len(value) <= MAX_STRING, name, f"longer than {MAX_STRING} characters")
        return value
    if hint is bytes:
        _require(isinstance(value, (bytes, bytearray)), name, f"expected bytes (msgpack bin), got "
                                                              f"{type(value).__name__}")
        return bytes(value)
    raise TypeError(f"unsupported argument type {hint!r} for {name}")  # a bug in this module


def build_args(cls: type, table: Any, command: str) -> Any:
    """The ``cls`` instance described by ``table``, or ProtocolError(invalid_argument) naming the field."""
    if not isinstance(table, dict):
        raise _invalid("args", f"expected a map, got {type(table).__name__}")
    _string_keys(table, "args")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        known = ", ".join(fields) or "none"
        raise _invalid(shortened(unknown[0], SHOWN_NAME), f"unknown argument of {command} (known: {known})")
    table = {key: value for key, value in table.items() if value is not None}  # nil: the argument is absent
    hints = typing.get_type_hints(cls)
    values = {}
    for name, spec in fields.items():
        if name in table:
            values[name] = _check_value(table[name], hints[name], name)
        elif spec.default is dataclasses.MISSING and spec.default_factory is dataclasses.MISSING:
            raise _invalid(name, f"required by {command}")
    return cls(**values)


_TOP_LEVEL = {"v", "cmd", "args", "id", "retry_key"}
RETRY_KEY_CHARS = (16, 64)  # long enough to be unique per request (a client draws it at random)


def decode_request(data: bytes, commands: dict[str, type]) -> Request:
    """Validate one request. Raises ProtocolError with the first problem found."""
    if count_values(data, MAX_REQUEST_VALUES) > MAX_REQUEST_VALUES:
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"more than {MAX_REQUEST_VALUES} msgpack values: no request "
                                                   "holds that many (refused undecoded)")
    message = _decode(data)
    if not isinstance(message, dict):
        _refuse_extensions(message)
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"a request is a map, got {type(message).__name__}")
    _string_keys(message, "request")
    cmd, request_id = message.get("cmd"), message.get("id")
    valid_id = request_id is None or (isinstance(request_id, int) and not isinstance(request_id, bool)) or (
        isinstance(request_id, str) and len(request_id) <= 64)
    try:  # from here on every refusal echoes the id if valid, and the command if it names one
        if not valid_id:
            raise ProtocolError(ErrorCode.BAD_MESSAGE, "id must be an integer or a string of at most 64 characters")
        _refuse_extensions(message)
        unknown = sorted(set(message) - _TOP_LEVEL)
        if unknown:
            raise ProtocolError(ErrorCode.BAD_MESSAGE, f"unknown top-level key {shortened(unknown[0], SHOWN_NAME)!r} "
                                                       "(allowed: v, cmd, args, id, retry_key)")
        retry_key = message.get("retry_key")
        if retry_key is not None and not (isinstance(retry_key, str)
                                          and RETRY_KEY_CHARS[0] <= len(retry_key) <= RETRY_KEY_CHARS[1]):
            raise ProtocolError(ErrorCode.BAD_MESSAGE, f"retry_key must be a string of {RETRY_KEY_CHARS[0]} to "
                                                       f"{RETRY_KEY_CHARS[1]} characters")
        version = message.get("v")
        if type(version) is not int or version != PROTOCOL_VERSION:  # not 1.0, not true
            shown = shortened(repr(version), SHOWN_NAME)
            raise ProtocolError(ErrorCode.UNSUPPORTED_VERSION, f"protocol version {shown} is not supported; "
                                                               f"this daemon speaks version {PROTOCOL_VERSION}")
        if cmd is None:
            raise ProtocolError(ErrorCode.BAD_MESSAGE, "cmd is missing (or nil): every request names its command")
        if not isinstance(cmd, str):
            raise ProtocolError(ErrorCode.BAD_MESSAGE, f"cmd must be a string, got {type(cmd).__name__}")
        if cmd not in commands:
            raise ProtocolError(ErrorCode.UNKNOWN_COMMAND, f"unknown command {shortened(cmd, SHOWN_NAME)!r} (known: "
                                                           f"{', '.join(sorted(commands))})")
        args = message.get("args")
        args = build_args(commands[cmd], {} if args is None else args, cmd)
    except ProtocolError as error:
        error.cmd = cmd if isinstance(cmd, str) and cmd in commands else None
        error.id = request_id if valid_id else None
        raise
    return Request(cmd=cmd, args=args, id=request_id, retry_key=retry_key)


def encode_request(cmd: str, args: Optional[dict] = None, request_id=None, retry_key: Optional[str] = None) -> bytes:
    message: dict = {"v": PROTOCOL_VERSION, "cmd": cmd}
    if args:
        message["args"] = args
    if request_id is not None:
        message["id"] = request_id
    if retry_key is not None:
        message["retry_key"] = retry_key
    return pack(message)


def decode_reply(data: bytes) -> Reply:
    """Client side: a reply map into a Reply. Raises ProtocolError(bad_message) on a malformed one."""
    message = unpack(data)
    if not isinstance(message, dict) or not isinstance(message.get("ok"), bool):
        raise ProtocolError(ErrorCode.BAD_MESSAGE, "a reply is a map with a boolean 'ok'")
    if message.get("v") != PROTOCOL_VERSION:
        raise ProtocolError(ErrorCode.UNSUPPORTED_VERSION,
                            f"the daemon speaks protocol {message.get('v')!r}, this client {PROTOCOL_VERSION}")
    if message["ok"]:
        result = message.get("result")
        return Reply(ok=True, cmd=message.get("cmd"), id=message.get("id"),
                     result=result if isinstance(result, dict) else {})
    error = message.get("error")
    if not isinstance(error, dict):
        raise ProtocolError(ErrorCode.BAD_MESSAGE, "an error reply has an 'error' map")
    return Reply.failure(str(error.get("code")), str(error.get("message")), message.get("cmd"), message.get("id"))
