"""Every dnctl (sub)command's --help says what the command does, not only its usage."""
import argparse

from tools.cli import build_parser


def commands(parser, path=()):
    """(argv path, parser, the help listed for it in its parent) for every subcommand, nested ones too."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for listed in action._choices_actions:
                command = action.choices[listed.dest]
                yield path + (listed.dest,), command, listed.help
                yield from commands(command, path + (listed.dest,))


def test_every_command_help_opens_with_what_it_does():
    found = list(commands(build_parser()))
    assert len(found) > 30 and all(listed for _, _, listed in found)  # every command is listed with a help
    for path, command, listed in found:
        usage, _, rest = command.format_help().partition("\n\n")
        assert usage.startswith("usage: dnctl " + " ".join(path)), path
        first = " ".join(rest.split("\n\n")[0].split())  # argparse re-wraps the text
        assert first == " ".join((command.description or listed).split()), path
