"""The README's example runs as written, and its test command is the one CI runs."""
import re
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_usage_example_runs(capsys):
    block = re.search(r"## Usage\n\n```python\n(.*?)```", README, re.S).group(1)
    assert len(block.strip().splitlines()) <= 16
    namespace = {}
    exec(compile(block, "README.md", "exec"), namespace)
    batch, duq = namespace["batch"], namespace["duq"]
    # every sampled reward is the original times its next state's weight
    expected = batch["next", "reward_original"] * duq.weight(batch["next", "observation"]).unsqueeze(1)
    torch.testing.assert_close(batch["next", "reward"], expected)
    assert "tensor(" in capsys.readouterr().out


def test_test_command_is_what_ci_runs():
    commands = re.findall(r"```bash\n(.*?)\n```", README, re.S)
    ci = (ROOT / ".ci" / "run").read_text()
    assert commands[1] in ci
    assert "torch==2.13.0" in commands[0] and "torchrl-duq demo" in commands[0]


def test_cli_table_names_real_commands():
    from torchrl_duq.cli import COMMANDS

    named = set(re.findall(r"\| `torchrl-duq (\w+)", README))
    assert named == set(COMMANDS)


def test_weight_caveat_quotes_the_results_page():
    # the caveat's figures are the settings sweep's, as the report computed them from the run files
    quoted = re.search(
        r"falls from (\S+) with\s+256 clusters to (\S+) with 4096 at `\(-10, 25\)`, and is (\S+) to (\S+) at `\(-25, 10\)`",
        README,
    ).groups()
    page = (ROOT / "results" / "README.md").read_text()
    kept = page.split("Mean DUQ weight per dataset state of the fits")[1].split("\n\n")[1]
    rows = {line.split("|")[1].strip(): [c.split()[0] for c in line.split("|")[2:4]] for line in kept.splitlines()[2:]}
    page_figures = (rows["256"][1], rows["4096"][1], rows["256"][0], rows["4096"][0])
    assert quoted == page_figures, (
        f"README's many-clusters caveat quotes {quoted}, the regenerated results page gives {page_figures}: "
        "update the README's figures"
    )
