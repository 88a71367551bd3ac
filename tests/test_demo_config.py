"""The demo's config file: every value written as TOML reads back the same."""
from __future__ import annotations

import tomllib

from tools.cmd_config import _toml_value


def test_config_values_are_written_as_toml():
    text = "\n".join(f"k{i} = {_toml_value(v)}" for i, v in enumerate([True, 3, 0.25, 'a "b" \\c', [1, 2], []]))
    assert list(tomllib.loads(text).values()) == [True, 3, 0.25, 'a "b" \\c', [1, 2], []]


def test_the_demo_config_file_loads_back_as_the_same_config(tmp_path):
    from daemon.config import load_config
    from tools.cmd_demo import write_config
    config = load_config(None, ["sim.clock=lockstep", "perception.roi=[80, 0, 480, 480]", "motors.ids=[1]"])
    write_config(config, tmp_path / "demo.toml")
    assert load_config(tmp_path / "demo.toml") == config
