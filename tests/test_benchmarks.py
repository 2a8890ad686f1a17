"""The benchmarks' own arithmetic, and the prepared GPU check, which must still run when a GPU
machine is lent (its smoke mode, on the CPU).

No timing is asserted here (speed is measured in benchmarks/, never in tests): the script's steps
run at toy sizes and its k-means rows must agree with scikit-learn's fit.
"""
import os
import re
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def test_bench_gpu_smoke_runs_every_step():
    out = subprocess.run(
        [sys.executable, "benchmarks/bench_gpu.py", "--smoke"], cwd=ROOT, capture_output=True, text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}, timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    ours = [line for line in lines if line.startswith("| ours, Lloyd (cpu,")]
    (row,) = ours
    relative = float(re.search(r"\| ([+-]\d+\.\d+)% \|$", row).group(1))
    assert abs(relative) < 10  # our inertia within 10% of scikit-learn's on the same points
    trained = [line.split(" | ")[:2] for line in lines if line.startswith(("| cql |", "| bcq |"))]
    assert trained == [["| cql", "cpu vs cpu: 2 identical batches, relative loss difference at step 1 0.0e+00, max 0.0e+00"],
                       ["| cql", "cpu"],
                       ["| bcq", "cpu vs cpu: 2 identical batches, relative loss difference at step 1 0.0e+00, max 0.0e+00"],
                       ["| bcq", "cpu"]]  # the loss check: the CPU against itself is exact


def test_loss_checks_relative_difference_on_hand_set_losses(monkeypatch):
    # what the loss checks print: per step, the largest |b - a| / max(|a|, 1e-3) over the terms both
    # computed (a term one side left out, as TD3+BC's actor on a delayed step, is not compared)
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    from bench_train import relative_difference

    reference = [{"a": 1.0, "b": 2.0}, {"a": 1e-4, "b": -4.0}]
    other = [{"a": 1.0, "b": 2.2}, {"a": 3e-4, "b": -4.0, "actor": 9.0}]
    torch.testing.assert_close(relative_difference(reference, other), torch.tensor([0.1, 0.2]))
