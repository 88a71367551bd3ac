"""docs/configuration.md against the config dataclasses: every key documented once, with its real default.

The reference is what a lab writes its TOML file from, so a field added without a row, a row left behind
by a removed field, or a default changed in code but not in the table would mislead it silently.
"""
import dataclasses
import enum
import re
import tomllib
from pathlib import Path

import pytest

from daemon.config import Config

DOC = Path(__file__).resolve().parents[1] / "docs" / "configuration.md"
# Defaults the table states in words because they depend on the machine or the user.
DESCRIBED_DEFAULTS = {("daemon", "runtime_dir")}


def documented_rows() -> dict[str, dict[str, str]]:
    """{section: {key: default cell}} from the tables under the ``## [section]`` headings."""
    parts = re.split(r"^## \[(\w+)\]", DOC.read_text(), flags=re.M)
    rows: dict[str, dict[str, str]] = {}
    for section, body in zip(parts[1::2], parts[2::2]):
        table = rows.setdefault(section, {})
        for line in body.splitlines():
            cells = [cell.strip() for cell in line.split("|")[1:-1]]
            if len(cells) < 4 or cells[0] in ("key", "---"):
                continue
            keys = [key.strip() for key in cells[0].split(",")]
            # one default per key, split at commas outside brackets ("640, 480"; "`[1]`")
            defaults = re.split(r",\s*(?![^\[]*\])", cells[2])
            for number, key in enumerate(keys):
                if key in table:
                    raise AssertionError(f"[{section}] {key} has two rows")
                table[key] = defaults[number].strip() if len(defaults) == len(keys) else cells[2]
    return rows


def config_sections() -> dict[str, object]:
    config = Config()
    return {field.name: getattr(config, field.name) for field in dataclasses.fields(config)}


def test_every_section_and_key_is_documented_and_nothing_else():
    rows = documented_rows()
    sections = config_sections()
    assert set(rows) == set(sections)
    for name, section in sections.items():
        keys = {field.name for field in dataclasses.fields(section)}
        assert set(rows[name]) == keys, f"[{name}]: undocumented {keys - set(rows[name])}, " \
                                        f"documented but absent {set(rows[name]) - keys}"


@pytest.mark.parametrize("section, key", sorted(
    (section, key) for section, keys in documented_rows().items() for key in keys
    if (section, key) not in DESCRIBED_DEFAULTS))
def test_documented_default_is_the_real_one(section, key):
    cell = documented_rows()[section][key]
    documented = tomllib.loads(f"value = {cell.strip('`')}")["value"]
    actual = getattr(config_sections()[section], key)
    if isinstance(actual, tuple):
        actual = [list(item) if isinstance(item, tuple) else item for item in actual]
    if isinstance(actual, enum.Enum):
        actual = actual.value
    assert documented == actual, f"[{section}] {key}: the table says {cell}, the code {actual!r}"
