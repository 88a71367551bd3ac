"""The ``dnctl`` entry point: config options on either side of the command, file errors as messages."""
from __future__ import annotations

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


def test_a_missing_or_unreadable_file_is_an_error_message_not_a_traceback(tmp_path, capsys):
    # set-target reads the PNG before it talks to any daemon
    assert main(["set-target", str(tmp_path / "missing.png")]) == 2
    error = capsys.readouterr().err
    assert "dnctl: error: No such file or directory" in error and "missing.png" in error
    assert "Traceback" not in error
    assert main(["set-target", str(tmp_path)]) == 2
    assert "Is a directory" in capsys.readouterr().err


def test_a_daemon_that_cannot_start_says_why_without_a_traceback(tmp_path):
    import subprocess
    import sys
    from pathlib import Path
    # The dynamixel backend without motors.model fails in build_loop, before the loop exists.
    result = subprocess.run([sys.executable, "-m", "tools.cli", "--set", "motors.type=dynamixel", "--set",
                             f"daemon.runtime_dir={tmp_path}", "daemon"], cwd=Path(__file__).resolve().parents[1],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert "dnctl: error: motors.model: required for the dynamixel backend" in result.stderr
    assert "Traceback" not in result.stderr
