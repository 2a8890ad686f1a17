"""BCQ updates per second: the target in one pass vs in blocks of states, side by side.

With d3rlpy's 100 sampled actions per next state, a batch of 256 sends 25,600 rows
through the VAE decoder, the perturbation actor and both target Q networks; in one
pass every [25600, 256] activation is 26 MB, allocated (and page-faulted) afresh at
each update. ``BCQLoss.target_rows`` (default 4096) splits the next states into
blocks of ``target_rows // num_samples`` states; the latents are drawn for the whole
batch first, so the targets are the one-pass ones (checked here on one batch).

Both variants run in one process on hopper shapes (11-dim states, 3-dim actions,
batch 256, 256x256 networks, the training factory's BCQ), in alternating timed
blocks, so that a busy neighbour slows both alike.

    python benchmarks/bench_bcq_target.py --threads 1
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from bench_train import synthetic_buffer
from provenance import provenance
from torchrl_duq.envs import make_env
from torchrl_duq.train import TrainConfig, make_agent, make_update


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--blocks", type=int, default=5)
    parser.add_argument("--steps", type=int, default=4, help="updates per timed block")
    parser.add_argument("--rows", type=int, nargs="+", default=[1024, 2048, 4096, 8192])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    spec = make_env("hopper").action_spec
    rb = synthetic_buffer(10_000, 11, 3, 256)
    variants = {"one pass": 10**9, **{f"blocks of {r} rows": r for r in args.rows}}
    agents = {}
    for name, rows in variants.items():
        torch.manual_seed(0)
        agent = make_agent(TrainConfig(algo="bcq"), spec, 11)
        agent.loss.target_rows = rows
        agents[name] = (agent, make_update(agent))
    batch = rb.sample()
    targets, errors = {}, {}
    for name, (agent, _) in agents.items():
        torch.manual_seed(1)
        data = batch.clone()
        targets[name] = agent.loss(data)["target_value"].item()
        errors[name] = data["td_error"]  # |Q_j - y| per row: the same Q, so it differs where y does
    print(provenance())
    print(f"num_samples={agents['one pass'][0].loss.num_samples}, threads={args.threads}")
    print("target_value on one batch:", {k: f"{v:.7f}" for k, v in targets.items()})
    print("largest per-row |td_error - one pass's| on it:",
          {k: f"{float((v - errors['one pass']).abs().max()):.1e}" for k, v in errors.items() if k != "one pass"})
    speeds = {name: [] for name in agents}
    for block in range(args.blocks + 1):
        for name, (agent, update) in agents.items():
            tic = time.perf_counter()
            for _ in range(args.steps):
                update(rb.sample(), True)
                agent.updater.step()
            if block:  # the first round warms up
                speeds[name].append(args.steps / (time.perf_counter() - tic))
    base = statistics.median(speeds["one pass"])
    print(f"{'variant':22s} {'updates/s (median)':>18s}  ratio  blocks")
    for name, values in speeds.items():
        median = statistics.median(values)
        print(f"{name:22s} {median:18.2f}  {median / base:5.2f}x  {[round(v, 2) for v in values]}")


if __name__ == "__main__":
    main()
