"""Fit time and inertia of DUQ's k-means against scikit-learn, side by side in one process.

    python benchmarks/bench_kmeans.py                     # 1M x 17, k=1024 (the issue's setup)
    python benchmarks/bench_kmeans.py --n 200000 --threads 1
    python benchmarks/bench_kmeans.py --dataset halfcheetah-medium   # real states

Baselines: scikit-learn ``KMeans(n_clusters=k)`` with its defaults (greedy
k-means++ on all points, Lloyd to tol=1e-4: the paper's setup) and
``MiniBatchKMeans(n_clusters=k)``. Ours: ``DUQTransform.fit`` (the whole fit:
standardisation, k-means, counts, weights) with its defaults (at most 20 Lloyd
iterations on a subsample, then 20 on all points), and with ``max_iter=300``,
which runs to scikit-learn's tolerance. Every line prints seconds, inertia relative to scikit-learn's
KMeans, and the speed-up over it; every fit's inertia is its centres scored by one function
(:func:`_inertia`), not each library's own figure. ``--weights`` also compares what DUQ makes of each fit: every
state's weight W(s) at the paper's range (-10, 25), against the reference fit (scikit-learn's KMeans,
or ``max_iter=300`` with ``--skip-sklearn``), beside a second seed of our defaults, which
measures how far two equally good fits differ anyway. Both libraries get the same thread count
(torch.set_num_threads and threadpoolctl), and the data are standardised once
up front, so every method clusters the same points.
"""
from __future__ import annotations

import argparse
import time

import torch

from provenance import provenance


def synthetic_states(n: int, d: int, seed: int) -> torch.Tensor:
    # Anisotropic blobs of very different sizes, like MuJoCo states: a few
    # dense modes and a long tail of rarely visited regions.
    g = torch.Generator().manual_seed(seed)
    modes = 400
    means = torch.randn(modes, d, generator=g) * 3.0
    scales = torch.rand(modes, d, generator=g) * 1.5 + 0.2
    with torch.random.fork_rng():  # Dirichlet draws from the global generator: seed it too
        torch.manual_seed(seed)
        weights = torch.distributions.Dirichlet(torch.full((modes,), 0.3)).sample()
    which = torch.multinomial(weights, n, replacement=True, generator=g)
    x = means[which] + torch.randn(n, d, generator=g) * scales[which]
    return ((x - x.mean(0)) / x.std(0)).float()


def dataset_provenance(name: str, metadata: dict) -> str:
    """Which file the states came from and how it was made, as a run records it (the same
    name makes other files on other machines).

    Examples:
        >>> dataset_provenance("hopper-medium", {"path": "/d/hopper-medium.hdf5", "policy_sha256": "9bb5fa877d79ab",
        ...                                      "seed": 0, "generator_version": 2, "cpu": "AMD EPYC"})
        'hopper-medium (/d/hopper-medium.hdf5, policy 9bb5fa877d79, seed 0, generator v2, made on AMD EPYC)'
    """
    parts = [str(metadata.get("path", "path not recorded"))]
    if "policy_sha256" in metadata:
        parts.append(f"policy {str(metadata['policy_sha256'])[:12]}")
    parts += [f"seed {metadata['seed']}"] if "seed" in metadata else []
    parts += [f"generator v{metadata['generator_version']}"] if "generator_version" in metadata else []
    parts.append(f"made on {metadata['cpu']}" if metadata.get("cpu") else "CPU not recorded")
    return f"{name} ({', '.join(parts)})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1_000_000)
    parser.add_argument("--d", type=int, default=17)
    parser.add_argument("--k", type=int, default=1024)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--dataset", default=None, help="use the states of this dataset instead")
    parser.add_argument("--skip-sklearn", action="store_true", help="only our runs (no ratio)")
    parser.add_argument("--weights", action="store_true", help="compare the fits' per-state DUQ weights")
    args = parser.parse_args()

    from threadpoolctl import threadpool_limits
    from sklearn.cluster import KMeans as SkKMeans, MiniBatchKMeans

    from torchrl_duq import DUQTransform

    torch.set_num_threads(args.threads)
    source = "synthetic (seed 0)"
    if args.dataset:
        from torchrl_duq.data import load_dataset

        rb = load_dataset(args.dataset)
        states = rb.storage[:]["observation"].float()
        states = (states - states.mean(0)) / states.std(0).clamp_min(1e-6)
        source = dataset_provenance(args.dataset, getattr(rb, "metadata", None) or {})
    else:
        states = synthetic_states(args.n, args.d, seed=0)
    print(provenance())
    print(f"data: {tuple(states.shape)} {source}, k={args.k}, threads={args.threads}")
    rows = []

    weights = {}

    def record(name, seconds, centers, extra="", cpu=None, compare_weights=True):
        centers = torch.as_tensor(centers, dtype=torch.float32)
        inertia = _inertia(states, centers)  # every fit scored alike, after its clock stopped
        rows.append((name, seconds, inertia, extra))
        cpu_s = f" (CPU {cpu:.2f} s)" if cpu is not None else ""
        print(f"{name:38s} {seconds:8.2f} s{cpu_s}  inertia {inertia:.6g} {extra}", flush=True)
        if args.weights and compare_weights:
            weights[name] = _state_weights(states, centers, args.k)

    runs = [
        ("DUQTransform.fit (torch, defaults)", {}, 0),  # max_iter=20 per stage
        ("DUQTransform.fit (torch, max_iter=300)", {"max_iter": 300}, 0),  # to scikit-learn's tol
    ]
    if args.weights:
        runs.append(("DUQTransform.fit (defaults, seed 1)", {}, 1))
    def ours(label, kwargs, seed, compare_weights=True):
        t0, c0 = time.perf_counter(), time.process_time()
        duq = DUQTransform(n_clusters=args.k, normalize=False, seed=seed, kmeans_kwargs=kwargs).fit(states)
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        record(label, seconds, duq.cluster_centers_, f"n_iter={int(duq.n_iter_)}", cpu=cpu,
               compare_weights=compare_weights)

    for label, kwargs, seed in runs:
        ours(label, kwargs, seed)

    if not args.skip_sklearn:
        x = states.numpy()
        with threadpool_limits(args.threads):
            t0, c0 = time.perf_counter(), time.process_time()
            mb = MiniBatchKMeans(n_clusters=args.k, random_state=0).fit(x)
            seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
            record("sklearn MiniBatchKMeans (defaults)", seconds, mb.cluster_centers_, "", cpu=cpu)
            t0, c0 = time.perf_counter(), time.process_time()
            sk = SkKMeans(n_clusters=args.k, random_state=0).fit(x)
            seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
            record("sklearn KMeans (defaults)", seconds, sk.cluster_centers_, f"n_iter={sk.n_iter_}", cpu=cpu)
        base_t, base_i = rows[-1][1], rows[-1][2]
        # ours once more after scikit-learn's long fit: the load may have moved meanwhile
        ours("DUQTransform.fit (defaults, after)", {}, 0, compare_weights=False)
        print("\nmethod                                 speed-up vs sklearn KMeans   inertia vs sklearn KMeans")
        for name, seconds, inertia, _ in rows:
            print(f"{name:38s} {base_t / seconds:8.1f}x                   {100 * (inertia / base_i - 1):+.2f}%")
    if weights:
        ref_name = "sklearn KMeans (defaults)" if not args.skip_sklearn else "DUQTransform.fit (torch, max_iter=300)"
        ref = weights[ref_name]
        print(f"\nper-state DUQ weight W(s), range (-10, 25), against {ref_name}:")
        print("method                                 mean W(s)   mean |W - W_ref|   states |W - W_ref| > 0.1")
        for name, w in weights.items():
            diff = (w - ref).abs()
            print(f"{name:38s} {float(w.mean()):9.4f}   {float(diff.mean()):16.4f}   {100 * float((diff > 0.1).double().mean()):22.2f}%")


def _state_weights(states: torch.Tensor, centers: torch.Tensor, k: int) -> torch.Tensor:
    # each state's W: the weight of its region, from the region counts of these centres
    from torchrl_duq.functional import augment_centers, counts_to_weights, nearest_center

    labels = nearest_center(states, augment_centers(centers))
    counts = torch.bincount(labels, minlength=k)
    return counts_to_weights(counts, (-10.0, 25.0)).double()[labels]


def _inertia(states: torch.Tensor, centers: torch.Tensor) -> float:
    """The sum over ``states`` of the squared distance to the nearest of ``centers``: each point's
    nearest centre found in float32, its distance to it taken in float64 (the float32 scores
    ``|x|^2 - 2 x.c + |c|^2`` lose digits to cancellation). One function for every fit, since the
    libraries' own figures differ (MiniBatchKMeans' ``inertia_`` is that of its last batch).

    Examples:
        >>> _inertia(torch.tensor([[1.0, 1.0], [9.0, -1.0], [4.0, 0.0]]), torch.tensor([[0.0, 0.0], [10.0, 0.0]]))
        20.0
    """
    from torchrl_duq.functional import augment_centers, nearest_center

    centers = torch.as_tensor(centers, dtype=torch.float32)
    labels = nearest_center(states, augment_centers(centers))
    centers64 = centers.double()
    return float(sum((x.double() - centers64[i]).square().sum()  # in chunks of 65,536 points
                     for x, i in zip(states.split(1 << 16), labels.split(1 << 16))))


if __name__ == "__main__":
    main()
