"""The ``torchrl-duq`` console script.

Each sub-command lives beside the code it drives and exposes two functions,
``add_arguments(parser)`` and ``run(args)``; this module only dispatches, and
imports a sub-command's module only when that sub-command is called.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

# name -> (module, one-line help)
COMMANDS = {
    "fit": ("torchrl_duq.transform_cli", "fit DUQ on a dataset and print its cluster statistics"),
    "dataset": ("torchrl_duq.data.cli", "make, inspect and plot offline datasets"),
    "train": ("torchrl_duq.train.cli", "train an offline algorithm with or without DUQ"),
    "sweep": ("torchrl_duq.sweep", "run a grid of training runs, locally or on Ray"),
    "report": ("torchrl_duq.report", "Table 1 and learning curves from run files"),
    "demo": ("torchrl_duq.demo", "the README's main job: small dataset, DUQ, short train, score"),
}


class HelpFormatter(argparse.HelpFormatter):
    """Help that ends with each option's default, unless the help names it or there is none to show."""

    def _get_help_string(self, action: argparse.Action) -> str:
        help_ = action.help or ""
        default = action.default
        shown = default is not None and default is not argparse.SUPPRESS and default not in ([], {})
        if isinstance(action, argparse._StoreTrueAction):
            shown = False  # a plain flag is off unless given
        if not action.option_strings or "default" in help_ or not shown:
            return help_
        if isinstance(default, (list, tuple)):
            default = " ".join(str(v) for v in default)
        return f"{help_} (default: {str(default).replace('%', '%%')})"


# What a user's bad input raises (a missing file, a bad value, a wrong type or key): the console
# script prints the message, not a traceback (TORCHRL_DUQ_TRACEBACK=1 shows it).
USER_ERRORS = (ValueError, TypeError, KeyError, FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchrl-duq", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module)
        # The sub-command's own arguments are added lazily in main().
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    if argv and argv[0] in COMMANDS:
        module = importlib.import_module(COMMANDS[argv[0]][0])
        sub = argparse.ArgumentParser(
            prog=f"torchrl-duq {argv[0]}", description=COMMANDS[argv[0]][1], formatter_class=HelpFormatter
        )
        module.add_arguments(sub)
        args = sub.parse_args(argv[1:])
        return int(module.run(args) or 0)
    parser.parse_args(argv)
    return 0


def console(argv: list[str] | None = None) -> int:
    """The console script: :func:`main`, with a user's bad input reported in one line (exit code 2)."""
    try:
        return main(argv)
    except USER_ERRORS as err:
        if os.environ.get("TORCHRL_DUQ_TRACEBACK"):
            raise
        argv = sys.argv[1:] if argv is None else list(argv)
        command = " ".join(["torchrl-duq", *argv[:1]])
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"{command}: error: {type(err).__name__}: {message}", file=sys.stderr)
        print("(set TORCHRL_DUQ_TRACEBACK=1 to see where it was raised)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(console())
