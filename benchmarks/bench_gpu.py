"""The CUDA paths against the CPU, side by side in one process: k-means and training updates.

Prepared for a machine with a GPU (``benchmarks/gpu_check.sh`` runs it there with the CUDA
tests); ``--smoke`` runs every step at toy sizes on the CPU alone, to check the script here.

- k-means: scikit-learn's ``KMeans`` (the paper's library, on the CPU's cores) against ours on
  CUDA, on the same points: seconds, the ratio, and our inertia relative to scikit-learn's. Ours
  on the CPU is timed too, beside it.
- training: updates per second of ``torchrl_duq.train``'s update (``make_agent`` +
  ``make_update``, batches sampled from a CPU buffer and moved, as a run does) for CQL and BCQ
  with their grid settings on hopper shapes, on the CPU, on CUDA, and on CUDA with bf16
  autocast; timed blocks alternate, each ended by ``torch.cuda.synchronize``.

Run::

    python benchmarks/bench_gpu.py                 # on a machine with CUDA
    python benchmarks/bench_gpu.py --smoke         # tiny sizes, CPU only
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time

import torch

from bench_train import loss_trajectory, ours_step, relative_difference, synthetic_buffer
from provenance import provenance
from torchrl_duq import KMeans
from torchrl_duq.envs import env_info, make_env
from torchrl_duq.train import TrainConfig, make_agent, make_update


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def kmeans_rows(n: int, d: int, k: int, device: str, cpu_threads: int, repeats: int, seed: int = 0) -> list[str]:
    from sklearn.cluster import KMeans as SkKMeans
    from threadpoolctl import threadpool_limits

    g = torch.Generator().manual_seed(seed)
    # clustered points: 4k blobs of random spread, so that the fit has structure to find
    centers = torch.randn(4 * k, d, generator=g) * 3
    x = centers[torch.randint(4 * k, (n,), generator=g)] + torch.randn(n, d, generator=g) * torch.rand(n, 1, generator=g)
    rows = []
    with threadpool_limits(cpu_threads):  # scikit-learn's OpenMP and BLAS pools, as torch's below
        tic = time.perf_counter()
        sk = SkKMeans(k, n_init=1, algorithm="lloyd", random_state=seed).fit(x.numpy())
        sk_s = time.perf_counter() - tic
    rows.append(f"| sklearn KMeans (CPU, {cpu_threads} threads, n_init=1, {sk.n_iter_} iterations) | {sk_s:.2f} | "
                f"1.00 | {sk.inertia_:.6g} | +0.00% |")
    for dev in ("cpu", device) if device != "cpu" else ("cpu",):
        KMeans(k, seed=seed, device=dev, max_iter=2).fit(x)  # warm-up at full size (CUDA context, kernels, allocations)
        times = []
        for _ in range(repeats):  # the same seed: the same fit, timed `repeats` times
            _sync(dev)
            tic = time.perf_counter()
            km = KMeans(k, seed=seed, device=dev, max_iter=20).fit(x)  # DUQTransform's default
            _sync(dev)
            times.append(time.perf_counter() - tic)
        s = statistics.median(times)
        rel = (km.inertia_ - sk.inertia_) / sk.inertia_ * 100
        rows.append(f"| ours, Lloyd ({dev}, {km.n_iter_} iterations; median of {repeats}: "
                    f"{', '.join(f'{t:.2f}' for t in times)}) | {s:.2f} | {sk_s / s:.2f} | {km.inertia_:.6g} | {rel:+.2f}% |")
    return rows


def train_rows(algos: list[str], device: str, steps: int, blocks: int, warmup: int, check: int) -> list[str]:
    info = env_info("hopper")
    spec = make_env("hopper").action_spec
    rb = synthetic_buffer(100_000, info.obs_dim, info.action_dim, 256)
    rows = []
    for algo in algos:
        if check:  # on a CPU-only run (--smoke) the CPU against itself: exactly equal
            rows.append(f"| {algo} | {device} vs cpu: {loss_check(algo, device, spec, info.obs_dim, rb, check)} | | |")
        variants = {"cpu": ("cpu", False)}
        if device != "cpu":
            variants.update({device: (device, False), f"{device}+bf16": (device, True)})
        steps_of = {}
        for name, (dev, bf16) in variants.items():
            torch.manual_seed(0)
            cfg = dataclasses.replace(TrainConfig(algo=algo), device=dev).validate()
            step = ours_step(make_agent(cfg, spec.to(dev), info.obs_dim), bf16=bf16)
            for _ in range(warmup):
                step(rb)
            _sync(dev)
            steps_of[name] = (step, dev)
        speeds = {name: [] for name in variants}
        for _ in range(blocks):  # alternating blocks: drift hits every variant alike
            for name, (step, dev) in steps_of.items():
                _sync(dev)
                tic = time.perf_counter()
                for _ in range(steps):
                    step(rb)
                _sync(dev)
                speeds[name].append(steps / (time.perf_counter() - tic))
        base = statistics.median(speeds["cpu"])
        for name, values in speeds.items():
            median = statistics.median(values)
            rows.append(f"| {algo} | {name} | {median:.1f} ({', '.join(f'{v:.1f}' for v in values)}) | {median / base:.2f} |")
    return rows


def loss_check(algo: str, device: str, spec, obs_dim: int, rb, steps: int) -> str:
    """Trains on the CPU and on ``device`` from the same initialisation on the same batches; compares losses.

    The random draws inside the losses (CQL's sampled actions, BCQ's latents) come from each
    device's own generator, so the two differ from the first step by those draws, not only by
    rounding: the figure bounds what the CUDA path changes, it is not an equality check.
    """
    batches = [rb.sample() for _ in range(steps)]
    trajectories = []
    for dev in ("cpu", device):
        torch.manual_seed(0)
        agent = make_agent(dataclasses.replace(TrainConfig(algo=algo), device=dev).validate(), spec.to(dev), obs_dim)
        trajectories.append(loss_trajectory(agent, make_update(agent), batches))
    rel = relative_difference(*trajectories)
    return f"{steps} identical batches, relative loss difference at step 1 {rel[0]:.1e}, max {rel.max():.1e}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--smoke", action="store_true", help="toy sizes on the CPU: checks the script runs")
    parser.add_argument("--n", type=int, default=1_000_000)
    parser.add_argument("--d", type=int, default=17)
    parser.add_argument("--k", type=int, default=1024)
    parser.add_argument("--algos", nargs="+", default=["cql", "bcq"])
    parser.add_argument("--steps", type=int, default=50, help="updates per timed block")
    parser.add_argument("--blocks", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3, help="timed k-means fits per device")
    parser.add_argument("--check", type=int, default=10, metavar="STEPS",
                        help="compare CPU and CUDA losses over this many identical batches (0: skip)")
    parser.add_argument("--cpu-threads", type=int, default=None,
                        help="threads of the CPU baselines (default: all cores; the grid's runs use 1)")
    args = parser.parse_args()
    cpu_threads = args.cpu_threads or (1 if args.smoke else len(os.sched_getaffinity(0)))
    torch.set_num_threads(cpu_threads)
    if args.smoke:
        args.n, args.k, args.steps, args.blocks, args.warmup, args.repeats, args.check = 5_000, 16, 2, 1, 1, 1, 2
        device = "cpu"
    else:
        if not torch.cuda.is_available():
            raise SystemExit("No CUDA device: run with --smoke on a CPU machine.")
        device = "cuda"
    gpu = torch.cuda.get_device_name() if device == "cuda" else "none"
    print(provenance())
    print(f"# GPU: {gpu}; CPU baselines on {cpu_threads} threads (torch and scikit-learn)")
    print(f"\n## k-means: {args.n} x {args.d} points, k={args.k}, our defaults (k-means++ start, 20 + 20 Lloyd iterations)\n")
    print("| fit | seconds | × sklearn | inertia | vs sklearn |\n|---|---|---|---|---|")
    print("\n".join(kmeans_rows(args.n, args.d, args.k, device, cpu_threads, args.repeats)))
    print("\n## training updates per second (hopper shapes, batch 256, the grid's settings)\n")
    print("| algorithm | where | updates/s (median of blocks) | × cpu |\n|---|---|---|---|")
    print("\n".join(train_rows(args.algos, device, args.steps, args.blocks, args.warmup, args.check)))


if __name__ == "__main__":
    main()
