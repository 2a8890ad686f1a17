"""``torchrl-duq fit``: fit DUQ on a dataset, print its cluster statistics, save its state.

    torchrl-duq fit hopper-medium --n-clusters 1024 --out duq-hopper.pt

The saved file is the transform's ``state_dict``; load it with ``load_state_dict`` into a
``DUQTransform`` of the same ``n_clusters``, ``weight_on``, ``features`` and ``normalize``
(``--n-clusters``, ``--weight-on``, ``--features``, ``--no-normalize``: the load refuses a
transform that would read the fit differently). The sigmoid range comes with the fit.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from torchrl_duq._argtypes import non_negative_int, positive_int


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="dataset name (hopper-medium) or path to a D4RL/Minari file")
    parser.add_argument("--root", default=None, help="dataset root (default: $TORCHRL_DUQ_DATASETS or ~/.cache/torchrl_duq/datasets)")
    parser.add_argument(
        "--env", default=None,
        help="the domain (hopper, halfcheetah, walker2d, ant), for a file whose name and metadata do not say it",
    )
    parser.add_argument("--n-clusters", type=positive_int, default=1024, help="k-means clusters (Voronoi regions)")
    parser.add_argument(
        "--sigmoid-range", type=float, nargs=2, default=(-10.0, 25.0), metavar=("LOW", "HIGH"),
        help="input range of the sigmoid",
    )
    parser.add_argument(
        "--weight-on", choices=("next", "current"), default=None,
        help="weigh by the next state s' (Eq. 7) or the state s (Algorithm 2); "
        "default: next for state features, current for state-action",
    )
    parser.add_argument("--features", choices=("state", "state_action"), default="state", help="cluster states or state-action pairs")
    parser.add_argument("--backend", choices=("torch", "sklearn"), default="torch", help="k-means: ours or scikit-learn's")
    parser.add_argument("--algorithm", choices=("lloyd", "minibatch"), default="lloyd", help="full-batch or mini-batch k-means")
    parser.add_argument("--no-normalize", action="store_true", help="cluster raw states")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="k-means seed")
    parser.add_argument("--out", default=None, help="save the fitted state_dict here (a new file, unless --overwrite)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    parser.add_argument(
        "--threads", type=non_negative_int, default=1,
        help="torch CPU threads (default 1: with the cores shared, more threads ran many times slower; "
        "0: torch's own, one per core, as train's --threads 0)",
    )


def run(args: argparse.Namespace) -> int:
    import torch

    from torchrl_duq import DUQTransform
    from torchrl_duq.data import load_dataset

    if args.out is not None and not Path(args.out).resolve().parent.is_dir():
        raise FileNotFoundError(f"--out {args.out}: its folder {Path(args.out).resolve().parent} does not exist; create it first.")
    if args.out is not None and Path(args.out).is_dir():
        raise IsADirectoryError(f"--out {args.out} is a folder: name the file to save the fit to, e.g. {Path(args.out) / 'duq.pt'}.")
    if args.out is not None and Path(args.out).exists() and not args.overwrite:
        raise FileExistsError(f"--out {args.out} exists: give another file, or --overwrite to replace it.")
    if args.out is not None:  # a folder it cannot write to failed in torch.save, after the fit
        folder = Path(args.out).resolve().parent
        try:
            with tempfile.TemporaryFile(dir=folder):
                pass
        except OSError as err:
            raise PermissionError(
                f"--out {args.out}: cannot write in its folder {folder} ({err.strerror or err}); give a file in "
                "a folder you can write to."
            ) from err
    if args.threads:  # (0: torch's own)
        torch.set_num_threads(args.threads)
    # the settings are judged before the dataset loads (a 1M file takes seconds)
    duq = DUQTransform(
        n_clusters=args.n_clusters,
        sigmoid_range=tuple(args.sigmoid_range),
        weight_on=args.weight_on,
        features=args.features,
        backend=args.backend,
        algorithm=args.algorithm,
        normalize=not args.no_normalize,
        seed=args.seed,
    )
    rb = load_dataset(args.dataset, root=args.root, env=args.env)
    start = time.perf_counter()
    duq.fit(rb)
    seconds = time.perf_counter() - start
    summary = {
        "dataset": args.dataset,
        "transitions": len(rb),
        "fit_seconds": round(seconds, 2),
        **duq.fit_summary(),
    }
    print(json.dumps(summary, indent=2))
    if args.out:
        torch.save(duq.state_dict(), args.out)
        print(f"saved the fitted state_dict to {args.out}", file=sys.stderr)  # (stdout is the JSON alone)
    return 0
