"""The header every benchmark prints first: what ran, on which code, on which machine, how loaded."""
from __future__ import annotations

import os
import sys
import time
from importlib import metadata
from pathlib import Path

import torch

from torchrl_duq._machine import cpu_model


def _git_commit() -> str:
    from torchrl_duq.train.loop import CODE_PATHS, code_version

    # the benchmark scripts are part of what a figure was made with (their outputs and README are
    # not: a run redirected into benchmarks/ would call its own code dirty)
    version = code_version(Path(__file__).resolve().parents[1], paths=(*CODE_PATHS, "benchmarks/*.py", "benchmarks/*.sh"))
    if version["git_commit"] is None:
        return "unknown"
    return version["git_commit"][:12] + (" (uncommitted changes)" if version["git_dirty"] else "")


#: the libraries besides torch whose versions change a benchmark's figures
LIBRARIES = ("scikit-learn", "threadpoolctl", "torchrl", "tensordict")


def _versions() -> str:
    versions = []
    for name in LIBRARIES:
        try:
            versions.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            versions.append(f"{name} not installed")
    return ", ".join(versions)


def provenance() -> str:
    """``# python <argv>`` then the date, code version, CPU, core count, load average, torch, the
    vector instructions torch's kernels use (a CPU model name such as "AMD EPYC" covers several)
    and the versions of scikit-learn, threadpoolctl, TorchRL and tensordict.

    Examples:
        >>> provenance().splitlines()[0].startswith("# python ")
        True
        >>> second = provenance().splitlines()[1]
        >>> [name in second for name in ("load average", "torch threads", "scikit-learn", "tensordict")]
        [True, True, True, True]
    """
    load = " ".join(f"{v:.2f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return (
        f"# python {' '.join(sys.argv)}\n"
        f"# {time.strftime('%Y-%m-%d %H:%M:%S %Z')}, code {_git_commit()}, {cpu_model()} ({cores} cores), "
        f"load average {load}, torch {torch.__version__}, {torch.get_num_threads()} torch threads, "
        f"CPU capability {torch.backends.cpu.get_cpu_capability()}, {_versions()}"
    )
