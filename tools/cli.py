"""``dnctl``: one entry point, subcommands grouped by module.

Each module in COMMAND_MODULES has ``register(subparsers, common)`` that adds its subcommands with
``parser.set_defaults(run=function)``; ``function(args) -> int`` is the exit status. The list is explicit
(no registration by import side effect) and modules are imported only to build the parser, so they keep
their heavy imports (torch, cv2) inside the functions.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from daemon.hygiene import quiet_torch_warnings
from drivers.errors import DnctlError, shortened

COMMAND_MODULES = (
    "tools.cmd_config",      # config show
    "tools.cmd_sim",         # sim preview, sim target
    "tools.cmd_daemon",      # daemon, status, set-target, capture-target, record, stop, watch, ...
    "tools.cmd_control_report",  # control-report
    "tools.cmd_rate_report",     # rate-report
    "tools.cmd_experiment",      # experiment
    "tools.cmd_perception",  # perception debug
    "tools.cmd_dataset",     # dataset info, dataset preview
    "tools.cmd_model",       # train, model info
    "tools.cmd_eval",        # eval
    "tools.cmd_demo",        # demo
    "tools.cmd_hardware",    # motors scan/read/hold/reboot/torque-off, camera list/snapshot
    "tools.cmd_check",       # check (the set-up, before the daemon starts)
)


def _add_config_options(parser: argparse.ArgumentParser, prefix: str = "") -> None:
    parser.add_argument("--config", metavar="FILE", dest=prefix + "config",
                        help="TOML config (default: $DNCTL_CONFIG, else the embedded default: the simulated rod)")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest=prefix + "overrides",
                        help="override one config value, e.g. --set sim.scene=string (repeatable; a command "
                        "that asks the running daemon takes only daemon.* keys that say how to reach it)")


def common_options() -> argparse.ArgumentParser:
    """Options every subcommand accepts: where the config comes from and overrides of it."""
    common = argparse.ArgumentParser(add_help=False)
    _add_config_options(common)
    return common


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dnctl", description="Dynamics-Net controller for flexible objects")
    # Also before the command (`dnctl --set sim.scene=string daemon`). Own names: a subparser's defaults
    # would overwrite the same names; parse_args merges them.
    _add_config_options(parser, prefix="global_")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    common = common_options()
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers, common)
    _describe_by_help(parser)
    return parser


def _describe_by_help(parser: argparse.ArgumentParser) -> None:
    """Every (sub)command's `--help` opens with its one-line help from the list above it, unless it has a
    description of its own: argparse shows ``help`` only in the parent's list."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for listed in action._choices_actions:
                command = action.choices[listed.dest]
                if command.description is None:
                    command.description = listed.help
                _describe_by_help(command)


def load_config_from(args):
    """The config named by ``--config``/``--set`` (shared by every command that needs one)."""
    from daemon.config import load_config
    return load_config(args.config, args.overrides)


# What a command that asks the running daemon reads of the config: how to reach it. Everything else (torque
# limits, the recording's excitation, the planner, the scene) is the daemon's, from the config it started with.
CLIENT_KEYS = frozenset({"daemon.command_endpoint", "daemon.telemetry_endpoint", "daemon.runtime_dir",
                         "daemon.curve_client_secret_key", "daemon.curve_server_public_key",
                         "daemon.command_timeout_s", "daemon.max_message_bytes"})


def load_client_config(args):
    """load_config_from for a command that asks the running daemon; a ``--set`` of another key is refused
    (ConfigError): it would be silently ignored, and an operator who lowered ``record.tau_max`` for a first
    test would get the daemon's full torque."""
    from daemon.config import parse_override
    from drivers.errors import ConfigError, UnknownKeyError
    try:
        config, problem = load_config_from(args), None
    except ConfigError as error:
        config, problem = None, error
    for text in args.overrides:
        key = ".".join(parse_override(text)[0])
        if key not in CLIENT_KEYS:
            if isinstance(problem, UnknownKeyError) and (
                    key == problem.key or key.startswith(problem.key + ".")):
                raise problem  # a typo is no setting: said as such, not sent to the daemon's config file
            raise ConfigError(key, f"`--set {shortened(text, 80)}` would not reach the daemon: `dnctl {args.command}` "
                                   "asks the running daemon, which keeps the config it was started with; here "
                                   "only the settings that say how to reach it apply ("
                                   + ", ".join(sorted(CLIENT_KEYS)) + "). Change it in the daemon's config file "
                                   "and restart the daemon (systemd: /etc/dnctl/dnctl.toml, then `sudo systemctl "
                                   "restart dnctl`), or start one with `dnctl daemon --set ...`")
    if problem is not None:
        raise problem
    return config


def parse_args(argv=None) -> argparse.Namespace:
    """The parsed command line, the config options given before and after the command merged: a ``--config``
    after the command wins; ``--set`` overrides apply in the order written, the ones before the command first."""
    args = build_parser().parse_args(argv)
    args.config = getattr(args, "config", None) or args.global_config
    args.overrides = list(args.global_overrides) + list(getattr(args, "overrides", []))
    del args.global_config, args.global_overrides
    return args


def main(argv=None) -> int:
    # TorchScript is deprecated in torch 2.13 and says so; that must never reach (or break) a user's run.
    quiet_torch_warnings()
    args = parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except DnctlError as error:
        print(f"dnctl: error: {error}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `dnctl status | head -2`: the reader has what it wanted
        # Python flushes stdout again at exit, into the closed pipe; point it at /dev/null first.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, as a program killed by the signal would report
    except OSError as error:  # a file the user named: missing, a directory, not writable, ...
        where = f": {error.filename}" if error.filename else ""
        print(f"dnctl: error: {error.strerror or error}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dnctl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
