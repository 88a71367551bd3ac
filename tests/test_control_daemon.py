"""CONTROL end to end: the real daemon on the simulated rod (lockstep) driven by `dnctl`: load-model,
set-target starts control (a new target switches at once), telemetry carries the planner's figures, stop;
`dnctl control-report` follows a run and writes it."""
from __future__ import annotations

import json
import subprocess
import time

import numpy as np
import pytest

from test_daemon_support import DNCTL, ROOT, DaemonProcess, wait_until


@pytest.fixture(scope="module")
def daemon():
    process = DaemonProcess(clock="lockstep").start()
    yield process
    process.cleanup()


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    """An untrained exported rod model (M 1, T 5): the plumbing, not the quality of control."""
    from model.export import export_untrained
    return export_untrained(tmp_path_factory.mktemp("models") / "rod_T5.pt")


def target(daemon, tmp_path, angle: float):
    path = tmp_path / f"target_{angle}.png"
    daemon.dnctl("sim", "target", "--scene", "rod", "--pose", f"angle={angle}", "--out", str(path), check=True)
    return path


def cycles(daemon, count: int) -> list[dict]:
    result = daemon.dnctl("telemetry", "--json", "--count", str(count), "--topics", "cycle", check=True)
    return [json.loads(line) for line in result.stdout.splitlines()]


def test_control_toward_a_target_and_back_to_idle(daemon, model_path, tmp_path):
    from model.loading import weights_sha256

    digest = weights_sha256(model_path)  # which weights run, as `dnctl model info` names them
    loaded = daemon.dnctl("load-model", str(model_path), check=True).stdout
    assert "T=5, M=1" in loaded and f"weights {digest[:12]}" in loaded
    status = daemon.status()
    assert status["mode"] == "IDLE" and status["model"]["weights_sha256"] == digest
    assert f"weights {digest[:12]})" in daemon.dnctl("status", check=True).stdout
    result = daemon.dnctl("set-target", str(target(daemon, tmp_path, 0.45)), check=True)
    assert "controlling toward it" in result.stdout and "CONTROL" in result.stdout
    records = [r for r in cycles(daemon, 20) if r["mode"] == "CONTROL"]
    assert len(records) >= 10
    for record in records:
        assert record["torque_on"] and abs(record["torque"][0]) <= 0.2 + 1e-9
        assert record["loss_before"] >= 0 and record["loss_after"] >= 0
        assert record["initialiser"] in ("constant", "shift")
        assert record["plan_ms"] > 0 and record["chamfer"] >= 0
    first_chamfer = records[-1]["chamfer"]

    second = target(daemon, tmp_path, 2.5)
    daemon.dnctl("set-target", str(second), check=True)  # switches at once
    assert daemon.status()["mode"] == "CONTROL"
    after = [r for r in cycles(daemon, 5) if r["mode"] == "CONTROL"]
    assert after and all(abs(r["chamfer"] - first_chamfer) > 1.0 for r in after)
    # the new target is the one controlled toward: telemetry's target image is the second PNG's mask
    import base64

    import cv2
    expected = (cv2.imread(str(second), cv2.IMREAD_GRAYSCALE) > 0).astype(np.uint8) * 255
    shown = daemon.dnctl("telemetry", "--json", "--count", "1", "--topics", "image", check=True)
    message = json.loads(shown.stdout.splitlines()[0])
    image = np.frombuffer(base64.b64decode(message["target"]), np.uint8).reshape(message["height"], -1)
    assert expected.shape == image.shape and np.array_equal(image, expected)

    assert "CONTROL -> IDLE" in daemon.dnctl("stop", check=True).stdout
    assert wait_until(lambda: daemon.status()["mode"] == "IDLE", 10)
    idle = cycles(daemon, 3)
    assert all(not r["torque_on"] and r["loss_before"] is None for r in idle)
    # the target stays stored: loading a model says how to start toward it, and does not start by itself
    assert "a target is stored" not in loaded
    again = daemon.dnctl("load-model", str(model_path), check=True).stdout
    assert "a target is stored: `dnctl control` starts control toward it (torque on)" in again
    assert daemon.status()["mode"] == "IDLE"


def test_load_model_chooses_the_planner_s_initialiser_for_that_model(daemon, model_path, tmp_path):
    daemon.dnctl("stop")
    assert "planner random" in daemon.dnctl("load-model", str(model_path), "--method", "random", check=True).stdout
    assert daemon.status()["model"]["method"] == "random"
    daemon.dnctl("set-target", str(target(daemon, tmp_path, 0.45)), check=True)
    records = [r for r in cycles(daemon, 10) if r["mode"] == "CONTROL"]
    assert records and {r["initialiser"] for r in records} == {"random"}
    daemon.dnctl("stop", check=True)
    assert "planner mixed" in daemon.dnctl("load-model", str(model_path), check=True).stdout  # the config's again
    assert daemon.status()["model"]["method"] == "mixed"


def test_a_model_of_motors_turning_the_other_way_is_refused_and_the_loaded_one_stays(daemon, model_path, tmp_path):
    from model.export import export_untrained
    daemon.dnctl("stop")
    forward_model = export_untrained(tmp_path / "rod_T5_forward.pt", reverse=(False,))
    daemon.dnctl("load-model", str(forward_model), check=True)
    assert daemon.status()["model"]["reverse"] == [False]  # what start_control checks the motors against
    reversed_model = export_untrained(tmp_path / "rod_T5_reversed.pt", reverse=(True,))
    refused = daemon.dnctl("load-model", str(reversed_model))
    assert refused.returncode != 0
    assert "joint directions (motors.reverse, Drive Mode bit 0) reverse = [true], the hardware has [false]" in \
        refused.stderr
    assert daemon.status()["model"]["path"] == str(forward_model)


def test_a_model_of_motors_zeroed_elsewhere_is_loaded_with_a_warning_that_status_keeps(daemon, tmp_path):
    from model.export import export_untrained
    daemon.dnctl("stop")
    zeroed = export_untrained(tmp_path / "rod_T5_zeroed.pt", zero_offset_rad=(-1.5708,))  # the sim's zero is 0
    loaded = daemon.dnctl("load-model", str(zeroed), check=True)
    assert ("warning: the motors' zeros (Homing Offset) are at [+0.000] rad, the loaded model was made with them "
            "at [-1.571] rad") in loaded.stderr
    assert daemon.status()["model"]["zero_offset_rad"] == [-1.5708]
    said = lambda: any("Homing Offset" in w for w in daemon.status()["warnings"])  # noqa: E731
    assert wait_until(said, 10.0)  # status's warnings are those of the daemon's last check, once a second
    unsaid = export_untrained(tmp_path / "rod_T5_unsaid.pt")
    assert "Homing Offset" not in daemon.dnctl("load-model", str(unsaid), check=True).stderr
    assert wait_until(lambda: not said(), 10.0)


def test_a_model_made_with_other_perception_settings_is_loaded_with_a_warning_naming_them(model_path):
    process = DaemonProcess(clock="lockstep", sections={"perception": {"threshold": 90}}).start()
    try:
        process.dnctl("load-model", str(model_path), check=True)
        assert wait_until(lambda: "other perception settings" in process.log(), 10.0)
        assert "other perception settings than the daemon's: threshold 105 (daemon: 90)" in process.log()
    finally:
        process.cleanup()


def test_control_report_sets_the_target_follows_the_run_and_writes_it(daemon, model_path, tmp_path):
    daemon.dnctl("load-model", str(model_path), check=True)
    out = tmp_path / "report"
    result = daemon.dnctl("control-report", "--target", str(target(daemon, tmp_path, 0.45)), "--seconds", "2",
                          "--out", str(out), check=True)
    assert result.stdout.strip() == str(out / "control.png") and (out / "control.png").stat().st_size > 10_000
    summary = json.loads((out / "summary.json").read_text())
    # 2 s at 30 Hz: 60 cycles, counted by index (a lost message would not lengthen the run)
    assert summary["ended"] is None and summary["cycles"] + summary["lost"] == 60 and summary["cycles"] >= 55
    assert summary["horizon"] == 5 and summary["scene"] == "rod" and summary["model_path"] == str(model_path)
    cycles = [json.loads(line) for line in (out / "cycles.jsonl").read_text().splitlines()]
    assert len(cycles) == summary["cycles"] and all(c["mode"] == "CONTROL" for c in cycles)
    images = np.load(out / "images.npz")
    assert len(images["time"]) == summary["images"] >= 15 and images["current"].shape[1:] == (64, 64)
    assert "chamfer" in result.stderr and "cycles in" in result.stderr

    # the run goes on: followed from now, without a target of its own
    again = daemon.dnctl("control-report", "--seconds", "1", "--out", str(tmp_path / "again"), check=True)
    assert json.loads((tmp_path / "again" / "summary.json").read_text())["cycles"] >= 25, again.stderr
    daemon.dnctl("stop", check=True)


def test_control_report_ends_early_when_control_stops_and_keeps_what_came(daemon, model_path, tmp_path):
    daemon.dnctl("load-model", str(model_path), check=True)
    out = tmp_path / "report"
    process = subprocess.Popen(DNCTL + ["control-report", "--target", str(target(daemon, tmp_path, 0.45)),
                                        "--seconds", "600", "--out", str(out)], cwd=ROOT, env=daemon.env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_until(lambda: daemon.status()["mode"] == "CONTROL", 30)
        assert wait_until(lambda: daemon.status()["cycle"] > 0, 5)
        time.sleep(1.0)
        daemon.dnctl("stop", check=True)
        stdout, stderr = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 1, stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ended"].startswith("the daemon left CONTROL for IDLE") and summary["cycles"] > 0
    assert "ended early: the daemon left CONTROL for IDLE" in stderr and (out / "control.png").exists()


def test_control_report_says_what_is_missing(daemon, model_path, tmp_path):
    daemon.dnctl("stop")
    result = daemon.dnctl("control-report", "--out", str(tmp_path / "r"))
    assert result.returncode == 2 and "not controlling: pass --target T.png" in result.stderr, result.stderr
    assert "loop time" not in result.stderr  # refused before a progress bar is drawn
    assert not (tmp_path / "r").exists()
    daemon.dnctl("set-target", str(target(daemon, tmp_path, 0.45)), check=True)
    daemon.dnctl("stop", check=True)  # a target stored, in IDLE: the simpler way to start is named
    stored = daemon.dnctl("control-report", "--out", str(tmp_path / "r"))
    assert "`dnctl control` toward the stored target" in stored.stderr, stored.stderr


def test_control_report_without_a_model_says_so(tmp_path):
    process = DaemonProcess(clock="lockstep").start()
    try:
        result = process.dnctl("control-report", "--out", str(tmp_path / "r"))
        assert result.returncode == 2 and "no model is loaded: `dnctl load-model" in result.stderr, result.stderr
    finally:
        process.cleanup()


def test_experiment_runs_episodes_from_rest_per_method_against_no_optimization(daemon, model_path, tmp_path):
    daemon.dnctl("stop")
    out = tmp_path / "exp"
    result = daemon.dnctl("experiment", "--target", str(target(daemon, tmp_path, 0.45)), "--models", str(model_path),
                          "--methods", "constant,random", "--episodes", "2", "--seconds", "1", "--settle-s", "0.2",
                          "--out", str(out), check=True)
    assert result.stdout.strip() == str(out / "rate.png") and (out / "rate.png").stat().st_size > 10_000
    report = json.loads((out / "rate.json").read_text())
    assert len(report["baseline"]) == 2 and report["baseline_frames"] == 60  # 2 recordings of 1 s at 30 Hz
    settings = {(s["model"], s["method"]): s for s in report["settings"]}
    assert set(settings) == {("rod_T5", "constant"), ("rod_T5", "random")}
    assert all(s["episodes"] == 2 and s["frames"] >= 58 and s["horizon"] == 5 for s in settings.values())
    runs = sorted(p.name for p in (out / "runs").iterdir())
    assert runs == ["rod_T5-constant-0", "rod_T5-constant-1", "rod_T5-random-0", "rod_T5-random-1"]
    initialisers = {json.loads(line)["initialiser"]
                    for line in (out / "runs" / "rod_T5-random-0" / "cycles.jsonl").read_text().splitlines()}
    assert initialisers == {"random"}
    assert "| rod_T5 | 5 | random |" in (out / "table.md").read_text()
    assert daemon.status()["mode"] == "IDLE"

    def cycles_of(name):
        return [json.loads(line) for line in (out / "runs" / name / "cycles.jsonl").read_text().splitlines()]
    first, second = cycles_of("rod_T5-random-0"), cycles_of("rod_T5-random-1")
    assert len(first) == len(second) == 30  # 1 s at 30 Hz, as many cycles as a No Optimization recording has frames
    assert max(abs(v) for v in first[0]["velocity"] + second[0]["velocity"]) < 0.1  # each from rest
    assert [c["torque"] for c in first] != [c["torque"] for c in second]  # independent draws, not one run twice
    summary = json.loads((out / "runs" / "rod_T5-random-1" / "summary.json").read_text())
    assert summary["method"] == "random" and summary["horizon"] == 5


def test_experiment_refuses_unknown_methods_and_a_daemon_not_idle(daemon, model_path, tmp_path):
    png = str(target(daemon, tmp_path, 0.45))
    result = daemon.dnctl("experiment", "--target", png, "--models", str(model_path), "--methods", "greedy",
                          "--out", str(tmp_path / "e"))
    assert result.returncode == 2 and "--methods: greedy is not one of random" in result.stderr
    daemon.dnctl("load-model", str(model_path), check=True)
    daemon.dnctl("set-target", png, check=True)
    result = daemon.dnctl("experiment", "--target", png, "--models", str(model_path), "--out", str(tmp_path / "e"))
    assert result.returncode == 2 and "the daemon is in CONTROL: the experiment starts from IDLE" in result.stderr
    daemon.dnctl("stop", check=True)
    assert not (tmp_path / "e").exists()
    from model.export import export_untrained
    two_motors = export_untrained(tmp_path / "m2.pt", num_actuators=2)
    result = daemon.dnctl("experiment", "--target", png, "--models", str(two_motors), "--out", str(tmp_path / "e"))
    assert result.returncode != 0 and "model_mismatch" in result.stderr
    assert "the experiment stopped before it finished an episode" in result.stderr and not (tmp_path / "e").exists()
    assert daemon.status()["mode"] == "IDLE"
    (tmp_path / "used" / "runs" / "rod_T5-constant-0").mkdir(parents=True)  # an earlier experiment's
    result = daemon.dnctl("experiment", "--target", png, "--models", str(model_path), "--out", str(tmp_path / "used"))
    assert result.returncode == 2 and "already holds an experiment's episodes: give another --out" in result.stderr
