"""The mailbox between the command thread and the control thread: a command runs once or is refused."""
from __future__ import annotations

import sys
import threading
import time

import pytest

from daemon.mailbox import LoopBusy, Mailbox


def call_in_thread(mailbox: Mailbox, action, timeout: float):
    """Start mailbox.call(action, timeout) on another thread; returns (thread, outcome list)."""
    outcome = []

    def caller():
        try:
            outcome.append(("result", mailbox.call(action, timeout)))
        except LoopBusy as error:
            outcome.append(("busy", str(error)))

    thread = threading.Thread(target=caller)
    thread.start()
    return thread, outcome


def test_a_command_the_loop_does_not_take_in_time_is_refused_and_never_runs():
    mailbox, ran = Mailbox(), []
    with pytest.raises(LoopBusy, match="within 0.05 s"):
        mailbox.call(lambda: ran.append(1), 0.05)
    mailbox.drain()
    assert ran == []


def test_a_closed_mailbox_refuses_at_once_and_says_why():
    mailbox = Mailbox()
    mailbox.close("stopping")
    with pytest.raises(LoopBusy, match="the daemon is stopping"):
        mailbox.call(lambda: 1, 10.0)


def test_a_command_waiting_when_the_mailbox_closes_is_refused_then_not_after_its_timeout():
    mailbox, ran = Mailbox(), []
    thread, outcome = call_in_thread(mailbox, lambda: ran.append(1), 30.0)
    while mailbox._queue.empty():  # queued, waiting for a drain that will not come
        time.sleep(0.01)
    mailbox.close("stopping")
    thread.join(5.0)  # far below the call's own 30 s
    assert not thread.is_alive()
    assert outcome == [("busy", "the daemon is stopping: it takes no more commands")]
    mailbox.drain()
    assert ran == []


def test_a_command_the_loop_has_started_still_completes_after_close():
    mailbox = Mailbox()
    started, release = threading.Event(), threading.Event()

    def action():
        started.set()
        release.wait(5.0)
        return "done"

    thread, outcome = call_in_thread(mailbox, action, 30.0)
    while mailbox._queue.empty():
        time.sleep(0.01)
    control = threading.Thread(target=mailbox.drain)
    control.start()
    assert started.wait(5.0)
    mailbox.close("stopping")
    release.set()
    control.join(5.0)
    thread.join(5.0)
    assert outcome == [("result", "done")]


def test_posted_counts_the_actions_queued_and_not_those_refused():
    # status reports it (loop_commands): the bad-input tests read "never reached the control thread" off it
    mailbox = Mailbox()
    assert mailbox.posted == 0
    mailbox.post(lambda: 1)
    with pytest.raises(LoopBusy):
        mailbox.call(lambda: 2, 0.01)  # queued, then cancelled: it was handed over all the same
    assert mailbox.posted == 2
    mailbox.drain()
    mailbox.close("stopping")
    with pytest.raises(LoopBusy, match="stopping"):
        mailbox.post(lambda: 3)
    assert mailbox.posted == 2


def test_an_action_that_raises_systemexit_reaches_its_caller_and_ends_the_drain():
    # Before, only Exception reached the Future: a SystemExit killed the control thread and left the caller
    # (the command thread) waiting for ever, and with it the daemon's shutdown.
    mailbox, outcome = Mailbox(), []

    def caller():
        try:
            mailbox.call(lambda: sys.exit(3), 5.0)
        except SystemExit as error:
            outcome.append(error.code)

    thread = threading.Thread(target=caller)
    thread.start()
    while mailbox._queue.empty():  # queued (posted counts just before the put)
        time.sleep(0.001)
    with pytest.raises(SystemExit):
        mailbox.drain()
    thread.join(2)
    assert not thread.is_alive() and outcome == [3]
