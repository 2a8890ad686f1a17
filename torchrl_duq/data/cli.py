"""``torchrl-duq dataset make|info|coverage|train-policy``."""
from __future__ import annotations

import argparse
import json
import shlex
import sys

from torchrl_duq._argtypes import non_negative_int, positive_int


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    formatter = {"formatter_class": parser.formatter_class}

    def add(name: str, help_: str) -> argparse.ArgumentParser:  # (its help is its --help's description too)
        return sub.add_parser(name, **formatter, help=help_, description=help_)

    p = add("train-policy", "train a medium-level SAC behaviour policy (resumes from its checkpoint)")
    p.add_argument("env", help="domain or dataset name, e.g. hopper or hopper-medium")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of the SAC training")
    p.add_argument("--max-steps", type=positive_int, default=1_000_000, help="env steps at most")
    p.add_argument("--eval-every", type=positive_int, default=2_500, help="env steps between evaluations")
    p.add_argument("--run-dir", default="runs/behaviour", help="checkpoints and log, in RUN_DIR/<domain>-medium/ (default: runs/behaviour)")
    p.add_argument("--out-dir", default=None, help="where the actor is saved (default: the package's policies/)")
    p.add_argument(
        "--export-checkpoint", action="store_true",
        help="do not train: save the latest checkpoint's actor as a provisional policy",
    )
    p.add_argument("--overwrite", action="store_true", help="replace a confirmed policy in the out dir (the committed one by default)")

    p = add("make", "roll a behaviour policy out and write a dataset")
    p.add_argument("name", help="dataset name, e.g. hopper-medium")
    p.add_argument("--size", type=positive_int, default=1_000_000, help="number of transitions (default: 1M)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of the rollouts")
    p.add_argument("--root", default=None, help="dataset root (default: $TORCHRL_DUQ_DATASETS or ~/.cache/torchrl_duq/datasets)")
    p.add_argument("--format", default="both", choices=["d4rl", "minari", "both"], help="file format(s) to write")
    p.add_argument("--num-envs", type=positive_int, default=16, help="envs stepped side by side, per worker")
    p.add_argument("--workers", type=positive_int, default=1, help="rollout processes (up to the free cores)")
    p.add_argument("--policy", default=None, help="a .pt policy file (default: the committed one)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset")

    p = add("info", "print a dataset's metadata and statistics")
    p.add_argument("name", help="dataset name, .hdf5 file or Minari dataset dir/id")
    p.add_argument("--root", default=None, help="dataset root (default: $TORCHRL_DUQ_DATASETS or ~/.cache/torchrl_duq/datasets)")
    p.add_argument("--env", default=None, help="the domain (hopper, halfcheetah, walker2d, ant), for a file whose name and metadata do not say it")

    p = add("coverage", "PNG of dataset states vs random-exploration states, in 2D (paper Fig. 1)")
    p.add_argument("name", help="dataset name, .hdf5 file or Minari dataset dir/id")
    p.add_argument("--root", default=None, help="dataset root (default: $TORCHRL_DUQ_DATASETS or ~/.cache/torchrl_duq/datasets)")
    p.add_argument("--env", default=None, help="the domain (hopper, halfcheetah, walker2d, ant), for a file whose name and metadata do not say it")
    p.add_argument("--out", default=None, help="PNG path (default: <name>-coverage.png; .png added if it has no suffix)")
    p.add_argument("--dim", type=int, default=0, help="state dimension used as colour (default: 0)")
    p.add_argument("--method", default="pca", choices=["pca", "tsne"], help="2D projection")
    p.add_argument("--samples", type=positive_int, default=5_000,
                   help="points drawn from each source, all the dataset's where it holds fewer (default: 5000)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of the samples and the random exploration")
    p.add_argument("--overwrite", action="store_true", help="replace an existing figure at --out")


def run(args: argparse.Namespace) -> int:
    command = "torchrl-duq dataset " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    if args.action == "train-policy":
        if args.export_checkpoint and args.overwrite:
            raise ValueError(
                "--overwrite does not apply to --export-checkpoint: a checkpoint's provisional policy never "
                "replaces a confirmed one. Export into another --out-dir, or train on (without "
                "--export-checkpoint) to replace it with a confirmed policy."
            )
        from torchrl_duq.data.behaviour import (
            POLICY_DIR,
            BehaviourConfig,
            export_checkpoint_policy,
            train_behaviour_policy,
        )

        config = BehaviourConfig(
            env=args.env,
            seed=args.seed,
            max_steps=args.max_steps,
            eval_every=args.eval_every,
            run_dir=args.run_dir,
            out_dir=args.out_dir or str(POLICY_DIR),
        )
        if args.export_checkpoint:
            print(export_checkpoint_policy(config, command=command))
            return 0
        path = train_behaviour_policy(config, command=command, overwrite=args.overwrite)
        return 0 if path is not None else 1
    if args.action == "make":
        from torchrl_duq.data.generate import make_dataset

        path = make_dataset(
            args.name,
            size=args.size,
            seed=args.seed,
            root=args.root,
            format=args.format,
            overwrite=args.overwrite,
            num_envs=args.num_envs,
            workers=args.workers,
            policy=args.policy,
        )
        print(path)
        return 0
    if args.action == "info":
        from torchrl_duq.data.loaders import dataset_info

        print(json.dumps(dataset_info(args.name, root=args.root, env=args.env), indent=1))
        return 0
    if args.action == "coverage":
        from torchrl_duq.data.coverage import plot_coverage

        out = plot_coverage(
            args.name,
            root=args.root,
            out=args.out,
            dim=args.dim,
            method=args.method,
            samples=args.samples,
            seed=args.seed,
            env=args.env,
            overwrite=args.overwrite,
        )
        print(out)
        return 0
    raise ValueError(f"Unknown action {args.action!r}")
