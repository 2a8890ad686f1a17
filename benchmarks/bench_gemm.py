"""fp32 matrix products at the training's shapes: torch's default CPU path vs oneDNN, side by side.

torch sends a dense fp32 ``linear``/``matmul`` on the CPU to its BLAS (MKL in the PyPI CPU
build). MKL picks its kernels by processor: on an AMD EPYC it ran at well under what oneDNN
(torch's ``mkldnn`` backend, the library its convolutions use) reaches on the same core.
This script times both on the shapes CQL's and BCQ's updates spend their time on:
``rows x 256`` activations through a 256x256 layer, for CQL's 256 states x 30 actions (7,680
rows) and BCQ's 256 x 100 (25,600 rows), forward (``x @ W.T + b``) and the two backward
products (``dY @ W`` and ``dY.T @ X``).

oneDNN is reached through ``torch.utils.mkldnn`` (``to_mkldnn`` on both operands each call,
its conversions timed too); it has no autograd, so this measures what a custom autograd
function around it could gain, not a path the training takes. Variants alternate in timed
blocks so that a busy neighbour slows both alike. Both paths compute in fp32: the script stops
if their products differ by more than ``RTOL`` of the largest entry (as a path that rounded its
operands to bf16 would).

    python benchmarks/bench_gemm.py --threads 1
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from provenance import provenance


def _onednn_linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None = None) -> torch.Tensor:
    return torch._C._nn.mkldnn_linear(x.to_mkldnn(), w.to_mkldnn(), b.to_mkldnn() if b is not None else None).to_dense()


#: the largest |default - oneDNN| allowed, relative to the largest |entry| of the default's product.
#: At these shapes (a scratch check, not kept) fp32 products differ by ~1e-6 of it (another
#: summation order), products of bf16-rounded operands by ~2e-3.
RTOL = 1e-4


def difference(default: torch.Tensor, onednn: torch.Tensor, what: str = "the product") -> float:
    """The largest ``|default - onednn|``; stops the script if it exceeds ``RTOL`` of ``default``'s largest entry.

    Examples:
        >>> difference(torch.tensor([100.0, -2.0]), torch.tensor([100.001, -2.0]))  # doctest: +ELLIPSIS
        0.00099...
        >>> difference(torch.tensor([100.0, -2.0]), torch.tensor([100.1, -2.0]), "forward")
        Traceback (most recent call last):
        ...
        SystemExit: forward: oneDNN's fp32 result differs from the default's by 0.1, more than 0.0001 of its largest entry (100): not the same arithmetic
    """
    diff = float((default - onednn).abs().max())
    scale = float(default.abs().max())
    if not diff <= RTOL * scale:
        raise SystemExit(f"{what}: oneDNN's fp32 result differs from the default's by {diff:.2g}, more than {RTOL:g} "
                         f"of its largest entry ({scale:.3g}): not the same arithmetic")
    return diff


def products(rows: int, width: int = 256):
    """``{name: (default, onednn)}``: the three products of one linear layer, each both ways."""
    g = torch.Generator().manual_seed(0)
    x, dy = torch.randn(rows, width, generator=g), torch.randn(rows, width, generator=g)
    w, b = torch.randn(width, width, generator=g), torch.randn(width, generator=g)
    return {
        "forward x @ W.T + b": (lambda: torch.nn.functional.linear(x, w, b), lambda: _onednn_linear(x, w, b)),
        "grad input dY @ W": (lambda: dy @ w, lambda: _onednn_linear(dy, w.t().contiguous())),
        "grad weight dY.T @ X": (lambda: dy.t() @ x, lambda: _onednn_linear(dy.t().contiguous(), x.t().contiguous())),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--blocks", type=int, default=5)
    parser.add_argument("--reps", type=int, default=5, help="products per timed block")
    parser.add_argument("--rows", type=int, nargs="+", default=[7680, 25600])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(provenance())
    print(f"threads={args.threads}, torch {torch.__version__}, BLAS: "
          f"{'MKL' if torch.backends.mkl.is_available() else 'not MKL'}, oneDNN available: {torch.backends.mkldnn.is_available()}")
    print(f"{'rows':>6}  {'product':<22} {'default GFLOP/s':>16} {'oneDNN GFLOP/s':>15} {'oneDNN / default':>17}  max |diff|")
    for rows in args.rows:
        flop = 2 * rows * 256 * 256
        for name, (default, onednn) in products(rows).items():
            diff = difference(default(), onednn(), f"{rows} rows, {name}")
            times = {"default": [], "onednn": []}
            for block in range(args.blocks + 1):  # block 0 warms up
                for variant, fn in (("default", default), ("onednn", onednn)):
                    tic = time.perf_counter()
                    for _ in range(args.reps):
                        fn()
                    if block:
                        times[variant].append((time.perf_counter() - tic) / args.reps)
            speed = {k: flop / statistics.median(v) / 1e9 for k, v in times.items()}
            print(f"{rows:>6}  {name:<22} {speed['default']:>16.1f} {speed['onednn']:>15.1f} "
                  f"{speed['onednn'] / speed['default']:>16.2f}x  {diff:.1e}")


if __name__ == "__main__":
    main()
