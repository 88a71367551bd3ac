"""The ``dnctl`` entry point: config options on either side of the command, file errors as messages."""
from __future__ import annotations

import os
import subprocess

import pytest

from test_daemon_support import DNCTL, ROOT
from tools.cli import main, parse_args


def test_config_options_apply_before_and_after_the_command():
    args = parse_args(["--set", "sim.scene=string", "--config", "a.toml", "config", "show",
                       "--set", "sim.scene=cloth"])
    assert args.config == "a.toml"
    assert args.overrides == ["sim.scene=string", "sim.scene=cloth"]  # the later one wins when applied
    args = parse_args(["--config", "a.toml", "config", "show", "--config", "b.toml"])
    assert args.config == "b.toml"


def test_an_override_before_the_command_reaches_the_config(capsys):
    assert main(["--set", "sim.scene=string", "config", "show"]) == 0
    assert 'scene = "string"' in capsys.readouterr().out


def test_config_show_is_a_loadable_file_that_flags_the_per_user_runtime_dir(tmp_path, capsys):
    assert main(["config", "show"]) == 0
    text = capsys.readouterr().out
    line = next(line for line in text.splitlines() if line.startswith("runtime_dir ="))
    assert "leave it out of your own file" in line
    copy = tmp_path / "dnctl.toml"
    copy.write_text(text)
    assert main(["--config", str(copy), "config", "show"]) == 0
    assert capsys.readouterr().out == text


def test_a_missing_or_unreadable_file_is_an_error_message_not_a_traceback(tmp_path, capsys):
    # set-target reads the PNG before it talks to any daemon
    assert main(["set-target", str(tmp_path / "missing.png")]) == 2
    error = capsys.readouterr().err
    assert "dnctl: error: No such file or directory" in error and "missing.png" in error
    assert "Traceback" not in error
    assert main(["set-target", str(tmp_path)]) == 2
    assert "Is a directory" in capsys.readouterr().err


def test_a_daemon_that_cannot_start_says_why_without_a_traceback(tmp_path):
    # The dynamixel backend without motors.model fails in build_loop, before the loop exists.
    result = subprocess.run(DNCTL + ["--set", "motors.type=dynamixel", "--set", f"daemon.runtime_dir={tmp_path}",
                                     "daemon"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert "dnctl: error: motors.model: required for the dynamixel backend" in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize("argv,message", [
    (["sim", "preview", "--scene", "rod", "--out", "x.png", "--seconds", "-1"], "--seconds: expected a number > 0"),
    (["sim", "preview", "--scene", "rod", "--out", "x.png", "--seconds", "nan"], "--seconds: expected a number > 0"),
    (["sim", "preview", "--scene", "rod", "--out", "x.png", "--frames", "0"], "--frames: expected an integer >= 1"),
    (["eval", "--episodes", "0"], "--episodes: expected an integer >= 1"),
    (["eval", "--seconds", "inf"], "--seconds: expected a number > 0"),
    (["record", "--minutes", "-6"], "--minutes: expected a number > 0"),
    (["demo", "--record-minutes", "0"], "--record-minutes: expected a number > 0"),
    (["train", "data", "--out", "m.pt", "--horizon", "0"], "--horizon/-T: expected an integer in 1..120"),
    (["train", "data", "--out", "m.pt", "--epochs", "0"], "--epochs: expected an integer >= 1"),
    (["train", "data", "--out", "m.pt", "--validation-fraction", "1"],
     "--validation-fraction: expected a number in (0, 1)"),
    (["motors", "read", "--rate", "0"], "--rate: expected a number > 0"),
    (["motors", "read", "--count", "-1"], "--count: expected an integer >= 0"),
    (["camera", "snapshot", "--out", "x.png", "--warmup", "-1"], "--warmup: expected a number >= 0"),
    # the pictures: refused before anything runs, as every command that writes one does
    (["sim", "preview", "--scene", "rod", "--out", "x.jpg"], "--out: expected a file name ending in .png"),
    (["sim", "target", "--scene", "rod", "--out", "t.png", "--frame", "f.tif"],
     "--frame: expected a file name ending in .png"),
    (["camera", "snapshot", "--out", "x.jpg"], "--out: expected a file name ending in .png"),
])
def test_a_meaningless_number_is_a_usage_error_naming_the_option(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        parse_args(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "one"])
def test_a_pose_value_must_be_a_finite_number(value, tmp_path, capsys):
    assert main(["sim", "target", "--scene", "rod", "--pose", f"angle={value}", "--out", str(tmp_path / "t.png")]) == 2
    assert "--pose" in capsys.readouterr().err and not (tmp_path / "t.png").exists()


def test_output_into_a_closed_pipe_ends_quietly():
    read_end, write_end = os.pipe()
    os.close(read_end)  # `dnctl config show | head -0`: the reader is gone before anything is written
    try:
        result = subprocess.run(DNCTL + ["config", "show"], stdout=write_end, stderr=subprocess.PIPE, text=True,
                                cwd=ROOT, timeout=60)
    finally:
        os.close(write_end)
    assert result.returncode == 141
    assert result.stderr == ""  # no "dnctl: error: Broken pipe", no traceback at exit


def test_comma_separated_lists_drop_blanks():
    from tools.argtypes import comma_names
    assert comma_names(" rod, string,,cloth , ") == ("rod", "string", "cloth") and comma_names("") == ()


@pytest.mark.parametrize("command", [["record", "--minutes", "1"], ["status"], ["stop"], ["watch", "--seconds", "1"],
                                     ["control-report", "--seconds", "1", "--out", "o"]])
def test_a_client_command_refuses_a_set_the_daemon_would_not_see(command, capsys, tmp_path):
    # Before, `dnctl record --set record.tau_max=0.05` recorded with the daemon's own limit, without a word.
    code = main(command + ["--set", "record.tau_max=0.05", "--set", f"daemon.runtime_dir={tmp_path}"])
    err = capsys.readouterr().err
    assert code == 2 and "record.tau_max: `--set record.tau_max=0.05` would not reach the daemon" in err
    assert f"`dnctl {command[0]}` asks the running daemon" in err and "restart the daemon" in err


def test_a_client_command_says_a_mistyped_set_is_an_unknown_key(capsys, tmp_path):
    # Before, `dnctl status --set sim.scnee=string` was told to put the typo into the daemon's config file.
    assert main(["status", "--set", "sim.scnee=string", "--set", f"daemon.runtime_dir={tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert "sim.scnee: unknown key" in err and "would not reach the daemon" not in err
    # a known key the daemon would not see is refused as that, not by a check it fails beside other defaults
    assert main(["status", "--set", "camera.width=320", "--set", f"daemon.runtime_dir={tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert "camera.width: `--set camera.width=320` would not reach the daemon" in err and "roi" not in err


def test_a_client_command_takes_the_settings_that_say_how_to_reach_the_daemon(capsys, tmp_path):
    assert main(["status", "--set", f"daemon.runtime_dir={tmp_path}", "--set", "daemon.command_timeout_s=1"]) == 2
    assert "no dnctl daemon answers" in capsys.readouterr().err  # it got as far as asking


@pytest.mark.parametrize("settings, message", [
    (["motors.type=dynamixel"], "motors.model: required for the dynamixel backend"),
    (["sim.clock=lockstep", "camera.type=realsense"], "sim.clock: lockstep time needs simulated devices"),
    (["daemon.command_endpoint=foo"], "daemon.command_endpoint: 'foo' is not a ZeroMQ endpoint"),
    (["daemon.command_endpoint=tcp://127.0.0.1:5555"], "that needs CURVE keys"),
    # one per id, but the simulated rod has one actuator whatever ids says
    (["motors.ids=[1, 2]", "motors.position_max_rad=[1.0, 2.0]"], "motors.position_max_rad"),
])
def test_config_show_prints_the_config_and_names_what_the_daemon_would_refuse_at_start(settings, message, capsys):
    # Each value alone was fine, so `config show` said nothing; the daemon then failed at start.
    assert main([part for s in settings for part in ("--set", s)] + ["config", "show"]) == 2
    out, err = capsys.readouterr()
    assert "[motors]" in out and message in err and "the daemon would not start with this config" in err


def test_status_shows_the_figures_of_a_backend_it_does_not_know_field_by_field():
    # the driver contract lets a backend report its own diagnostics dataclass: no KeyError in `dnctl status`
    from tools.cmd_daemon import _diagnostics_lines
    lines = _diagnostics_lines({"motors": {"packets": 12, "bus_errors": 0}, "camera": {"fps": 29.9, "note": "x" * 200}})
    assert lines[0] == "motors    packets 12, bus_errors 0"
    assert lines[1].startswith("camera    fps 29.9, note xxx") and "(200 characters)" in lines[1]
    assert _diagnostics_lines({"motors": None, "camera": None}) == []
