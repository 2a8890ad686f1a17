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
import traceback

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


# What a user's bad input raises (a missing file, a bad value, a wrong type or key, a run that
# another process trains): the console script prints the message and where it was raised, not
# the traceback (TORCHRL_DUQ_TRACEBACK=1 shows it).
USER_ERRORS = (ValueError, TypeError, KeyError, FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError,
               PermissionError)


# What a Ctrl-C leaves, by command: a run's checkpoints and evaluations are written whole
# (a temporary file, then a rename), so an interrupted run resumes from its last one.
INTERRUPTED = {
    "train": "The run keeps its last checkpoint (every --checkpoint-interval steps and at each evaluation) "
    "and its evaluations: the same command resumes it from there.",
    "sweep": "Finished runs keep their results and interrupted ones their last checkpoints: the same "
    "command skips the finished runs and resumes the others.",
    "demo": "Given --out-dir, the same command resumes its run from the last checkpoint (without it, each "
    "demo trains in a new temporary folder).",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="torchrl-duq", description="DUQ reward shaping for offline RL in TorchRL; each COMMAND has its own --help.",
        epilog="Exit status: 0 done; 1 done short of its goal (a sweep with failed runs, a train-policy run "
        "out of --max-steps without a medium policy) or an error with its traceback; 2 bad input or "
        "settings, said in one line (TORCHRL_DUQ_TRACEBACK=1 shows its traceback); 130 interrupted (Ctrl-C).",
    )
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
    from torchrl_duq.exceptions import RunLockedError  # (a light module: no torch)

    try:
        return main(argv)
    except KeyboardInterrupt:
        if os.environ.get("TORCHRL_DUQ_TRACEBACK"):
            raise
        argv = sys.argv[1:] if argv is None else list(argv)
        command = argv[0] if argv else ""
        print(f"\ntorchrl-duq {command}: interrupted. {INTERRUPTED.get(command, '')}".rstrip(), file=sys.stderr)
        return 130  # 128 + SIGINT, as a shell reports a process Ctrl-C stopped
    except (*USER_ERRORS, RunLockedError) as err:
        if os.environ.get("TORCHRL_DUQ_TRACEBACK"):
            raise
        argv = sys.argv[1:] if argv is None else list(argv)
        command = " ".join(["torchrl-duq", *argv[:1]])
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        frame = traceback.extract_tb(err.__traceback__)[-1]
        print(f"{command}: error: {type(err).__name__}: {message}", file=sys.stderr)
        print(
            f"(raised in {_short_path(frame.filename)}:{frame.lineno}, {frame.name}; "
            "TORCHRL_DUQ_TRACEBACK=1 shows the traceback)",
            file=sys.stderr,
        )
        return 2


def _short_path(filename: str) -> str:
    # the package's own files relative to its folder, others as they are
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = os.path.abspath(filename)
    return os.path.relpath(path, root) if path.startswith(root + os.sep) else filename


if __name__ == "__main__":
    sys.exit(console())
