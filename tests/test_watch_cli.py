"""`dnctl watch`'s view (tools.cmd_daemon.WatchView): it says when the daemon stopped or went quiet
instead of showing its last state as live."""
from __future__ import annotations

from tests.test_status_reply import wire_status
from tools.cmd_daemon import WatchView
from tools.status_reply import StatusReply


def status(**changes) -> StatusReply:
    return StatusReply.from_wire(wire_status(**{"camera": "sim", "motors": "sim", "clock": "realtime", "rate_hz": 30.0,
                                                **changes}))


STATUS = status()
CYCLE = {"index": 7, "mode": "CONTROL", "overruns": 0, "timing": {"total": 4.0, "plan": 2.0, "lateness": 0.1},
         "torque": [0.158], "torque_on": True, "position": [0.3], "chamfer": 12.0, "loss_before": 0.01,
         "loss_after": 0.009, "initialiser": "shift"}


def test_a_stopping_event_ends_the_live_view_with_its_reason():
    view = WatchView(STATUS)
    view.add("cycle", CYCLE)
    assert view.stopped is None and "stopped" not in view.render()
    view.add("event", {"kind": "stopping", "reason": "SIGTERM", "index": 8, "time": 1.0, "v": 1, "type": "event"})
    assert view.stopped == "SIGTERM"
    assert "the daemon stopped (SIGTERM): the view above is its last state" in view.render()


def test_silence_marks_the_view_stale():
    now = [100.0]
    view = WatchView(STATUS, clock=lambda: now[0])
    now[0] += 2.0
    assert "NO TELEMETRY for 2 s" in view.render()  # nothing at all since the start
    view.add("cycle", CYCLE)
    now[0] += 1.0
    assert "NO TELEMETRY" not in view.render()
    now[0] += 4.0
    assert "NO TELEMETRY for 5 s: the daemon is stalled or gone; the view above is stale" in view.render()


def test_silence_is_three_periods_at_a_slow_rate():
    now = [0.0]
    view = WatchView(status(rate_hz=1.0), clock=lambda: now[0])
    view.add("cycle", CYCLE)
    now[0] += 2.5
    assert "NO TELEMETRY" not in view.render()  # a 1 Hz daemon is not silent after 2.5 s
    now[0] += 1.0
    assert "NO TELEMETRY" in view.render()


def test_a_daemon_that_stops_before_any_cycle_says_so():
    view = WatchView(STATUS)
    view.add("event", {"kind": "stopping", "reason": "SIGTERM", "index": 0, "time": 0.0, "v": 1, "type": "event"})
    assert "waiting for telemetry" in view.render() and "the daemon stopped (SIGTERM)" in view.render()


def test_rate_and_lateness_say_what_window_they_cover():
    now = [0.0]
    view = WatchView(STATUS, clock=lambda: now[0])
    view.add("cycle", CYCLE)
    first = view.render()
    assert "rate - Hz" in first and "(last 1 cycles)" in first  # one cycle gives no rate, not "0.0 Hz"
    now[0] += 0.1
    view.add("cycle", {**CYCLE, "index": 10})
    assert "rate 30.0 Hz" in view.render() and "(last 2 cycles)" in view.render()


def test_the_devices_warnings_show_in_full_until_a_health_event_clears_them():
    warning = ("motor 2 is within 10 C of its 80 C Temperature Limit, where it cuts its torque: let it cool, lower "
               "the load")
    view = WatchView(status(warnings=[warning]))
    assert f"WARNING    {warning}" in view.render()  # before any cycle: as status gave it
    view.add("cycle", CYCLE)
    assert f"WARNING    {warning}" in view.render()  # in full: not cut like an event line
    view.add("event", {"kind": "health", "warnings": [], "index": 9, "time": 1.0, "v": 1, "type": "event"})
    assert "WARNING" not in view.render() and "health" in view.render()  # cleared; the event is listed


def test_a_restarted_daemon_restarts_the_view_instead_of_mixing_two_daemons_cycles():
    now = [0.0]
    view = WatchView(status(pid=10), clock=lambda: now[0])
    for k in range(30):  # the first daemon, at cycle 5000 and up
        now[0] += 1 / 30
        view.add("cycle", {**CYCLE, "index": 5000 + k})
    assert abs(view.rate() - 30.0) < 0.5
    now[0] += 10.0  # killed; systemd starts a new one, which numbers its cycles from 0
    view.add("cycle", {**CYCLE, "index": 0})
    assert view.restarted and view.rate() is None  # not (0 - 5000) / 10 s
    view.restart(status(pid=11, clock="lockstep", rate_hz=1.0))
    assert view.silence_s == 3.0  # the new daemon's rate
    for k in range(1, 30):
        now[0] += 1 / 30
        view.add("cycle", {**CYCLE, "index": k})
    assert not view.restarted and abs(view.rate() - 30.0) < 0.5
    assert "lockstep" in view.render() and "(restarted)" in view.render() and "pid 11" in view.render()
    view.add("event", {"kind": "started", "pid": 12, "clock": "realtime", "mode": "IDLE", "fault": None,
                       "index": 0, "time": 0.0, "v": 1, "type": "event"})
    assert view.restarted  # its started event, should its first cycles be missed
