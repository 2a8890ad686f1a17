"""The benchmarks' own arithmetic, and the prepared GPU check, which must still run when a GPU
machine is lent (its smoke mode, on the CPU).

No timing is asserted here (speed is measured in benchmarks/, never in tests): the script's steps
run at toy sizes and its k-means rows must agree with scikit-learn's fit.
"""
import doctest
import importlib
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _bench(script: str, *args: str) -> list[str]:
    # a benchmark at toy size, as it is run (from benchmarks/, whose provenance module it imports)
    out = subprocess.run(
        [sys.executable, script, *args], cwd=ROOT / "benchmarks", capture_output=True, text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}, timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.splitlines()


def test_bench_gpu_smoke_runs_every_step():
    lines = _bench("bench_gpu.py", "--smoke")
    ours = [line for line in lines if line.startswith("| ours, Lloyd (cpu,")]
    (row,) = ours
    relative = float(re.search(r"\| ([+-]\d+\.\d+)% \|$", row).group(1))
    assert abs(relative) < 10  # our inertia within 10% of scikit-learn's on the same points
    trained = [line.split(" | ")[:2] for line in lines if line.startswith(("| cql |", "| bcq |"))]
    assert trained == [["| cql", "cpu vs cpu: 2 identical batches, relative loss difference at step 1 0.0e+00, max 0.0e+00"],
                       ["| cql", "cpu"],
                       ["| bcq", "cpu vs cpu: 2 identical batches, relative loss difference at step 1 0.0e+00, max 0.0e+00"],
                       ["| bcq", "cpu"]]  # the loss check: the CPU against itself is exact


@pytest.mark.parametrize("module", ["provenance", "bench_kmeans", "bench_gemm"])
def test_benchmark_modules_docstring_examples_hold(module, monkeypatch):
    # pytest's doctest collection covers tests/ and torchrl_duq/ only, not benchmarks/
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    results = doctest.testmod(importlib.import_module(module),
                              optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert results.attempted > 0 and results.failed == 0, results


def test_paired_ratio_on_hand_set_blocks(monkeypatch):
    # the figure the README quotes: each block against its round's plain block, their median and
    # range, then the ratio of the medians
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    from bench_train import paired_ratio

    assert paired_ratio([2.0, 3.0, 4.0], [1.0, 2.0, 2.0]) == "2.00 (paired blocks 1.50–2.00; ratio of medians 1.50)"


def test_loss_checks_relative_difference_on_hand_set_losses(monkeypatch):
    # what the loss checks print: per step, the largest |b - a| / max(|a|, 1e-3) over the terms both
    # computed (a term one side left out, as TD3+BC's actor on a delayed step, is not compared)
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    from bench_train import relative_difference

    reference = [{"a": 1.0, "b": 2.0}, {"a": 1e-4, "b": -4.0}]
    other = [{"a": 1.0, "b": 2.2}, {"a": 3e-4, "b": -4.0, "actor": 9.0}]
    torch.testing.assert_close(relative_difference(reference, other), torch.tensor([0.1, 0.2]))


def test_bench_train_runs_both_loops_and_checks_they_train_alike():
    # TD3+BC's delayed steps and BCQ's blocked target, at toy size: plain's and ours' fp32 losses
    # on the same batches agree, and every variant gets its paired ratio
    lines = _bench("bench_train.py", "--algos", "td3bc", "bcq", "--steps", "1", "--blocks", "1", "--warmup", "0",
                   "--check", "2", "--n", "2000", "--duq", "--n-clusters", "8")
    checks = [line for line in lines if re.match(r"# (td3bc|bcq): 2 identical batches", line)]
    assert len(checks) == 2
    for line in checks:
        assert float(re.search(r"largest: (\S+)$", line).group(1)) < 1e-5
    rows = [line.split(" | ")[1] for line in lines if line.startswith(("| td3bc |", "| bcq |"))]
    assert rows == ["plain", "ours", "ours, full loss on delayed steps", "plain", "ours"]
    assert sum("DUQ adds" in line for line in lines) == 2


def test_bench_sample_checks_the_look_up_against_the_search():
    lines = _bench("bench_sample.py", "--n", "3000", "--k", "16", "--rounds", "1", "--samples", "2")
    assert ("checks on one batch of each buffer: same rewards True, originals kept True, shaped True, "
            "every row looked up True") in lines
    assert [line.split()[0] for line in lines[-4:]] == ["baseline", "no-op", "duq", "duq"]


def test_bench_sample_stops_when_the_look_up_and_the_search_disagree(monkeypatch):
    # the check on the real batches, with the look-up's rewards moved off the search's
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import bench_sample

    real = bench_sample.check_batches

    def moved(batches, duq, norm):
        column = batches["duq (cluster column)"]
        column["next", "reward"] = column["next", "reward"] + 1.0
        return real(batches, duq, norm)

    monkeypatch.setattr(bench_sample, "check_batches", moved)
    monkeypatch.setattr(sys, "argv", ["bench_sample.py", "--n", "3000", "--k", "16", "--rounds", "1", "--samples", "2"])
    threads = torch.get_num_threads()
    try:
        with pytest.raises(SystemExit, match=r"fail the check: same rewards False, originals kept True, shaped True, "
                                             r"every row looked up True$"):
            bench_sample.main()
    finally:
        torch.set_num_threads(threads)  # main sets one thread for this process


def test_bench_sample_with_a_norm_checks_the_shaped_rewards_and_times_the_units_check():
    lines = _bench("bench_sample.py", "--n", "3000", "--k", "16", "--rounds", "1", "--samples", "2", "--norm")
    assert "checks on one batch of each buffer: same rewards True, originals kept True, shaped True" in lines
    assert [line.split(" us per")[0].rsplit(maxsplit=1)[0].strip() for line in lines[-4:]] == [
        "baseline", "no-op transform", "duq (through the norm, search per batch)", "duq (the same, units check off)"]


def test_bench_bcq_target_blocks_give_the_one_pass_td_errors():
    lines = _bench("bench_bcq_target.py", "--blocks", "1", "--steps", "1", "--rows", "1024")
    (line,) = [line for line in lines if line.startswith("largest per-row |td_error")]
    (difference,) = re.findall(r"'blocks of 1024 rows': '(\S+)'", line)
    assert float(difference) < 1e-5  # the same products in other blocks: equal up to the BLAS's rounding


def test_bench_kmeans_scores_every_method_against_sklearn():
    lines = _bench("bench_kmeans.py", "--n", "3000", "--k", "16")
    inertia = {m.group(1): float(m.group(2)) for m in
               (re.match(r"(\S.*?)\s+[\d.]+ s \(CPU [\d.]+ s\)  inertia (\S+)", line) for line in lines) if m}
    relative = {line.rsplit(maxsplit=2)[0].strip(): float(line.split()[-1].rstrip("%")) for line in lines
                if re.match(r"(DUQTransform\.fit|sklearn) .*x\s+[+-]\d+\.\d+%$", line)}
    assert len(inertia) == len(relative) == 5
    for name, value in relative.items():  # each percentage is its fit's inertia against scikit-learn KMeans'
        expected = 100 * (inertia[name] / inertia["sklearn KMeans (defaults)"] - 1)
        assert abs(value - expected) < 0.01, (name, value, expected)
    # the same seed fitted again after scikit-learn's fits: the same centres, scored alike
    assert inertia["DUQTransform.fit (defaults, after)"] == inertia["DUQTransform.fit (torch, defaults)"]
    assert abs(relative["DUQTransform.fit (torch, defaults)"]) < 10  # within 10% of scikit-learn's inertia


def test_bench_kmeans_names_the_dataset_file_it_clustered(hopper_rollout_file):
    lines = _bench("bench_kmeans.py", "--dataset", str(hopper_rollout_file), "--k", "8")
    (data,) = [line for line in lines if line.startswith("data: ")]
    assert data == (f"data: (300, 11) {hopper_rollout_file} ({hopper_rollout_file}, CPU not recorded), k=8, threads=1")
