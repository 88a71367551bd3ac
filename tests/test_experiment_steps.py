"""dnctl experiment's steps against a scripted daemon status (tools/cmd_experiment.DaemonSteps): an episode
starts only from rest, and a daemon that restarted or changed model stops the experiment."""
from __future__ import annotations

import pytest

from tests.test_status_reply import AnswersStatus, joint_map, model_map, wire_status
from tools.cmd_experiment import REST_HOLD_S, DaemonSteps, ExperimentError


class ScriptedDaemon(AnswersStatus):
    """Answers `status` from a list of (time, velocity) and counts the calls; pid and model as given."""

    def __init__(self, samples, pid=7, model=("/m.pt", "mixed", "ab" * 32), pids=None):
        self.samples = list(samples)
        self.pid, self.pids = pid, list(pids or [])
        self.model = model

    def call(self, cmd, **args):
        time, velocity = self.samples.pop(0) if len(self.samples) > 1 else self.samples[0]
        pid = self.pids.pop(0) if self.pids else self.pid
        return wire_status(pid=pid, rate_hz=30.0, mode="IDLE", fault=None, time=time,
                           joint=joint_map(velocity=[velocity]),
                           model=None if self.model is None else model_map(path=self.model[0], method=self.model[1],
                                                                           weights_sha256=self.model[2]))


def steps(daemon):
    s = DaemonSteps(daemon, telemetry=None)
    s.model = daemon.model
    return s


def test_settle_waits_until_the_joint_has_been_still_for_the_hold_time(monkeypatch):
    monkeypatch.setattr("time.sleep", lambda s: None)
    # moving until 6 s, then still: done once the hold time has passed after 6 s (and at least 2 s)
    samples = [(0.1 * k, 0.8 if 0.1 * k < 6.0 else 0.0) for k in range(200)]
    daemon = ScriptedDaemon([samples[0]] + samples)
    steps(daemon).settle(2.0)
    finished = samples[200 - len(daemon.samples)][0]
    assert 6.0 + REST_HOLD_S <= finished < 6.0 + REST_HOLD_S + 0.25


def test_settle_gives_up_on_an_object_that_never_rests(monkeypatch):
    monkeypatch.setattr("time.sleep", lambda s: None)
    daemon = ScriptedDaemon([(0.0, 1.0)] + [(1.0 * k, 1.0) for k in range(200)])
    with pytest.raises(ExperimentError, match="did not come to rest"):
        steps(daemon).settle(1.0)


def test_a_restarted_daemon_or_another_model_stops_the_experiment(monkeypatch):
    monkeypatch.setattr("time.sleep", lambda s: None)
    with pytest.raises(ExperimentError, match=r"the daemon restarted \(pid 7 -> 8\)"):
        steps(ScriptedDaemon([(0.0, 0.0)], pids=[7, 8])).settle(1.0)
    changed = steps(ScriptedDaemon([(0.0, 0.0)], model=("/m.pt", "shift", "ab" * 32)))
    changed.model = ("/m.pt", "mixed", "ab" * 32)
    with pytest.raises(ExperimentError, match="the loaded model changed"):
        changed.settle(1.0)
    # another file loaded from the same path, with the same initialiser: other weights, another model
    replaced = steps(ScriptedDaemon([(0.1 * k, 0.0) for k in range(100)], model=("/m.pt", "mixed", "cd" * 32)))
    replaced.model = ("/m.pt", "mixed", "ab" * 32)
    with pytest.raises(ExperimentError, match=r"changed to /m.pt \(mixed, weights cdcdcdcdcdcd\) during .* it had "
                                              r"loaded /m.pt \(mixed, weights abababababab\)"):
        replaced.settle(1.0)
    # the same model throughout: no complaint (the status times move on, so the rest is seen)
    steps(ScriptedDaemon([(0.1 * k, 0.0) for k in range(100)])).settle(1.0)


def test_a_stop_that_cannot_be_sent_warns_instead_of_hiding_why_the_experiment_stopped(capsys):
    from tools.client import DaemonUnavailable
    from tools.cmd_experiment import _stop

    class Gone:
        def call(self, cmd, **args):
            raise DaemonUnavailable("no dnctl daemon answers")

    _stop(Gone())
    assert "could not stop the daemon (no dnctl daemon answers)" in capsys.readouterr().err


def test_a_signal_while_an_episodes_files_are_written_waits_for_them_then_is_reported():
    import os
    import signal

    from tools.control_run import sigint_deferred

    written = []
    before = signal.getsignal(signal.SIGTERM)
    with sigint_deferred(signal.SIGTERM, signal.SIGHUP) as came:
        os.kill(os.getpid(), signal.SIGTERM)  # delivered at once, between two bytecodes of this block
        written.append("control.png")
    assert written == ["control.png"] and came == [signal.SIGTERM]
    assert signal.getsignal(signal.SIGTERM) is before


class FakeSteps(AnswersStatus):
    """DaemonSteps' interface without a daemon: every episode succeeds; the CONTROL episode number
    ``interrupt_at`` reports a signal that came while its files were written."""

    def __init__(self, interrupt_at=None):
        self.interrupt_at, self.controlled = interrupt_at, 0
        self.client = self
        self.episode_running = False

    def call(self, cmd, **args):  # status, as RunSetting.from_status reads it
        return wire_status(model=model_map(path="/m.pt", horizon=5, method="constant"), camera="sim", motors="sim",
                           scene="rod", tau_max=[0.2], rate_hz=30.0, image_size=64)

    def load(self, model, method):
        pass

    def settle(self, seconds):
        pass

    def no_optimization(self, seconds, out_dir):
        return str(out_dir / "recording")

    def control(self, png, seconds, setting, out_dir, title):
        self.controlled += 1
        return self.controlled == self.interrupt_at


def test_an_interrupt_after_an_episodes_files_counts_that_episode_then_stops_the_experiment(tmp_path):
    from pathlib import Path
    from types import SimpleNamespace

    from tools.cmd_experiment import Finished, _episodes

    args = SimpleNamespace(episodes=3, settle_s=0.0, seconds=1.0, target=str(tmp_path / "t.png"))
    finished = Finished()
    steps = FakeSteps(interrupt_at=2)
    with pytest.raises(KeyboardInterrupt):
        _episodes(args, steps, [Path("/m/rod_T5.pt")], ["constant"], b"", tmp_path, finished)
    assert steps.controlled == 2  # no episode after the interrupted one
    assert len(finished.baseline) == 2 and [len(d) for d in finished.runs.values()] == [2]
    message = finished.describe(tmp_path)
    assert message.startswith("the experiment stopped after 2 No Optimization and 2 CONTROL episodes")
    assert Finished().describe(tmp_path) == "the experiment stopped before it finished an episode"


def test_a_refused_episode_start_leaves_nothing_of_ours_to_stop():
    from tools.client import CommandFailed

    steps = DaemonSteps(ScriptedDaemon([(0.0, 0.0)]), telemetry=None)

    def refused():
        raise CommandFailed("bad_state", "record needs IDLE; the daemon is in RECORD")

    with pytest.raises(CommandFailed):
        steps._start_episode(refused)
    assert not steps.episode_running  # the running recording is another client's: the experiment leaves it
    with pytest.raises(KeyboardInterrupt):
        steps._start_episode(lambda: (_ for _ in ()).throw(KeyboardInterrupt))
    assert steps.episode_running  # interrupted while asking: it may have started, so it is stopped


def test_a_target_stored_without_control_starting_leaves_nothing_of_ours_to_stop():
    # Another client's RECORD began between the settle and set_target: the daemon stores the target but does
    # not control; the experiment must not then stop that recording.
    from tools.control_run import ControlRunError, switch_target

    class RecordingElsewhere(ScriptedDaemon):
        def call(self, cmd, **args):
            return {"pixels": 10, "control": False, "mode": "RECORD"} if cmd == "set_target" else super().call(cmd)

    steps = DaemonSteps(RecordingElsewhere([(0.0, 0.0)]), telemetry=None)
    with pytest.raises(ControlRunError, match="control did not start"):
        steps._start_episode(lambda: switch_target(steps.client, None, b"png"))
    assert not steps.episode_running
