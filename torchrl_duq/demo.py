"""The README's main job: a small hopper-medium dataset made on the fly, DUQ, a short train, a score.

``torchrl-duq demo`` rolls the committed hopper behaviour policy out for
50,000 steps, fits a :class:`~torchrl_duq.DUQTransform` on the states, appends
it to the replay buffer, trains an offline algorithm for a few thousand
gradient steps on the reshaped reward and prints the D4RL normalised score of
the result. Every knob is an argument; the defaults finish in a few minutes on
two CPU cores.
"""
from __future__ import annotations

import argparse
import tempfile

from torchrl_duq._argtypes import non_negative_int, positive_int
from torchrl_duq.train.config import ALGOS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--dataset", default="hopper-medium",
        help="the small dataset to make, e.g. walker2d-medium (kept for later demos under "
        "$TORCHRL_DUQ_DATASETS/small or ~/.cache/torchrl_duq/datasets/small)",
    )
    parser.add_argument("--size", type=positive_int, default=50_000, help="transitions to generate")
    parser.add_argument("--algo", default="td3bc", choices=sorted(ALGOS), help="the offline algorithm")
    parser.add_argument("--steps", type=positive_int, default=2_000, help="gradient steps")
    parser.add_argument("--n-clusters", type=positive_int, default=256, help="DUQ: k-means clusters")
    parser.add_argument(
        "--sigmoid-range", type=float, nargs=2, default=(-10.0, 25.0), metavar=("LOW", "HIGH"),
        help="DUQ: input range of the sigmoid",
    )
    parser.add_argument("--eval-episodes", type=positive_int, default=5, help="episodes of the final evaluation")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="seed of the dataset, the k-means and the training")
    parser.add_argument("--out-dir", default=None, help="run directory root (default: a temporary one)")
    parser.add_argument(
        "--threads", type=non_negative_int, default=1,
        help="torch CPU threads (default 1: with the cores shared, more threads ran many times slower; "
        "0: torch's own, one per core, as train's --threads 0)",
    )


def run(args: argparse.Namespace) -> int:
    import torch

    from torchrl_duq import DUQTransform
    from torchrl_duq.data import small_dataset
    from torchrl_duq.train import TrainConfig, train

    if args.n_clusters > args.size:  # the fit would refuse it, after the rollout
        raise ValueError(
            f"--n-clusters {args.n_clusters} is more than the --size {args.size} states to cluster: give "
            f"--n-clusters {args.size} or fewer, or a larger --size."
        )
    config = TrainConfig(
        algo=args.algo,
        dataset=args.dataset,
        duq=True,
        n_clusters=args.n_clusters,
        sigmoid_range=tuple(args.sigmoid_range),
        seed=args.seed,
        steps=args.steps,
        eval_interval=args.steps,
        eval_episodes=args.eval_episodes,
        out_dir=args.out_dir or "runs",  # (a placeholder: a temporary folder is made once the settings pass)
        num_threads=args.threads,
    ).validate()  # the settings' errors before a dataset is rolled out
    if args.out_dir is None:
        config.out_dir = tempfile.mkdtemp(prefix="torchrl-duq-demo-")
    _check_earlier_run(config, args.size)  # and a run of other settings in --out-dir, before the rollout too
    duq = DUQTransform(n_clusters=args.n_clusters, sigmoid_range=tuple(args.sigmoid_range), seed=args.seed)
    if args.threads:  # (0: torch's own)
        torch.set_num_threads(args.threads)
    rb = small_dataset(args.dataset, size=args.size, seed=args.seed)
    # seeded after the dataset, whose rollout draws from torch's RNG only when it is not cached:
    # the sampled batch below is then the same on a first run and a later one
    torch.manual_seed(args.seed)
    rb.append_transform(duq.fit(rb))
    batch = rb.sample(256)
    counts = duq.counts_.float()
    print(
        f"DUQ on {len(rb)} transitions of {args.dataset}: {args.n_clusters} clusters, "
        f"{int(counts.min())}..{int(counts.max())} states per cluster, "
        f"weights {float(duq.weights_.min()):.3g}..{float(duq.weights_.max()):.3g}; "
        f"a sampled batch keeps {float(batch['next', 'reward'].sum() / batch['next', 'reward_original'].sum()):.1%} "
        "of its reward."
    )
    result = train(config, rb)
    print(
        f"{args.algo} + DUQ, {args.steps} gradient steps: D4RL normalised score "
        f"{result['final_score']:.1f} ± {result['final_score_std']:.1f} over {args.eval_episodes} episodes "
        f"(run files in {config.run_dir()})"
    )
    return 0


def _check_earlier_run(config, size: int) -> None:
    # a demo run already in the run folder (an --out-dir given twice) resumes only under its own
    # settings; train() refuses others, but only after the dataset was rolled out and fitted
    from torchrl_duq.train import ConfigMismatchError, RunFiles

    files = RunFiles(config.run_dir())
    saved = files.read_config()
    if saved is None:
        return
    config.check_same_run(saved, files.dir)
    if saved.get("dataset_size") not in (None, size):
        raise ConfigMismatchError(
            f"{files.dir} holds a demo run on {saved['dataset_size']:,} transitions, not --size {size:,}: give "
            f"--size {saved['dataset_size']} to resume it, or another --out-dir."
        )

