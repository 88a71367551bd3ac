"""``dnctl config show``: the effective configuration (file + overrides + defaults) as TOML."""
from __future__ import annotations


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def render_toml(table: dict) -> str:
    lines = []
    for section, values in table.items():
        lines.append(f"[{section}]")
        lines.extend(f"{key} = {_toml_value(value)}" for key, value in values.items())
        lines.append("")
    return "\n".join(lines)


def show(args) -> int:
    from daemon.config import to_table
    from tools.cli import load_config_from
    print(render_toml(to_table(load_config_from(args))), end="")
    return 0


def register(subparsers, common) -> None:
    config = subparsers.add_parser("config", help="configuration").add_subparsers(dest="config_command",
                                                                                  metavar="ACTION")
    config.required = True
    config.add_parser("show", parents=[common], help="print the effective config as TOML").set_defaults(run=show)
