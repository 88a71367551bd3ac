"""`dnctl record`'s follow-up of a recording (tools.recording_client): why it ended reaches the user, and no
path is printed for a recording that holds nothing. Scripted events and status, no daemon."""
from __future__ import annotations

import pytest

from tests.test_status_reply import AnswersStatus, recording_map, result_map, wire_status
from tools.client import CommandFailed, DaemonUnavailable
from tools.recording_client import follow_recording, record, report_recording, start_recording

PATH = "/data/rod-20261217-230927"


class ScriptedEvents:
    def __init__(self, *messages):
        self._messages = list(messages)

    def receive(self, timeout_s):
        return ("event", self._messages.pop(0)) if self._messages else None


class Bar:
    n = 0

    def update(self, k):
        self.n += k

    def set_postfix(self, refresh=True, **_):
        pass


class DeadClient(AnswersStatus):
    def call(self, cmd, **args):
        raise DaemonUnavailable("no dnctl daemon answers")


def test_a_fault_before_any_frame_is_the_reason_and_no_path_is_printed(capsys):
    events = ScriptedEvents({"kind": "fault", "reason": "UnsafeCommand: stale command"},
                            {"kind": "record_done", "path": PATH, "frames": 0, "dropped": 0, "complete": False})
    done = follow_recording(DeadClient(), events, PATH, Bar())
    assert (done.frames, done.complete) == (0, False)
    report_recording(done, PATH)
    out, err = capsys.readouterr()
    assert "the daemon faulted: UnsafeCommand: stale command" in err and "nothing was recorded" in err
    assert PATH not in out


def test_a_daemon_stopped_mid_recording_says_so_and_names_the_kept_recording(capsys):
    events = ScriptedEvents({"kind": "record_progress", "path": PATH, "frames": 135, "dropped": 0},
                            {"kind": "stopping", "reason": "SIGINT"},
                            {"kind": "record_done", "path": PATH, "frames": 135, "dropped": 0, "complete": False})
    done = follow_recording(DeadClient(), events, PATH, Bar())
    report_recording(done, PATH)
    out, err = capsys.readouterr()
    assert "the daemon stopped (SIGINT)" in err and "135 frames, 0 dropped (incomplete)" in err
    assert out.strip() == PATH


def every_poll_due():
    ticks = iter(range(0, 100000, 3))
    return lambda: next(ticks)


def test_a_daemon_that_vanishes_is_reported_with_where_its_data_is(capsys):
    done = follow_recording(DeadClient(), ScriptedEvents(), PATH, Bar(), clock=every_poll_due())
    assert done.frames is None and "no longer answers" in done.fault
    report_recording(done, PATH)
    out, err = capsys.readouterr()
    assert "dnctl dataset info" in err and out.strip() == PATH


@pytest.mark.parametrize("frames", [1, 900])
def test_a_recording_with_frames_prints_its_path(frames, capsys):
    events = ScriptedEvents({"kind": "record_done", "path": PATH, "frames": frames, "dropped": 0, "complete": True})
    report_recording(follow_recording(DeadClient(), events, PATH, Bar()), PATH)
    assert capsys.readouterr().out.strip() == PATH


class StatusClient(AnswersStatus):
    def __init__(self, *statuses):
        self._statuses = list(statuses)

    def call(self, cmd, **args):
        return self._statuses.pop(0)


def status(pid, recording=None, last=None, mode="RECORD"):
    return wire_status(pid=pid, recording=recording, last_recording=last, mode=mode, fault=None)


def test_a_daemon_restarted_between_two_polls_ends_the_wait():
    client = StatusClient(status(100, recording=recording_map(PATH, frames=10)), status(200, mode="IDLE"))
    done = follow_recording(client, ScriptedEvents(), PATH, Bar(), clock=every_poll_due())
    assert done.frames is None and "the daemon restarted (pid 100 -> 200)" in done.fault


def test_a_recording_the_daemon_no_longer_knows_ends_the_wait():
    client = StatusClient(status(100, mode="IDLE", last=result_map("/data/another")))
    done = follow_recording(client, ScriptedEvents(), PATH, Bar(), clock=every_poll_due())
    assert done.frames is None and "no longer knows this recording" in done.fault


def test_a_recording_closing_behind_another_clients_is_waited_for_then_found_in_recent_recordings():
    # Ours ended and is being closed when another client starts one: status shows theirs, and the other
    # one may end (and become last_recording) before ours is closed. Ours is in recent_recordings then.
    theirs = recording_map("/data/theirs", frames=3, total=300)
    ours = result_map(PATH, frames=90, dropped=0, complete=False)
    client = StatusClient(status(100, recording=theirs), status(100, recording=theirs),
                          {**status(100, mode="IDLE", last=result_map("/data/theirs", frames=3)),
                           "recent_recordings": [ours, result_map("/data/theirs", frames=3)]})
    done = follow_recording(client, ScriptedEvents(), PATH, Bar(), clock=every_poll_due())
    assert (done.frames, done.complete, done.fault) == (90, False, "")


def test_a_recording_hidden_behind_another_for_longer_than_a_close_takes_is_given_up():
    from tools.recording_client import HIDDEN_CLOSE_S

    theirs = recording_map("/data/theirs", frames=3, total=300)
    client = StatusClient(*[status(100, recording=theirs)] * 100)
    done = follow_recording(client, ScriptedEvents(), PATH, Bar(), clock=every_poll_due())
    assert done.frames is None and "no longer knows this recording" in done.fault
    polls = 100 - len(client._statuses)
    # it waited (several polls, not the first one's verdict), and gave up within its bound: the clock moves
    # 3 s per reading, so HIDDEN_CLOSE_S passes within HIDDEN_CLOSE_S / 3 polls
    assert 2 <= polls <= HIDDEN_CLOSE_S / 3


def test_a_recording_the_disk_ended_says_why(capsys):
    error = f"{PATH}/frames.log: only 8656 of 24668 bytes written (disk full?, 0 KiB free on its disk)"
    events = ScriptedEvents({"kind": "record_done", "path": PATH, "frames": 84, "dropped": 2, "complete": False,
                             "summary": {"path": PATH, "frames": 84, "dropped": 2, "error": error}})
    done = follow_recording(DeadClient(), events, PATH, Bar())
    report_recording(done, PATH)
    out, err = capsys.readouterr()
    assert f"the recorder stopped writing: {error}" in err and "84 frames, 2 dropped (incomplete)" in err
    assert out.strip() == PATH


class RetryingRecordClient(AnswersStatus):
    """`record`'s first reply lost (retries + 1) and its retry refused as the started recording runs, or
    refused at once (retries unchanged)."""

    def __init__(self, lost_first_reply: bool, recording):
        self.retries = 0
        self._lost = lost_first_reply
        self._recording = recording

    def call(self, cmd, **args):
        if cmd == "status":
            return {**status(100, recording=self._recording), "rate_hz": 30.0}
        self.retries += int(self._lost)
        raise CommandFailed("bad_state", "record needs IDLE (the daemon is in RECORD)")


def running(total=10800, closing=False, path=PATH):
    return recording_map(path, frames=3, total=total, dropped=0, closing=closing)


def test_a_record_retried_after_a_lost_reply_follows_the_recording_it_started():
    assert start_recording(RetryingRecordClient(True, running()), 6.0, "") == (PATH, 10800)
    assert start_recording(RetryingRecordClient(True, running()), 6.0, "/data/") == (PATH, 10800)


def test_a_refused_retry_never_takes_the_recording_that_ran_before_it_asked():
    with pytest.raises(CommandFailed, match="bad_state"):
        start_recording(RetryingRecordClient(True, running()), 6.0, "", other=PATH)


@pytest.mark.parametrize("lost, recording, out_dir", [
    (False, running(), ""),                         # refused at the first attempt: not ours
    (True, None, ""),                               # nothing runs
    (True, running(total=1800), ""),                # another length: another client's recording
    (True, running(), "/elsewhere"),                # another place
    (True, running(closing=True), ""),              # one that is ending
])
def test_a_record_refused_for_a_recording_that_is_not_its_own_is_an_error(lost, recording, out_dir):
    with pytest.raises(CommandFailed, match="bad_state"):
        start_recording(RetryingRecordClient(lost, recording), 6.0, out_dir)


class InterruptedRecordClient(AnswersStatus):
    """A Ctrl-C while `record` waits for its reply. ``started``: the recording running once the request
    went out (None: the request never reached the daemon); ``before``: the one running before it. Counts
    the stops it is sent."""

    def __init__(self, started, before=None):
        self.retries = 0
        self.stops = 0
        self._recording = before
        self._started = started

    def call(self, cmd, **args):
        if cmd == "record":
            self._recording = self._started
            raise KeyboardInterrupt
        if cmd == "stop":
            self.stops += 1
            return {"stopped": "RECORD", "mode": "IDLE"}
        return {**status(100, recording=self._recording), "rate_hz": 30.0}


def test_ctrl_c_before_the_record_reply_stops_the_recording_the_daemon_started(capsys):
    client = InterruptedRecordClient(running())
    events = ScriptedEvents({"kind": "record_done", "path": PATH, "frames": 40, "dropped": 0, "complete": False})
    assert record(client, events, 6.0, "") == 130
    out, err = capsys.readouterr()
    assert client.stops == 1 and out.strip() == PATH and "40 frames, 0 dropped (incomplete)" in err


@pytest.mark.parametrize("started, before", [
    (None, None),                      # the request never reached the daemon
    (running(total=1800), None),       # another length: another client's
    (running(), running()),            # the same length and place, but it ran before we asked: refused us
])
def test_ctrl_c_before_the_record_reply_stops_nothing_that_is_not_its_own(started, before):
    client = InterruptedRecordClient(started, before)
    with pytest.raises(KeyboardInterrupt):
        record(client, ScriptedEvents(), 6.0, "")
    assert client.stops == 0


class FollowInterruptedClient(AnswersStatus):
    """The recording starts; the Ctrl-C comes while its progress is followed."""

    retries = 0
    stops = 0

    def call(self, cmd, **args):
        if cmd == "record":
            return {"path": PATH, "frames": 10800}
        if cmd == "status":
            return {**status(100), "rate_hz": 30.0}
        self.stops += cmd == "stop"
        return {"stopped": "RECORD", "mode": "IDLE"}


class InterruptingEvents(ScriptedEvents):
    def __init__(self, *messages):
        super().__init__(*messages)
        self._interrupted = False

    def receive(self, timeout_s):
        if not self._interrupted:
            self._interrupted = True
            raise KeyboardInterrupt
        return super().receive(timeout_s)


def test_ctrl_c_while_following_stops_the_recording_and_prints_its_path(capsys):
    client = FollowInterruptedClient()
    events = InterruptingEvents({"kind": "record_done", "path": PATH, "frames": 70, "dropped": 0,
                                 "complete": False})
    assert record(client, events, 6.0, "") == 130
    assert client.stops == 1 and capsys.readouterr().out.strip() == PATH


@pytest.mark.parametrize("changes, warned", [
    ({"source": "hardware", "perception": {"background": "captured"}}, True),
    ({"source": "hardware", "perception": {"background": "captured"}, "has_background": True}, False),
    ({"source": "hardware", "perception": {"background": "running"}}, False),  # follows the frames itself
    ({"source": "rod", "perception": {"background": "captured"}}, False),  # the simulated curtain is uniform
])
def test_recording_from_a_real_camera_without_a_captured_background_is_warned(changes, warned):
    from tests.test_status_reply import wire_status
    from tools.recording_client import background_warning
    from tools.status_reply import StatusReply

    warning = background_warning(StatusReply.from_wire(wire_status(**changes)))
    assert bool(warning) == warned
    if warned:
        assert warning.startswith("no background has been captured") and "dnctl capture-background" in warning


def test_record_says_the_background_warning_before_it_starts(capsys):
    class Hardware(InterruptedRecordClient):
        def call(self, cmd, **args):
            reply = super().call(cmd, **args)
            return {**reply, "source": "hardware", "perception": {"background": "captured"}} if cmd == "status" \
                else reply

    with pytest.raises(KeyboardInterrupt):
        record(Hardware(None), ScriptedEvents(), 6.0, "")
    assert "warning: no background has been captured" in capsys.readouterr().err


def test_the_bar_counts_cycles_and_never_runs_backwards_when_frames_were_dropped():
    # record_progress's frames are RECORD cycles, record_done's the frames written (docs/protocol.md)
    class RecordingBar(Bar):
        def __init__(self):
            self.positions = []

        def update(self, k):
            super().update(k)
            self.positions.append(self.n)

    events = ScriptedEvents({"kind": "record_progress", "path": PATH, "frames": 30, "dropped": 2},
                            {"kind": "record_progress", "path": PATH, "frames": 60, "dropped": 3},
                            {"kind": "record_done", "path": PATH, "frames": 57, "dropped": 3, "complete": True})
    bar = RecordingBar()
    done = follow_recording(DeadClient(), events, PATH, bar)
    assert bar.positions == [30, 60, 60] and (done.frames, done.dropped) == (57, 3)
