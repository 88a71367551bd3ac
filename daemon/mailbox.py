"""How other threads hand work to the control thread without ever making it wait.

``post(action)`` queues a zero-argument callable and returns a Future; the control thread runs queued
actions in ``drain()`` at the start of a cycle (non-blocking: it takes only what is already there).
``call(action, timeout)`` posts and waits; if the loop does not take the action in time it is cancelled,
so a timed-out command can never run later, and LoopBusy is raised. ``close(reason)``, when the daemon
stops, refuses every command from then on, those already waiting included, at once and saying why.
``posted`` counts the actions queued since the mailbox was made (`status` reports it as loop_commands):
a request that never reaches the control thread leaves it unchanged.
"""
from __future__ import annotations

import queue
from concurrent.futures import CancelledError, Future
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Callable, Optional, TypeVar

from drivers.errors import DnctlError

T = TypeVar("T")


class LoopBusy(DnctlError, TimeoutError):
    """The control loop did not take a command in time (it is stalled or overloaded), or takes no more
    (the daemon is stopping)."""


class Mailbox:
    def __init__(self):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._closed: Optional[str] = None  # why no more commands are taken
        self.posted = 0  # actions queued so far (refused ones not); written by the posting thread only

    def post(self, action: Callable[[], T]) -> Future:
        """Queue ``action``; LoopBusy once closed."""
        if self._closed is not None:
            raise self._refusal()
        future: Future = Future()
        self.posted += 1
        self._queue.put((action, future))
        return future

    def call(self, action: Callable[[], T], timeout: float) -> T:
        future = self.post(action)
        try:
            return future.result(timeout)
        except (FutureTimeout, CancelledError):
            if future.cancel():
                if self._closed is not None:
                    raise self._refusal() from None
                raise LoopBusy(f"the control loop did not take the command within {timeout:g} s") from None
            return future.result()  # it started just now: wait for it to finish

    def _refusal(self) -> LoopBusy:
        return LoopBusy(f"the daemon is {self._closed}: it takes no more commands")

    def close(self, reason: str) -> None:
        """Any thread: take no more commands (``reason``, e.g. "stopping", goes into the refusal) and
        cancel those still queued, so that their callers hear it now rather than after their timeout. One
        the control thread has already started runs to its end."""
        self._closed = reason
        while True:
            try:
                _, future = self._queue.get_nowait()
            except queue.Empty:
                return
            future.cancel()

    def drain(self) -> None:
        """Control thread: run every queued action. An action's exception goes to its Future."""
        while True:
            try:
                action, future = self._queue.get_nowait()
            except queue.Empty:
                return
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(action())
            except Exception as error:  # delivered to the caller through its Future
                future.set_exception(error)
            except BaseException as error:  # SystemExit, KeyboardInterrupt: the caller hears it, the loop ends
                future.set_exception(error)
                raise
