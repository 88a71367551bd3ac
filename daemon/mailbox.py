"""How other threads hand work to the control thread without ever making it wait.

``post(action)`` queues a zero-argument callable and returns a Future; the control thread runs queued
actions in ``drain()`` at the start of a cycle (non-blocking: it takes only what is already there).
``call(action, timeout)`` posts and waits; if the loop does not take the action in time it is cancelled,
so a timed-out command can never run later, and LoopBusy is raised.
"""
from __future__ import annotations

import queue
from concurrent.futures import CancelledError, Future
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Callable, TypeVar

from drivers.errors import DnctlError

T = TypeVar("T")


class LoopBusy(DnctlError, TimeoutError):
    """The control loop did not take a command in time (it is stalled or overloaded)."""


class Mailbox:
    def __init__(self):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()

    def post(self, action: Callable[[], T]) -> Future:
        future: Future = Future()
        self._queue.put((action, future))
        return future

    def call(self, action: Callable[[], T], timeout: float) -> T:
        future = self.post(action)
        try:
            return future.result(timeout)
        except (FutureTimeout, CancelledError):
            if future.cancel():
                raise LoopBusy(f"the control loop did not take the command within {timeout:g} s") from None
            return future.result()  # it started just now: wait for it to finish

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
