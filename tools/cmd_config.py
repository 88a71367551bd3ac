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
    config = load_config_from(args)
    table = to_table(config)
    notes = {}
    if table["daemon"]["runtime_dir"] == default_runtime_dir():
        # resolved from $XDG_RUNTIME_DIR or the uid: copied into the service's file it would name this user's dir
        notes[("daemon", "runtime_dir")] = "the default for the user who ran this: leave it out of your own file"
    print(render_toml(table, notes), end="")
    return _check_assembly(config)


def _check_assembly(config) -> int:
    """What the daemon checks at start before it opens a device, short of reading key files: its endpoints
    and whether they need CURVE (daemon.endpoints), then daemon.assembly.build_loop (the clock, each backend's
    settings taken together, the position limits per actuator). 0, or 2 with the error on stderr."""
    import sys

    from daemon.assembly import build_loop
    from daemon.endpoints import check_curve_settings, resolve
    from drivers.errors import DnctlError
    try:
        check_curve_settings(config.daemon, resolve(config.daemon))
        build_loop(config)
    except DnctlError as error:
        print(f"dnctl: error: {error} (the daemon would not start with this config)", file=sys.stderr)
        return 2
    return 0


def register(subparsers, common) -> None:
    config = subparsers.add_parser("config", help="configuration").add_subparsers(dest="config_command",
                                                                                  metavar="ACTION")
    config.required = True
    config.add_parser("show", parents=[common], help="print the effective config as TOML and check it as the daemon "
                      "does at start, before it opens a device").set_defaults(run=show)
