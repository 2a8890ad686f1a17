"""The console script: every option explained with its default, bad input in one line."""
import argparse
import importlib
import re
import tempfile
from pathlib import Path

import pytest

from torchrl_duq import cli


def subcommand_parsers():
    for name, (module, help_) in cli.COMMANDS.items():
        parser = argparse.ArgumentParser(prog=f"torchrl-duq {name}", formatter_class=cli.HelpFormatter)
        importlib.import_module(module).add_arguments(parser)
        nested = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if nested:
            for action, sub in nested[0].choices.items():
                yield f"{name} {action}", sub
        else:
            yield name, parser


@pytest.mark.parametrize("name,parser", list(subcommand_parsers()), ids=lambda v: v if isinstance(v, str) else "")
def test_every_option_has_help(name, parser):
    silent = [a.option_strings[0] for a in parser._actions if a.option_strings and not a.help]
    assert not silent, f"torchrl-duq {name}: options without help: {silent}"


def test_help_shows_defaults(capsys):
    with pytest.raises(SystemExit):
        cli.main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    # train with no options runs CQL for 1M steps without DUQ: the help says so
    assert "--steps STEPS gradient steps (default: 1000000)" in text
    assert "--algo {bcq,cql,iql,sac,td3bc} offline algorithm (default: cql)" in text
    assert "--duq, --no-duq reshape the reward with DUQ (default: False)" in text
    assert "--sigmoid-range LOW HIGH DUQ: input range of the sigmoid (default: -10.0 25.0)" in text
    # a help that names its default is left alone; a plain flag shows none
    assert "--actor-lr ACTOR_LR default: the paper's value per algorithm --critic-lr" in text
    with pytest.raises(SystemExit):
        cli.main(["dataset", "make", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--seed SEED seed of the rollouts (default: 0)" in text
    assert "name roll a behaviour policy out and write a dataset positional arguments" in text  # its description
    assert "--overwrite replace an existing dataset --" in text or text.endswith("--overwrite replace an existing dataset")


def test_console_reports_bad_input_in_one_line(capsys, monkeypatch):
    monkeypatch.delenv("TORCHRL_DUQ_TRACEBACK", raising=False)
    assert cli.console(["demo", "--dataset", "hopper", "--steps", "1"]) == 2
    err = capsys.readouterr().err
    assert err.splitlines()[0].startswith(
        "torchrl-duq demo: error: ValueError: Unknown dataset name 'hopper': expected '<domain>-<level>'"
    )
    assert "Traceback" not in err and "TORCHRL_DUQ_TRACEBACK=1 shows the traceback" in err
    # where it was raised, so a bug that raises a ValueError is not hidden either
    assert re.search(r"\(raised in torchrl_duq/data/\w+\.py:\d+, \w+;", err.splitlines()[1])
    # main, the function, raises as before; the environment variable gives the traceback back
    with pytest.raises(ValueError, match="Unknown dataset name 'hopper'"):
        cli.main(["demo", "--dataset", "hopper"])
    monkeypatch.setenv("TORCHRL_DUQ_TRACEBACK", "1")
    with pytest.raises(ValueError, match="Unknown dataset name 'hopper'"):
        cli.console(["demo", "--dataset", "hopper"])
    # the top-level help says the exit codes the console gives
    said = " ".join(cli.build_parser().format_help().split())
    assert "2 bad input or settings, said in one line (TORCHRL_DUQ_TRACEBACK=1 shows its traceback)" in said
    assert "130 interrupted (Ctrl-C)" in said


def test_console_lets_internal_errors_through(monkeypatch, capsys):
    # a bug (here a RuntimeError) keeps its traceback: only a user's bad input is shortened
    def broken(args):
        raise RuntimeError("internal")

    report = importlib.import_module("torchrl_duq.report")
    monkeypatch.setattr(report, "run", broken)
    with pytest.raises(RuntimeError, match="internal"):
        cli.console(["report", "somewhere"])

    # a KeyError from a bug is shortened, but names the line that raised it
    def buggy(args):
        return {}["final_score"]

    monkeypatch.setattr(report, "run", buggy)
    assert cli.console(["report", "somewhere"]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert lines[0] == "torchrl-duq report: error: KeyError: final_score"
    assert lines[1].startswith("(raised in ") and "test_cli.py" in lines[1] and ", buggy;" in lines[1]


def test_ctrl_c_in_the_demo_says_that_only_an_out_dir_run_resumes(monkeypatch, capsys):
    # the demo trains in a new temporary folder unless given --out-dir: it said "the same command resumes"
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.delenv("TORCHRL_DUQ_TRACEBACK", raising=False)
    monkeypatch.setattr(importlib.import_module("torchrl_duq.demo"), "run", interrupted)
    assert cli.console(["demo"]) == 130
    assert capsys.readouterr().err.strip() == (
        "torchrl-duq demo: interrupted. Given --out-dir, the same command resumes its run from the last checkpoint "
        "(without it, each demo trains in a new temporary folder)."
    )


def test_console_reports_a_locked_run_in_one_line(monkeypatch, capsys):
    from torchrl_duq.train import RunLockedError

    def locked(args):
        raise RunLockedError("runs/x is being trained by another process (pid 1)")

    monkeypatch.setattr(importlib.import_module("torchrl_duq.train.cli"), "run", locked)
    assert cli.console(["train"]) == 2
    assert capsys.readouterr().err.startswith("torchrl-duq train: error: RunLockedError: runs/x is being trained")


def test_duq_options_without_duq_are_said_before_the_run(monkeypatch, capsys):
    # --n-clusters 2048 without --duq trained on the original reward, without a word
    import torchrl_duq.train.loop as loop

    trained = []
    monkeypatch.setattr(loop, "train", lambda cfg: trained.append(cfg) or {"steps": 1})
    assert cli.main(["train", "--n-clusters", "2048", "--sigmoid-range", "-25", "10", "--out-dir", "/nonexistent"]) == 0
    err = capsys.readouterr().err
    assert "--n-clusters, --sigmoid-range have no effect without --duq: this run trains on the original reward" in err
    assert [cfg.duq for cfg in trained] == [False]
    for argv in (["train", "--duq", "--n-clusters", "2048"], ["train", "--n-clusters", "1024"]):  # read, or the default
        assert cli.main([*argv, "--out-dir", "/nonexistent"]) == 0
        assert "no effect without --duq" not in capsys.readouterr().err


def test_bad_numbers_and_json_are_refused_by_the_parser_naming_the_flag(capsys, tmp_path, monkeypatch):
    # they went through to a traceback (torch.set_num_threads(-1)), a run of every grid point that
    # failed, or a minute of rollout before the refusal
    monkeypatch.setattr("torchrl_duq.data.small_dataset", lambda *a, **k: pytest.fail("rolled out first"))
    cases = [
        (["train", "--loss-kwargs", "{phi: 0.1}"], "argument --loss-kwargs: not JSON (Expecting property name enclosed in double quotes at column 2); write e.g. '{\"phi\": 0.1}'"),
        (["train", "--loss-kwargs", "[1]"], "argument --loss-kwargs: must be a JSON object ({...}), got list"),
        (["train", "--num-threads", "-1"], "argument --num-threads/--threads: must be 0 or more, got -1"),
        (["train", "--threads", "-1"], "argument --num-threads/--threads: must be 0 or more, got -1"),
        (["train", "--seed", "-1"], "argument --seed: must be 0 or more, got -1"),
        (["sweep", "grid.yaml", "--threads", "0"], "argument --threads: must be a positive integer, got 0"),
        (["sweep", "grid.yaml", "--parallel", "-1"], "argument --parallel: must be a positive integer, got -1"),
        (["demo", "--n-clusters", "0"], "argument --n-clusters: must be a positive integer, got 0"),
        (["demo", "--threads", "-1"], "argument --threads: must be 0 or more, got -1"),
    ]
    for argv, message in cases:
        with pytest.raises(SystemExit) as exit_:
            cli.main(argv)
        assert exit_.value.code == 2
        assert capsys.readouterr().err.splitlines()[-1] == f"torchrl-duq {argv[0]}: error: {message}"
    # a setting the parser cannot judge alone: refused before the dataset is rolled out
    with pytest.raises(ValueError, match="sigmoid_range"):
        cli.main(["demo", "--sigmoid-range", "25", "-10", "--out-dir", str(tmp_path / "demo")])
    assert not (tmp_path / "demo").exists()
    # more clusters than states (refused by the fit, after the rollout); and without --out-dir,
    # no temporary run folder is left by a refused demo (one was made before the settings' check)
    monkeypatch.setenv("TMPDIR", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", None)  # (read again from TMPDIR)
    with pytest.raises(ValueError, match=r"--n-clusters 256 is more than the --size 100 states to cluster: give --n-clusters 100"):
        cli.main(["demo", "--size", "100"])
    with pytest.raises(ValueError, match="sigmoid_range"):
        cli.main(["demo", "--sigmoid-range", "25", "-10"])
    assert list((tmp_path / "tmp").iterdir()) == []


@pytest.mark.parametrize("argv", [["--help"], ["fit", "--help"], ["dataset", "make", "--help"], ["train", "--help"],
                                  ["sweep", "--help"], ["demo", "--help"], ["report", "--help"]])
def test_help_starts_without_importing_torch(argv):
    # the package's names are imported on first use (torchrl_duq/_lazy.py): help takes a
    # tenth of a second, not the seconds of importing torch and TorchRL
    import subprocess
    import sys

    code = ("import sys; from torchrl_duq.cli import console\n"
            f"try:\n    console({argv!r})\nexcept SystemExit as e:\n    assert e.code == 0, e.code\n"
            "print(sorted(m for m in ('torch', 'torchrl', 'tensordict') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.splitlines()[-1] == "[]" and "usage: torchrl-duq" in out


def test_the_lazy_exports_are_the_modules_names():
    import torchrl_duq
    import torchrl_duq.data

    from torchrl_duq.data import loaders
    from torchrl_duq.transform import DUQTransform

    assert torchrl_duq.DUQTransform is DUQTransform and torchrl_duq.data.load_dataset is loaders.load_dataset
    assert torchrl_duq.functional is importlib.import_module("torchrl_duq.functional")
    import torchrl_duq.train

    for package in (torchrl_duq, torchrl_duq.data, torchrl_duq.train):
        assert set(package.__all__) <= set(dir(package))
        assert all(getattr(package, name) is not None for name in package.__all__)
    with pytest.raises(AttributeError, match="module 'torchrl_duq' has no attribute 'DUQTransfrom'"):
        torchrl_duq.DUQTransfrom
    import ast

    for package in (torchrl_duq, torchrl_duq.data, torchrl_duq.train):
        assert package.__all__ == sorted(package._EXPORTS)  # a literal list, as type checkers read it
        # and the TYPE_CHECKING imports, which type checkers read for the names, import each from its module
        tree = ast.parse(Path(package.__file__).read_text())
        (block,) = [node for node in tree.body if isinstance(node, ast.If) and ast.unparse(node.test) == "TYPE_CHECKING"]
        imported = {alias.asname or alias.name: (node.module if node.module != package.__name__ else
                                                 f"{package.__name__}.{alias.name}")
                    for node in block.body for alias in node.names}
        assert imported == package._EXPORTS
    # the defining module's name is looked up each time: a monkeypatch of it shows through, and goes with it
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(loaders, "load_dataset", "patched")
        assert torchrl_duq.data.load_dataset == "patched"
    assert torchrl_duq.data.load_dataset is loaders.load_dataset


def test_submodules_are_attributes_of_their_package_as_eager_imports_made_them():
    # torchrl_duq.data.load_dataset after `import torchrl_duq` (AttributeError: no attribute 'data')
    import subprocess
    import sys

    code = ("import torchrl_duq\n"
            "print(torchrl_duq.data.load_dataset.__module__, torchrl_duq.train.train.__module__,\n"
            "      torchrl_duq.transform.DUQTransform.__name__, torchrl_duq.data.generate.GENERATOR_VERSION > 2)\n"
            "try:\n    torchrl_duq.nowhere\nexcept AttributeError as err:\n    print(err)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.splitlines()[-2:] == ["torchrl_duq.data.loaders torchrl_duq.train.loop DUQTransform True",
                                     "module 'torchrl_duq' has no attribute 'nowhere'"]
