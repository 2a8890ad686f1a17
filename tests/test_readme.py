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
    expected = batch["next", "reward_original"] * duq.weight(batch).unsqueeze(1)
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
