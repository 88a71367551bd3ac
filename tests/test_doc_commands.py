"""Every `dnctl` command line in the README's and docs' code blocks is one the CLI accepts.

A renamed option or command would otherwise leave the docs telling a lab to type something that fails. Only
parsing is checked (argparse: commands, options, their types and choices), nothing is run.
"""
import os
import re
import shlex
from pathlib import Path

import pytest

from tools.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
# What may stand before the program on a documented line: a prompt, another user, environment variables.
PREFIX = re.compile(r"^(\$ )?(sudo -u \S+ )?(env )?([A-Z_]+=\S+ )*")


def code_blocks(text: str):
    """Each fenced block's (line number, line), with backslash continuations joined."""
    block = None
    for number, line in enumerate(text.splitlines(), 1):
        if line.startswith("```"):
            if block is not None:
                yield block
            block = [] if block is None else None
        elif block is not None:
            if block and block[-1][1].endswith("\\"):
                block[-1] = (block[-1][0], block[-1][1][:-1] + " " + line.strip())
            else:
                block.append((number, line.strip()))


def documented_commands():
    """(where, argv after the program) for every dnctl invocation in a code block."""
    found = []
    for path in DOCS:
        for block in code_blocks(path.read_text()):
            # In a block that shows a session, only the prompted lines are typed; the rest is output.
            prompted = any(line.startswith("$ ") for _, line in block)
            for number, line in block:
                if prompted and not line.startswith("$ "):
                    continue
                command = PREFIX.sub("", line)
                if not command.startswith(("dnctl ", "/")) or "..." in command:
                    continue  # not a dnctl line, or an elided one ("dnctl --set sim.scene=cloth ...")
                tokens = shlex.split(command, comments=True)
                if not tokens or os.path.basename(tokens[0]) != "dnctl":
                    continue
                found.append((f"{path.relative_to(ROOT)}:{number}", tokens[1:]))
    return found


COMMANDS = documented_commands()


def test_the_docs_show_the_commands_a_lab_types():
    assert len(COMMANDS) >= 40
    assert {argv[0] for _, argv in COMMANDS if argv and not argv[0].startswith("-")} >= {
        "check", "record", "train", "load-model", "set-target", "watch", "stop", "experiment", "motors"}


@pytest.mark.parametrize("where, argv", COMMANDS, ids=[where for where, _ in COMMANDS])
def test_a_documented_command_parses(where, argv, capsys):
    try:
        build_parser().parse_args(argv)
    except SystemExit as stop:  # --help exits 0; a usage error exits 2 with the reason on stderr
        assert stop.code == 0, f"{where}: dnctl {shlex.join(argv)}\n{capsys.readouterr().err}"
