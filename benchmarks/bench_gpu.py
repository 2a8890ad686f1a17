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
import platform
import statistics
import time

import torch

from bench_train import synthetic_buffer
from torchrl_duq import KMeans
from torchrl_duq.envs import env_info, make_env
from torchrl_duq.train import TrainConfig, make_agent, make_update


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def kmeans_rows(n: int, d: int, k: int, device: str, seed: int = 0) -> list[str]:
    from sklearn.cluster import KMeans as SkKMeans

    g = torch.Generator().manual_seed(seed)
    # clustered points: 4k blobs of random spread, so that the fit has structure to find
    centers = torch.randn(4 * k, d, generator=g) * 3
    x = centers[torch.randint(4 * k, (n,), generator=g)] + torch.randn(n, d, generator=g) * torch.rand(n, 1, generator=g)
    rows = []
    tic = time.perf_counter()
    sk = SkKMeans(k, n_init=1, random_state=seed).fit(x.numpy())
    sk_s = time.perf_counter() - tic
    rows.append(f"| sklearn KMeans (CPU, {torch.get_num_threads()} threads) | {sk_s:.2f} | 1.00 | {sk.inertia_:.6g} | +0.00% |")
    for dev in ("cpu", device) if device != "cpu" else ("cpu",):
        KMeans(k, seed=seed, device=dev, max_iter=2).fit(x[: min(n, 20 * k)])  # warm-up (CUDA context, kernels)
        _sync(dev)
        tic = time.perf_counter()
        km = KMeans(k, seed=seed, device=dev, max_iter=20).fit(x)  # DUQTransform's default
        _sync(dev)
        s = time.perf_counter() - tic
        rel = (km.inertia_ - sk.inertia_) / sk.inertia_ * 100
        rows.append(f"| ours, Lloyd ({dev}) | {s:.2f} | {sk_s / s:.2f} | {km.inertia_:.6g} | {rel:+.2f}% |")
    return rows


def train_rows(algos: list[str], device: str, steps: int, blocks: int, warmup: int) -> list[str]:
    info = env_info("hopper")
    spec = make_env("hopper").action_spec
    rb = synthetic_buffer(100_000, info.obs_dim, info.action_dim, 256)
    rows = []
    for algo in algos:
        variants = {"cpu": ("cpu", False)}
        if device != "cpu":
            variants.update({device: (device, False), f"{device}+bf16": (device, True)})
        steps_of = {}
        for name, (dev, bf16) in variants.items():
            torch.manual_seed(0)
            cfg = dataclasses.replace(TrainConfig(algo=algo), device=dev).validate()
            agent = make_agent(cfg, spec.to(dev), info.obs_dim)
            update = make_update(agent, bf16=bf16)
            count = [0]

            def step(agent=agent, update=update, count=count):
                actor = count[0] % agent.actor_every == 0
                update(rb.sample(), actor)
                if actor:
                    agent.updater.step()
                count[0] += 1

            for _ in range(warmup):
                step()
            _sync(dev)
            steps_of[name] = (step, dev)
        speeds = {name: [] for name in variants}
        for _ in range(blocks):  # alternating blocks: drift hits every variant alike
            for name, (step, dev) in steps_of.items():
                _sync(dev)
                tic = time.perf_counter()
                for _ in range(steps):
                    step()
                _sync(dev)
                speeds[name].append(steps / (time.perf_counter() - tic))
        base = statistics.median(speeds["cpu"])
        for name, values in speeds.items():
            median = statistics.median(values)
            rows.append(f"| {algo} | {name} | {median:.1f} ({', '.join(f'{v:.1f}' for v in values)}) | {median / base:.2f} |")
    return rows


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
    args = parser.parse_args()
    if args.smoke:
        args.n, args.k, args.steps, args.blocks, args.warmup = 5_000, 16, 2, 1, 1
        device = "cpu"
    else:
        if not torch.cuda.is_available():
            raise SystemExit("No CUDA device: run with --smoke on a CPU machine.")
        device = "cuda"
    gpu = torch.cuda.get_device_name() if device == "cuda" else "none"
    print(f"# {platform.machine()}, torch {torch.__version__}, GPU: {gpu}, CPU threads {torch.get_num_threads()}")
    print(f"\n## k-means: {args.n} x {args.d} points, k={args.k}, our defaults (k-means++ start, 20 + 20 Lloyd iterations)\n")
    print("| fit | seconds | × sklearn | inertia | vs sklearn |\n|---|---|---|---|---|")
    print("\n".join(kmeans_rows(args.n, args.d, args.k, device)))
    print("\n## training updates per second (hopper shapes, batch 256, the grid's settings)\n")
    print("| algorithm | where | updates/s (median of blocks) | × cpu |\n|---|---|---|---|")
    print("\n".join(train_rows(args.algos, device, args.steps, args.blocks, args.warmup)))


if __name__ == "__main__":
    main()
