"""Updates per second of each algorithm: a plain TorchRL loop vs ``torchrl_duq.train``.

Both sides run in one process on the same synthetic hopper-sized dataset
(11-dim states, 3-dim actions, batch 256, 256x256 networks), in alternating
timed blocks so that a noisy neighbour on the CPU slows both alike.

- ``plain``: the shape of TorchRL's ``sota-implementations`` offline scripts:
  ``rb.sample() -> loss(data) -> sum of losses -> zero_grad/backward/step`` with
  default ``torch.optim.Adam`` per parameter group, then ``SoftUpdate.step()``;
  TD3+BC's delayed steps run the critic's loss alone, as TorchRL's ``td3_bc.py``
  does (``qvalue_loss``). TorchRL's defaults: vmap over the Q networks, out-of-place ReLU.
  BCQ's plain is this project's ``BCQLoss`` with its blocked target (``target_rows=4096``), as
  ours: its ratio leaves out what the blocks gain over one pass (``bench_bcq_target.py``).
- ``ours``: :func:`torchrl_duq.train.make_update` on the factories' agent with
  ``fast_kernels`` (fused Adam, a loop over the Q networks, in-place ReLU);
  ``ours+bf16`` adds CPU bfloat16 autocast.
- ``ours, full loss on delayed steps`` (TD3+BC): ours, but its delayed steps run the
  whole loss and drop the actor's terms, as before the agent's ``critic_loss``.
- ``--compile``: ours' update around ``torch.compile(loss)`` (forward and backward
  through AOTAutograd; the optimiser steps stay eager, as they graph-break), on
  plain's agent: TorchRL's default vmap networks, since with ``deactivate_vmap`` the compiled
  loss recompiles at every call (a guard on tensordict's ``SUPPORTED_NODES``), and with them
  plain's unfused Adam and out-of-place ReLU.
- ``--duq``: the extra time of sampling through a fitted DUQ transform, as a
  share of ours' update.

Run::

    python benchmarks/bench_train.py --algos cql sac --threads 1 --steps 20 --check 20 --bf16 --duq
"""
from __future__ import annotations

import argparse
import dataclasses
import platform
import statistics
import time

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from provenance import provenance
from torchrl_duq.envs import env_info, make_env
from torchrl_duq.train import TrainConfig, make_agent, make_update


def synthetic_buffer(n: int, obs_dim: int, act_dim: int, batch_size: int, seed: int = 0) -> TensorDictReplayBuffer:
    g = torch.Generator().manual_seed(seed)
    data = TensorDict(
        {
            "observation": torch.randn(n, obs_dim, generator=g),
            "action": torch.rand(n, act_dim, generator=g) * 2 - 1,
            ("next", "observation"): torch.randn(n, obs_dim, generator=g),
            ("next", "reward"): torch.randn(n, 1, generator=g),
            ("next", "done"): torch.rand(n, 1, generator=g) < 0.01,
            ("next", "terminated"): torch.rand(n, 1, generator=g) < 0.01,
            ("next", "truncated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        [n],
    )
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), batch_size=batch_size)
    rb.extend(data)
    return rb


def plain_update(agent):
    """The sota-implementations update on one batch: one summed backward, every optimiser steps
    (TD3+BC's delayed steps: the critic's loss alone, TorchRL's ``qvalue_loss``, as its script)."""
    optimizers = {name: torch.optim.Adam(opt.param_groups[0]["params"], lr=opt.param_groups[0]["lr"])
                  for name, opt in agent.optimizers.items()}
    keys = [k for ks in agent.loss_keys.values() for k in ks]

    def update(data, update_actor):
        critic_only = not update_actor and agent.critic_loss is not None
        loss_td = agent.critic_loss(data) if critic_only else agent.loss(data)
        total = sum(loss_td[k] for k in keys if k in loss_td.keys() and (update_actor or k != "loss_actor"))
        for opt in optimizers.values():
            opt.zero_grad()
        total.backward()
        for name, opt in optimizers.items():
            if update_actor or name != "actor":
                opt.step()
        return loss_td.select(*(k for k in keys if k in loss_td.keys())).detach()

    return update


def paired_ratio(values: list[float], base: list[float]) -> str:
    """``values`` against ``base`` block by block (each round's block against that round's plain
    block: drift that hits both cancels): the median of the paired ratios, their range, and the
    ratio of the medians."""
    paired = [v / p for v, p in zip(values, base)]
    return (f"{statistics.median(paired):.2f} (paired blocks {min(paired):.2f}–{max(paired):.2f}; "
            f"ratio of medians {statistics.median(values) / statistics.median(base):.2f})")


def plain_step(agent):
    """``plain_update`` on a fresh sample, then the target update (the timed plain loop)."""
    update = plain_update(agent)
    step_count = [0]

    def step(rb):
        update_actor = step_count[0] % agent.actor_every == 0
        update(rb.sample(), update_actor)
        if update_actor:
            agent.updater.step()
        step_count[0] += 1

    return step


def ours_step(agent, bf16: bool = False):
    update = make_update(agent, bf16=bf16)
    step_count = [0]

    def step(rb):
        update_actor = step_count[0] % agent.actor_every == 0
        update(rb.sample(), update_actor)
        if update_actor:
            agent.updater.step()
        step_count[0] += 1

    return step


def loss_trajectory(agent, update, batches) -> list[dict[str, float]]:
    """Each step's losses of ``update`` over ``batches`` (seeded alike for every caller)."""
    torch.manual_seed(1)
    rows = []
    for i, batch in enumerate(batches):
        losses = update(batch.clone(), i % agent.actor_every == 0)
        if i % agent.actor_every == 0:
            agent.updater.step()
        rows.append({k: float(v) for k, v in losses.items()})
    return rows


def relative_difference(reference: list[dict], other: list[dict]) -> torch.Tensor:
    """The largest relative difference of each step's losses, over the terms both computed
    (ours leaves the actor's out of TD3+BC's delayed steps; plain computes and drops it)."""
    return torch.tensor([
        max(abs(b[k] - a[k]) / max(abs(a[k]), 1e-3) for k in a.keys() & b.keys()) for a, b in zip(reference, other)
    ])


def equivalence(plain_cfg, cfg, spec, obs_dim, rb, steps: int, bf16: bool = False) -> str:
    """Trains plain and ours from the same initialisation on the same batches; compares their losses."""
    batches = [rb.sample() for _ in range(steps)]
    trajectories = []
    for c, fast in ((plain_cfg, False), (cfg, True)):
        torch.manual_seed(0)
        agent = make_agent(c, spec, obs_dim)
        # the timed plain loop's own update against ours
        update = make_update(agent, bf16=bf16) if fast else plain_update(agent)
        trajectories.append(loss_trajectory(agent, update, batches))
    rel = relative_difference(*trajectories)
    return (f"{steps} identical batches, max relative loss difference at step 1: {rel[0]:.1e}, "
            f"median over steps: {rel.median():.1e}, at the last step: {rel[-1]:.1e}, largest: {rel.max():.1e}")


def duq_cost(rb, duq_rb, reps: int = 300) -> float:
    """Extra milliseconds of ``duq_rb.sample()`` over ``rb.sample()`` (alternating, median of 5 rounds)."""
    extras = []
    for _ in range(5):
        times = []
        for buffer in (rb, duq_rb):
            tic = time.perf_counter()
            for _ in range(reps):
                buffer.sample()
            times.append((time.perf_counter() - tic) / reps * 1e3)
        extras.append(times[1] - times[0])
    return statistics.median(extras)


def time_block(step, rb, n: int) -> float:
    tic = time.perf_counter()
    for _ in range(n):
        step(rb)
    return n / (time.perf_counter() - tic)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algos", nargs="+", default=["cql", "bcq", "sac", "iql", "td3bc"])
    parser.add_argument("--env", default="hopper")
    parser.add_argument("--steps", type=int, default=50, help="updates per timed block")
    parser.add_argument("--blocks", type=int, default=3, help="timed blocks per variant (alternating, after one untimed round)")
    parser.add_argument("--warmup", type=int, default=10, help="untimed updates first (compile happens here)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--plain-threads", type=int, default=None,
                        help="threads of the plain loop's timed blocks (default: --threads)")
    parser.add_argument("--compile", action="store_true", help="also time a torch.compile-d loss")
    parser.add_argument("--check", type=int, default=0, metavar="STEPS",
                        help="first compare plain's and ours' losses over this many identical batches")
    parser.add_argument("--bf16", action="store_true", help="also time ours with CPU bf16 autocast")
    parser.add_argument("--duq", action="store_true", help="also time ours sampling through a DUQ transform")
    parser.add_argument("--n-clusters", type=int, default=1024)
    parser.add_argument("--n", type=int, default=100_000, help="transitions of the synthetic dataset")
    args = parser.parse_args()

    if args.plain_threads is None:
        args.plain_threads = args.threads
    torch.set_num_threads(args.threads)
    info = env_info(args.env)
    spec = make_env(args.env).action_spec
    rb = synthetic_buffer(args.n, info.obs_dim, info.action_dim, 256)
    duq_rb = None
    if args.duq:
        from torchrl_duq.transform import DUQTransform

        duq_rb = synthetic_buffer(args.n, info.obs_dim, info.action_dim, 256)
        duq_rb.append_transform(DUQTransform(n_clusters=args.n_clusters).fit(duq_rb))
    print(provenance())
    print(f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"{args.threads} threads ({args.plain_threads} for plain), {args.env} shapes, batch 256")
    print("| algorithm | variant | updates/s (median of blocks) | × plain (median of paired blocks) |")
    print("|---|---|---|---|")
    for algo in args.algos:
        cfg = TrainConfig(algo=algo, env=args.env).validate()
        plain_cfg = dataclasses.replace(cfg, fast_kernels=False)
        if args.check:
            print(f"# {algo}: {equivalence(plain_cfg, cfg, spec, info.obs_dim, rb, args.check)}", flush=True)
            if args.bf16:
                bf16 = equivalence(plain_cfg, cfg, spec, info.obs_dim, rb, args.check, bf16=True)
                print(f"# {algo} bf16: {bf16}", flush=True)
        variants = {}
        torch.manual_seed(0)
        variants["plain"] = (plain_step(make_agent(plain_cfg, spec, info.obs_dim)), rb)
        torch.manual_seed(0)
        agent = make_agent(cfg, spec, info.obs_dim)
        variants["ours"] = (ours_step(agent), rb)
        if agent.critic_loss is not None:  # TD3+BC: its delayed steps as before, the full loss less the actor's terms
            torch.manual_seed(0)
            full = dataclasses.replace(make_agent(cfg, spec, info.obs_dim), critic_loss=None)
            variants["ours, full loss on delayed steps"] = (ours_step(full), rb)
        if args.bf16:
            torch.manual_seed(0)
            variants["ours+bf16"] = (ours_step(make_agent(cfg, spec, info.obs_dim), bf16=True), rb)
        if args.compile:
            torch.manual_seed(0)
            agent = make_agent(plain_cfg, spec, info.obs_dim)
            agent.loss = torch.compile(agent.loss)
            variants["ours+compile"] = (ours_step(agent), rb)
        for name, (step, buffer) in variants.items():
            tic = time.perf_counter()
            for _ in range(args.warmup):
                step(buffer)
            if "compile" in name:
                print(f"# {algo} {name}: warm-up incl. compile {time.perf_counter() - tic:.1f} s")
        speeds = {name: [] for name in variants}
        names = list(variants)
        # one untimed round first (a first timed block ran slow), then the order rotates each round,
        # so that no variant always follows another
        for round_ in range(args.blocks + 1):
            for name in names[round_ % len(names):] + names[: round_ % len(names)]:
                step, buffer = variants[name]
                torch.set_num_threads(args.plain_threads if name == "plain" else args.threads)
                speed = time_block(step, buffer, args.steps)
                if round_:
                    speeds[name].append(speed)
            torch.set_num_threads(args.threads)
        for name, values in speeds.items():
            print(f"| {algo} | {name} | {statistics.median(values):.1f} ({', '.join(f'{v:.1f}' for v in values)}) | "
                  f"{paired_ratio(values, speeds['plain'])} |", flush=True)
        full = speeds.get("ours, full loss on delayed steps")
        if full:
            print(f"# {algo}: ours / ours with the full loss on delayed steps: {paired_ratio(speeds['ours'], full)}", flush=True)
        if duq_rb is not None:
            extra = duq_cost(rb, duq_rb)
            update_ms = 1e3 / statistics.median(speeds["ours"])
            print(f"# {algo}: DUQ adds {extra:.3f} ms per sampled batch = {100 * extra / update_ms:.2f}% "
                  f"of ours' {update_ms:.1f} ms update", flush=True)


if __name__ == "__main__":
    main()
