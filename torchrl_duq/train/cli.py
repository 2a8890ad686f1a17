"""``torchrl-duq train``: one offline training run from the command line.

Every :class:`~torchrl_duq.train.TrainConfig` field is an option, e.g.::

    torchrl-duq train --algo bcq --dataset walker2d-medium --duq --n-clusters 2048 --seed 1
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from torchrl_duq._argtypes import json_object, non_negative_int, positive_int
from torchrl_duq.train.config import ALGOS, TrainConfig

__all__ = ["add_arguments", "config_from_args", "ignored_duq_options", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds one option per :class:`TrainConfig` field to ``parser``."""
    defaults = TrainConfig()
    parser.add_argument("--algo", choices=sorted(ALGOS), default=defaults.algo, help="offline algorithm")
    parser.add_argument(
        "--dataset", default=defaults.dataset,
        help="dataset name (hopper-medium), found under $TORCHRL_DUQ_DATASETS or ~/.cache/torchrl_duq/datasets "
        "(where `dataset make` writes it), or a file path",
    )
    parser.add_argument(
        "--env", default=None,
        help="evaluation domain; default: the one the dataset file records, else the one its name says",
    )
    parser.add_argument(
        "--duq", action=argparse.BooleanOptionalAction, default=defaults.duq, help="reshape the reward with DUQ"
    )
    parser.add_argument("--n-clusters", type=positive_int, default=defaults.n_clusters, help="DUQ: k-means clusters")
    parser.add_argument(
        "--sigmoid-range", type=float, nargs=2, default=defaults.sigmoid_range, metavar=("LOW", "HIGH"),
        help="DUQ: input range of the sigmoid",
    )
    parser.add_argument(
        "--weight-on", choices=("next", "current"), default=defaults.weight_on,
        help="DUQ: weigh a transition by its next state s' (Eq. 7) or its state s (Algorithm 2)",
    )
    parser.add_argument("--seed", type=non_negative_int, default=defaults.seed, help="seed of the networks, the sampling and DUQ's k-means")
    parser.add_argument("--steps", type=positive_int, default=defaults.steps, help="gradient steps")
    parser.add_argument("--batch-size", type=positive_int, default=defaults.batch_size, help="transitions per gradient step")
    parser.add_argument("--actor-lr", type=float, default=None, help="default: the paper's value per algorithm")
    parser.add_argument("--critic-lr", type=float, default=None, help="default: the paper's value per algorithm")
    parser.add_argument("--gamma", type=float, default=defaults.gamma, help="discount")
    parser.add_argument("--tau", type=float, default=defaults.tau, help="Polyak rate of the target networks")
    parser.add_argument("--hidden", type=int, nargs="+", default=list(defaults.hidden), help="hidden sizes")
    parser.add_argument("--vae-hidden", type=int, nargs="+", default=list(defaults.vae_hidden), help="BCQ VAE sizes")
    parser.add_argument(
        "--loss-kwargs", type=json_object, default={}, help='JSON object of loss keywords, e.g. \'{"phi": 0.1}\''
    )
    parser.add_argument(
        "--state-norm", action=argparse.BooleanOptionalAction, default=None,
        help="standardise states with the dataset's mean and std (default: as the algorithm's paper, TD3+BC only)",
    )
    parser.add_argument(
        "--reward-scale", action=argparse.BooleanOptionalAction, default=None,
        help="scale rewards by 1000 / the dataset's episode-return range (default: as the paper, IQL only)",
    )
    parser.add_argument(
        "--reward-scale-on", choices=("shaped", "original"), default=defaults.reward_scale_on,
        help="DUQ runs: fit that scale on the shaped reward (default) or on the original one, "
        "as the original-reward run does",
    )
    parser.add_argument("--eval-interval", type=positive_int, default=defaults.eval_interval, help="steps between evaluations")
    parser.add_argument(
        "--checkpoint-interval", type=int, default=defaults.checkpoint_interval,
        help="steps between checkpoints between evaluations (0: at evaluations only)",
    )
    parser.add_argument("--eval-episodes", type=positive_int, default=defaults.eval_episodes, help="episodes per evaluation")
    parser.add_argument("--eval-max-steps", type=positive_int, default=defaults.eval_max_steps, help="steps per evaluation episode, at most")
    parser.add_argument("--out-dir", default=defaults.out_dir, help="root of run directories")
    parser.add_argument(
        "--resume", action=argparse.BooleanOptionalAction, default=defaults.resume,
        help="continue from the run's checkpoint (--no-resume: refuse to start over one)",
    )
    parser.add_argument("--logger", default=defaults.logger, help="csv, tensorboard, wandb, mlflow, trackio or ''")
    parser.add_argument(
        "--fast-kernels", action=argparse.BooleanOptionalAction, default=defaults.fast_kernels,
        help="CPU speed-ups that keep the arithmetic (fused Adam, a loop over the Q nets, in-place ReLU)",
    )
    parser.add_argument(
        "--bf16", action=argparse.BooleanOptionalAction, default=defaults.bf16,
        help="losses' forward under CPU bfloat16 autocast: ~2.5x for CQL and BCQ, but the losses move",
    )
    parser.add_argument(
        "--device", default=defaults.device, help="where the networks train: cpu (default) or cuda, cuda:1, ..."
    )
    parser.add_argument(
        # --threads as fit, demo and sweep spell it; --num-threads as the config's field
        "--num-threads", "--threads", dest="num_threads", type=non_negative_int, default=defaults.num_threads,
        help=f"torch CPU threads (default: {defaults.num_threads}; 0: torch's own)",
    )
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=defaults.progress, help="progress bar")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The :class:`TrainConfig` of parsed arguments."""
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    return TrainConfig.from_dict({k: v for k, v in vars(args).items() if k in names})


def ignored_duq_options(cfg: TrainConfig) -> list[str]:
    """The DUQ options a run without DUQ was given other values of than their defaults: it reads none.

    Examples:
        >>> ignored_duq_options(TrainConfig(n_clusters=2048)), ignored_duq_options(TrainConfig(duq=True, n_clusters=2048))
        (['--n-clusters'], [])
    """
    if cfg.duq:
        return []

    def value(v):  # a range as a list (from JSON) or a tuple alike
        return tuple(v) if isinstance(v, (list, tuple)) else v

    defaults = TrainConfig()
    return ["--" + name.replace("_", "-") for name in sorted(TrainConfig.DUQ_FIELDS)
            if value(getattr(cfg, name)) != value(getattr(defaults, name))]


def run(args: argparse.Namespace) -> int:
    from torchrl_duq.train.loop import RunFiles, train

    cfg = config_from_args(args).validate()  # env filled in: train() and run_dir() read no file's record again
    ignored = ignored_duq_options(cfg)
    if ignored:  # (--duq forgotten?) said before the run, which trains on the original reward
        print(f"torchrl-duq train: {', '.join(ignored)} {'has' if len(ignored) == 1 else 'have'} no effect without "
              "--duq: this run trains on the original reward.", file=sys.stderr)
    finished = RunFiles(cfg.run_dir()).finished_result(cfg.steps)
    result = train(cfg)
    if finished is not None:  # nothing trained: say so, beside the result it reprints
        print(f"{cfg.run_dir()} had finished at {result['steps']:,} steps: nothing was trained, and its result "
              "follows (a larger --steps trains it on from its checkpoint).", file=sys.stderr)
    print(json.dumps(result, indent=2))
    return 0
