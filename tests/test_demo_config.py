"""The demo's config file: every value written as TOML reads back the same."""
from __future__ import annotations

import tomllib

from tools.cmd_demo import _toml_value


def test_config_values_are_written_as_toml():
    text = "\n".join(f"k{i} = {_toml_value(v)}" for i, v in enumerate([True, 3, 0.25, 'a "b" \\c', [1, 2], []]))
    assert list(tomllib.loads(text).values()) == [True, 3, 0.25, 'a "b" \\c', [1, 2], []]
