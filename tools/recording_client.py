"""The client side of a recording (`dnctl record`, `dnctl experiment`): start one, follow it to its end,
report it. A recording is ours only when our request started it: never one that ran before we asked.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Optional

from daemon.loop_values import Faulted, RecordDone, RecordProgress, Stopping

if TYPE_CHECKING:
    from tools.status_reply import StatusReply


def record(client, events, minutes: float, out_dir: str) -> int:
    """Start a recording, follow it with a progress bar and report it. A Ctrl-C at any point after the
    request went out stops the recording it started (also one the daemon started before its reply came
    back); a recording that is not ours is never stopped."""
    from tqdm import tqdm

    status = client.status()
    warning = background_warning(status)
    if warning:
        print(f"warning: {warning}", file=sys.stderr)
    running = status.recording
    other = running.path if running else None  # already running before our request: never ours
    path, bar, done = None, None, None
    try:
        path, total = start_recording(client, minutes, out_dir, other)
        print(f"recording {total} frames to {path}", file=sys.stderr)
        bar = tqdm(total=total, unit="frame", file=sys.stderr, dynamic_ncols=True)
        done = follow_recording(client, events, path, bar)
    except KeyboardInterrupt:
        path = path or _our_running_recording(client.status(), minutes, out_dir, other)
        if path is None:
            raise  # interrupted before the daemon started it: nothing to stop
        bar = bar or tqdm(unit="frame", file=sys.stderr, dynamic_ncols=True)
        bar.write("stopping the recording ...", file=sys.stderr)  # stdout carries only the path
        client.call("stop")
        done = follow_recording(client, events, path, bar)
        report_recording(done, path)
        return 130
    finally:
        if bar is not None:
            bar.close()
    report_recording(done, path)
    return 0 if done and done.complete else 1


def background_warning(status: StatusReply) -> Optional[str]:
    """What to say before recording from a real camera with no captured background, where perception
    subtracts one (``perception.background = "captured"``): the binary images are then made against a
    uniform grey, and a real curtain is not uniform (None otherwise: the simulation's curtain is)."""
    if status.source != "hardware" or status.has_background:
        return None
    if (status.perception or {}).get("background") != "captured":
        return None
    return ("no background has been captured: the binary images are made against a uniform grey "
            "(perception.curtain_level), and a model trained on them may see the curtain as the object. With "
            "the object out of view, run `dnctl capture-background` first (Ctrl-C stops this recording; "
            "`dnctl capture-target now.png` saves the binary image the camera gives now)")


def _our_running_recording(status: StatusReply, minutes: float, out_dir: str, other: Optional[str]) -> Optional[str]:
    """The path of the recording ``status`` shows running when it can be the one our ``record`` of
    ``minutes`` into ``out_dir`` started: not ``other`` (the one running before we asked), of that length
    and place, and not closing. Else None: it is another client's."""
    from daemon.protocol import recording_frames

    running = status.recording
    if running is None or running.closing or running.path == other:
        return None
    if running.total != recording_frames(minutes, status.rate_hz):
        return None
    if out_dir and Path(running.path).parent != Path(out_dir):
        return None
    return running.path


def start_recording(client, minutes: float, out_dir: str, other: Optional[str] = None) -> tuple[str, int]:
    """(path, frames) of the recording that ``record`` started. A retried request whose first copy ran is
    answered from that run (retry_key, tools.client). Where the daemon does not have that reply (an older
    daemon, or one restarted in between) the retry is refused (bad_state, not IDLE) while the recording its
    first copy started runs: followed when the running recording can be ours (``_our_running_recording``;
    ``other``: the recording that ran before we asked), else the refusal stands (it is another's)."""
    from tools.client import CommandFailed

    retries = client.retries
    try:
        started = client.record(minutes, out_dir=out_dir)
    except CommandFailed as error:
        if error.code != "bad_state" or client.retries == retries:
            raise  # refused at the first attempt: another recording, CONTROL or FAULT
        status = client.status()
        path = _our_running_recording(status, minutes, out_dir, other)
        if path is None:
            raise
        return path, status.recording.total
    return started.path, started.frames


@dataclass(frozen=True)
class RecordingOutcome:
    """How a recording ended, as far as the client learnt: frames written and dropped (None when only the
    fault is known), whether it completed, the daemon's fault text and the recorder's error (a write that
    failed, a full disk; "" if none)."""

    frames: Optional[int]
    dropped: int
    complete: bool
    fault: str = ""
    error: str = ""


# How long a recording may stay out of status behind another one that started while it was being closed:
# the daemon gives a hung writer 20 s (daemon.recorder.STOP_TIMEOUT_S).
HIDDEN_CLOSE_S = 30.0


def follow_recording(client, events, path: str, bar, clock=time.monotonic) -> RecordingOutcome:
    """Progress until the recording at ``path`` ends: its record_done event, or (if events were lost)
    the status saying it is no longer recording, or the daemon no longer answering or restarted. A fault
    or a stop of the daemon on the way is kept as the reason."""
    from tools.client import DaemonUnavailable

    last_poll, reason, pid, hidden_since = clock(), "", None, None
    kept = "what it wrote is kept, `dnctl dataset info` checks it"
    while True:
        item = events.receive(0.5)
        if item is not None:
            message = item[1]
            kind = message.get("kind")
            if kind == Faulted.kind:
                reason = f"the daemon faulted: {message['reason']}"
            elif kind == Stopping.kind:
                reason = f"the daemon stopped ({message['reason']})"
            elif message.get("path") == path and kind in (RecordProgress.kind, RecordDone.kind):
                bar.set_postfix(dropped=message["dropped"], refresh=False)
                # the bar counts RECORD cycles: progress says them as frames, done as frames written + dropped
                cycles = message["frames"] + (message["dropped"] if kind == RecordDone.kind else 0)
                bar.update(cycles - bar.n)  # one redraw per message
                if kind == RecordDone.kind:
                    return RecordingOutcome(message["frames"], message["dropped"], bool(message["complete"]),
                                            reason, str((message.get("summary") or {}).get("error") or ""))
        if clock() - last_poll > 2.0:
            last_poll = clock()
            try:
                status = client.status()
            except DaemonUnavailable:
                return RecordingOutcome(None, 0, False, reason or f"the daemon no longer answers (killed?); {kept}")
            pid = status.pid if pid is None else pid
            if status.pid != pid:  # systemd restarted it between two polls
                return RecordingOutcome(None, 0, False, f"the daemon restarted (pid {pid} -> {status.pid}); {kept}")
            if status.recording is None or status.recording.path != path:
                closed = [r for r in [status.last_recording, *status.recent_recordings] if r and r.path == path]
                fault = f"the daemon faulted: {status.fault}" if status.fault else reason
                if closed:
                    ours = closed[0]
                    bar.update(ours.frames + ours.dropped - bar.n)
                    return RecordingOutcome(ours.frames, ours.dropped, bool(ours.complete), fault)
                # Another client's recording began while ours was still being closed (status shows the
                # newer one): ours is listed once its dataset is closed.
                hidden_since = clock() if hidden_since is None else hidden_since
                if status.recording is not None and clock() - hidden_since < HIDDEN_CLOSE_S:
                    continue
                return RecordingOutcome(None, 0, False, fault or f"the daemon no longer knows this recording; {kept}")


def report_recording(done: Optional[RecordingOutcome], path: str) -> None:
    if done and done.fault:
        print(done.fault, file=sys.stderr)
    if done and done.error:
        print(f"the recorder stopped writing: {done.error}", file=sys.stderr)
    if done and done.frames is not None:
        print(f"{done.frames} frames, {done.dropped} dropped{'' if done.complete else ' (incomplete)'}",
              file=sys.stderr)
    if done and done.frames == 0:
        print("nothing was recorded", file=sys.stderr)
    else:
        print(path)
