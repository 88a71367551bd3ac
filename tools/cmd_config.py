"""``dnctl config show``: the effective configuration (file + overrides + defaults) as TOML."""
from __future__ import annotations


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def render_toml(table: dict, notes: dict | None = None) -> str:
    """TOML text of ``table``; ``notes`` maps (section, key) to a comment written after that line."""
    notes = notes or {}
    lines = []
    for section, values in table.items():
        lines.append(f"[{section}]")
        for key, value in values.items():
            note = notes.get((section, key))
            lines.append(f"{key} = {_toml_value(value)}" + (f"  # {note}" if note else ""))
        lines.append("")
    return "\n".join(lines)


def show(args) -> int:
    from daemon.config import default_runtime_dir, to_table
    from tools.cli import load_config_from
    table = to_table(load_config_from(args))
    notes = {}
    if table["daemon"]["runtime_dir"] == default_runtime_dir():
        # resolved from $XDG_RUNTIME_DIR or the uid: copied into the service's file it would name this user's dir
        notes[("daemon", "runtime_dir")] = "the default for the user who ran this: leave it out of your own file"
    print(render_toml(table, notes), end="")
    return 0


def register(subparsers, common) -> None:
    config = subparsers.add_parser("config", help="configuration").add_subparsers(dest="config_command",
                                                                                  metavar="ACTION")
    config.required = True
    config.add_parser("show", parents=[common], help="print the effective config as TOML").set_defaults(run=show)
