"""``rb.sample(256)`` with DUQ against the same buffer without it, side by side in one process.

    python benchmarks/bench_sample.py             # 1M transitions of 17-dim states, k=1024

Four buffers share one dataset: no transform (the baseline); a transform
that does nothing (what TorchRL's transform dispatch costs by itself); DUQ
fitted on the buffer, which adds the cluster column (sampling is a table
look-up); and DUQ with ``cache_key=None``, which searches the nearest of the
1024 centroids for every sampled ``s'``. The rounds interleave the buffers so that drift on a
shared machine hits each alike; the figures are medians over rounds.

    python benchmarks/bench_sample.py --norm      # each buffer normalises its states first

With ``--norm`` every buffer (the baseline too) holds an ``ObservationNorm`` of s and s' before
the transform, and DUQ is fitted through it (so it searches: normalised states have no column);
beside it the same fit with its units check off: what the check costs when it compares that
norm's statistics with those its fit recorded.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.transforms import ObservationNorm, Transform

from provenance import provenance


def dataset(n: int, d: int, a: int) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(n + 1, d, generator=g)
    flags = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict(
        {
            "observation": obs[:-1],
            "action": torch.rand(n, a, generator=g),
            "done": flags, "terminated": flags.clone(), "truncated": flags.clone(),
            "next": {
                "observation": obs[1:], "reward": torch.randn(n, 1, generator=g),
                "done": flags.clone(), "terminated": flags.clone(), "truncated": flags.clone(),
            },
        },
        batch_size=[n],
    )


class _NoOp(Transform):
    def forward(self, tensordict):
        return tensordict


def check_batches(batches: dict, duq, norm: bool) -> dict[str, bool]:
    """What one batch of each buffer, drawn alike, must show: DUQ's rewards are the search's (with
    ``norm``, the original rewards times the searched weights of the normalised states, and those
    of the fit with its units check off), its kept originals are the baseline's rewards, the
    rewards changed, and (without ``norm``) every row's column code was valid and looked up."""
    names = list(batches)
    col, base = batches[names[2]], batches["baseline"]
    if not torch.equal(col["index"], base["index"]):
        raise SystemExit("the buffers drew other rows: the check compares nothing")
    flags = {}
    if norm:  # the weights of the normalised states the baseline's norm gives, searched
        weights = duq.weight(base["next", "observation"]).unsqueeze(-1)
        flags["same rewards"] = torch.allclose(col["next", "reward"], base["next", "reward"] * weights) and torch.equal(
            col["next", "reward"], batches[names[3]]["next", "reward"])
    else:
        flags["same rewards"] = torch.equal(col["next", "reward"], batches[names[3]]["next", "reward"])
    flags["originals kept"] = torch.equal(col["next", "reward_original"], base["next", "reward"])
    flags["shaped"] = not torch.equal(col["next", "reward"], base["next", "reward"])
    if not norm:  # the look-up did look up: every sampled row's column code is valid for its state
        labels, stale = duq._cached_labels(col, duq._features(col, duq._feature_key(duq.state_key)))
        flags["every row looked up"] = labels is not None and stale is None
    return flags


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1_000_000)
    parser.add_argument("--k", type=int, default=1024)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--samples", type=int, default=200, help="samples per round and buffer")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--norm", action="store_true", help="an ObservationNorm before the transform in every buffer")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    from torchrl_duq import DUQTransform

    td = dataset(args.n, 17, 6)
    loc, scale = td["observation"].mean(0), td["observation"].std(0)
    # (a fit through the norm clusters normalised states, which have no column: DUQ searches)
    names = ["baseline", "no-op transform", "duq (cluster column)", "duq (search per batch)"]
    if args.norm:
        names = ["baseline", "no-op transform", "duq (through the norm, search per batch)", "duq (the same, units check off)"]
    buffers = {}
    for name in names:
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(args.n), batch_size=args.batch)
        rb.extend(td)
        if args.norm:
            rb.append_transform(ObservationNorm(loc=loc, scale=scale, in_keys=["observation", ("next", "observation")]))
        buffers[name] = rb
    # One fit (a few iterations suffice for timing), cloned onto the other DUQ buffer.
    duq = DUQTransform(n_clusters=args.k, seed=0, kmeans_kwargs={"max_iter": 3}).fit(buffers[names[2]])
    buffers[names[2]].append_transform(duq)
    buffers["no-op transform"].append_transform(_NoOp())
    if args.norm:  # the same fit, with no record of the transforms it went through: nothing to check
        unchecked = duq.clone()
        unchecked.__dict__["_fit_through"] = None
        buffers["duq (the same, units check off)"].append_transform(unchecked)
    else:
        search = DUQTransform(n_clusters=args.k, cache_key=None)
        search.load_state_dict(duq.state_dict())
        buffers["duq (search per batch)"].append_transform(search)

    # the same draws from each buffer: the look-up's rewards must be the search's, and the kept
    # originals the baseline's (a fast path that skipped the work would be timed as faster)
    batches = {}
    for name, rb in buffers.items():
        torch.manual_seed(0)
        batches[name] = rb.sample()
    flags = check_batches(batches, duq, args.norm)
    checked = ", ".join(f"{flag} {value}" for flag, value in flags.items())
    if not all(flags.values()):
        raise SystemExit(f"DUQ's sampled rewards fail the check: {checked}")

    times = {name: [] for name in buffers}
    for name, rb in buffers.items():
        for _ in range(20):
            rb.sample()
    for _ in range(args.rounds):
        for name, rb in buffers.items():
            start = time.perf_counter()
            for _ in range(args.samples):
                rb.sample()
            times[name].append((time.perf_counter() - start) / args.samples)
    base = statistics.median(times["baseline"])
    print(provenance())
    print(f"{args.n} transitions, batch {args.batch}, k={args.k}, threads={args.threads}, "
          f"{args.rounds} rounds of {args.samples} samples" + (", an ObservationNorm in every buffer" if args.norm else ""))
    print(f"checks on one batch of each buffer: {checked}")
    for name, values in times.items():
        med = statistics.median(values)
        paired = [v / b for v, b in zip(values, times["baseline"])]  # each round against its baseline
        print(f"{name:42s} {med * 1e6:8.1f} us per sample   {med / base:5.2f}x baseline "
              f"(rounds {min(paired):.2f}–{max(paired):.2f}, median {statistics.median(paired):.2f})")


if __name__ == "__main__":
    main()
