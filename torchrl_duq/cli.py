"""The ``torchrl-duq`` console script.

Each sub-command lives beside the code it drives and exposes two functions,
``add_arguments(parser)`` and ``run(args)``; this module only dispatches, and
imports a sub-command's module only when that sub-command is called.
"""
from __future__ import annotations

import argparse
import importlib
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
        sub = argparse.ArgumentParser(prog=f"torchrl-duq {argv[0]}", description=COMMANDS[argv[0]][1])
        module.add_arguments(sub)
        args = sub.parse_args(argv[1:])
        return int(module.run(args) or 0)
    parser.parse_args(argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
