"""Pure tensor maths of DUQ, shared by the transform, the k-means, the tests and the benchmarks.

One definition of each formula lives here:

* :func:`standardization_stats` / :func:`standardize` — the z-score of step 1;
* :func:`augment_centers` / :func:`nearest_center` — the Voronoi assignment of
  Eq. (4), :math:`\\arg\\min_i \\|x - c_i\\|^2`;
* :func:`counts_to_weights` — the sigmoid shaping of the counts :math:`|R_i|`
  (Eq. 6) into :math:`W_i \\in (0, 1)` (in float32 the largest round to 1).
"""
from __future__ import annotations

import math
from typing import Iterator, Sequence

import torch

__all__ = [
    "augment_centers",
    "counts_to_weights",
    "iter_chunks",
    "nearest_center",
    "standardization_stats",
    "standardize",
]

# Rows per chunk of the distance matrix: chunk × n_clusters floats should stay
# near the L2 cache, where the block-max reduction runs at memory speed.
_DISTANCE_FLOATS_PER_CHUNK = 1 << 20
# Width of a block in the two-level argmax (see nearest_center).
_BLOCK = 32


def iter_chunks(n: int, chunk_size: int) -> Iterator[slice]:
    """Yields consecutive slices of ``range(n)`` of at most ``chunk_size`` items.

    Examples:
        >>> list(iter_chunks(5, 2))
        [slice(0, 2, None), slice(2, 4, None), slice(4, 5, None)]
    """
    for start in range(0, n, chunk_size):
        yield slice(start, min(start + chunk_size, n))


def standardization_stats(
    x: torch.Tensor, *, eps: float = 1e-6, chunk_size: int = 1 << 18
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Mean and standard deviation of each column of ``x``, for a z-score.

    Sums are accumulated in float64 over chunks, so a memory-mapped ``x`` of
    millions of rows is read once and never copied whole. Columns whose standard
    deviation is below ``eps`` get a scale of 1, so that a constant state
    dimension maps to 0 instead of to NaN.

    .. math::
        \mu_j = \frac{1}{N}\sum_n x_{nj}, \qquad
        \sigma_j = \sqrt{\frac{1}{N}\sum_n (x_{nj} - \mu_j)^2}

    Args:
        x (Tensor): ``[N, D]`` data, any real dtype.

    Keyword Args:
        eps (float, optional): smallest standard deviation kept as is. Default: ``1e-6``.
        chunk_size (int, optional): rows read at a time. Default: ``262144``.

    Returns:
        ``(loc, scale)``, two float32 tensors of shape ``[D]``.

    Examples:
        >>> loc, scale = standardization_stats(torch.tensor([[0.0, 5.0], [2.0, 5.0]]))
        >>> loc, scale
        (tensor([1., 5.]), tensor([1., 1.]))
    """
    if x.dim() != 2:
        raise ValueError(
            f"standardization_stats takes [N, D] points, got shape {tuple(x.shape)}; one feature is "
            "x.unsqueeze(1), a batch of several dims x.reshape(-1, x.shape[-1])."
        )
    n = x.shape[0]
    if n == 0:
        raise ValueError(f"No rows to standardise (shape {tuple(x.shape)}): a mean and a spread need data.")
    total = torch.zeros(x.shape[-1], dtype=torch.float64, device=x.device)
    for sl in iter_chunks(n, chunk_size):
        total += x[sl].to(torch.float64).sum(0)
    mean = total / n
    sq = torch.zeros_like(total)
    for sl in iter_chunks(n, chunk_size):
        sq += (x[sl].to(torch.float64) - mean).square().sum(0)
    std = (sq / n).sqrt()
    std = torch.where(std < eps, torch.ones_like(std), std)
    return mean.float(), std.float()


def standardize(x: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Returns ``(x - loc) / scale`` in float32. Float64 ``x`` is centred in float64 and rounded
    after: rounding first would merge states float32 cannot tell apart far from the origin.
    ``loc`` from :func:`standardization_stats` is the mean rounded to float32, so for data whose
    mean is over ~1e5 of their spread the result's mean is off 0 by that rounding over
    ``scale`` (states stay apart, and k-means centres its points again before it measures).

    Examples:
        >>> standardize(torch.tensor([[3.0]]), torch.tensor([1.0]), torch.tensor([2.0]))
        tensor([[1.]])
    """
    if x.dtype == torch.float64:
        return ((x - loc.to(torch.float64)) / scale.to(torch.float64)).to(torch.float32)
    return (x.to(torch.float32) - loc.to(torch.float32)) / scale.to(torch.float32)


def augment_centers(centers: torch.Tensor) -> torch.Tensor:
    r"""Packs centroids into one ``[D + 1, K]`` matrix for :func:`nearest_center`.

    Since :math:`\|x - c\|^2 = \|x\|^2 - 2\,(x \cdot c - \tfrac12\|c\|^2)`, the
    nearest centroid maximises :math:`x \cdot c - \tfrac12\|c\|^2`; the last row
    holds :math:`-\tfrac12\|c\|^2` so that one ``addmm`` gives every score. The matrix
    is float32 whatever the centroids' dtype (:func:`nearest_center` scores float32
    points: centre or standardise float64 ones first).

    Examples:
        >>> augment_centers(torch.tensor([[1.0, 2.0]]))
        tensor([[ 1.0000],
                [ 2.0000],
                [-2.5000]])
    """
    c = centers.to(torch.float32)
    half_sq = -0.5 * c.square().sum(1, keepdim=True)
    return torch.cat([c, half_sq], 1).T.contiguous()


def _version_of(t: torch.Tensor) -> int | None:
    # a tensor's in-place write counter; an inference tensor keeps none (None: unknown)
    return None if t.is_inference() else t._version


def _rows_per_chunk(k: int) -> int:
    # rows of a [rows, k] score block that stay near the L2 cache
    return max(256, _DISTANCE_FLOATS_PER_CHUNK // k)


def _block_of(k: int) -> int:
    # the two-level max (and the k-means' centre groups) use blocks of _BLOCK
    # centres when k splits into at least four of them; else one block of k
    return _BLOCK if (k % _BLOCK == 0 and k >= 4 * _BLOCK) else k


def _argmax_two_level(scores: torch.Tensor) -> torch.Tensor:
    # torch's argmax over a long row is several times slower than the matmul that
    # made the row; the max over short contiguous blocks vectorises well, so we
    # find the winning block first, then the winner inside it. Ties break to the
    # lowest index in both levels, as a flat argmax would.
    n, k = scores.shape
    if _block_of(k) == k:
        return scores.argmax(1)
    blocks = scores.view(n, k // _BLOCK, _BLOCK)
    block = blocks.amax(2).argmax(1)
    inner = blocks[torch.arange(n, device=scores.device), block].argmax(1)
    return block * _BLOCK + inner


def nearest_center(
    x: torch.Tensor,
    centers_aug: torch.Tensor,
    *,
    chunk_size: int | None = None,
    return_distances: bool = False,
):
    r"""Index of the nearest centroid of each row of ``x`` (the Voronoi region, Eq. 4).

    .. math::
        i(x) = \arg\min_i \|x - c_i\|^2

    Args:
        x (Tensor): ``[N, D]`` float32 points (already standardised if the
            centroids were fitted on standardised data). Rows must be finite:
            a row holding NaN is labelled 0 without error (its distance is NaN),
            since checking every call would cost a device sync; the DUQ
            transform and :meth:`KMeans.predict` refuse such rows first.
        centers_aug (Tensor): ``[D + 1, K]`` from :func:`augment_centers`.

    Keyword Args:
        chunk_size (int, optional): rows scored at a time; defaults to a size
            that keeps the ``chunk × K`` score block near the L2 cache.
        return_distances (bool, optional): also return the squared distance to
            the nearest centroid. Default: ``False``.

    Returns:
        a long tensor ``[N]`` of indices, and the ``[N]`` float32 squared
        distances when ``return_distances=True``.

    Examples:
        >>> centers = torch.tensor([[0.0, 0.0], [10.0, 0.0]])
        >>> x = torch.tensor([[1.0, 1.0], [9.0, -1.0], [4.0, 0.0]])
        >>> nearest_center(x, augment_centers(centers), return_distances=True)
        (tensor([0, 1, 0]), tensor([ 2.,  2., 16.]))
    """
    if x.dim() != 2 or centers_aug.dim() != 2:
        raise ValueError(
            f"nearest_center takes [N, D] points and [D + 1, K] augmented centroids, got shapes "
            f"{tuple(x.shape)} and {tuple(centers_aug.shape)}; a single point is x.unsqueeze(0)."
        )
    if x.shape[-1] + 1 != centers_aug.shape[0]:
        raise ValueError(
            f"Points have {x.shape[-1]} features but the centroids have "
            f"{centers_aug.shape[0] - 1}; pass points of the dimension the centroids were fitted on."
        )
    if x.dtype != centers_aug.dtype:
        raise TypeError(
            f"Points are {x.dtype} but the centroids {centers_aug.dtype}: cast one to the other's dtype "
            "(float32 points, centred or standardised first if they lie far from the origin)."
        )
    n, k = x.shape[0], centers_aug.shape[1]
    if k == 0:
        raise ValueError("nearest_center got no centroids (a [D + 1, 0] matrix): fit at least one cluster.")
    if chunk_size is None:
        chunk_size = _rows_per_chunk(k)
    elif not isinstance(chunk_size, int) or isinstance(chunk_size, bool) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int (rows scored at a time), got {chunk_size!r}.")
    weight, bias = centers_aug[:-1], centers_aug[-1]
    labels = torch.empty(n, dtype=torch.long, device=x.device)
    dist = torch.empty(n, dtype=torch.float32, device=x.device) if return_distances else None
    for sl in iter_chunks(n, chunk_size):
        xc = x[sl]
        scores = torch.addmm(bias, xc, weight)
        labels[sl] = _argmax_two_level(scores)
        if dist is not None:
            # the difference itself, not |x|^2 - 2 score, which cancels badly
            # for points far from the origin
            dist[sl] = (xc - weight.T[labels[sl]]).square().sum(1)
    if return_distances:
        return labels, dist
    return labels


def counts_to_weights(
    counts: torch.Tensor, sigmoid_range: Sequence[float] = (-10.0, 25.0), *, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    r"""Shapes per-cluster counts :math:`|R_i|` into DUQ weights in :math:`(0, 1)`.

    The counts are mapped linearly onto the sigmoid's input range
    :math:`[\text{low}, \text{high}]`, then squashed:

    .. math::
        x_i = \text{low} + \frac{c_i - c_{\min}}{c_{\max} - c_{\min}}\,(\text{high} - \text{low}),
        \qquad W_i = \frac{1}{1 + e^{-x_i}}

    When every count is equal (:math:`c_{\max} = c_{\min}`) every region is as
    well known as any other, and every :math:`W_i = 1`.

    Args:
        counts (Tensor): ``[K]`` counts (any numeric dtype): finite, non-negative.
        sigmoid_range (pair of float, optional): ``(low, high)``, ``low < high``.
            Default: ``(-10.0, 25.0)``, the paper's Table 2.

    Keyword Args:
        dtype (torch.dtype, optional): the weights' floating dtype (computed in float64, then
            rounded to it; in float32 the largest weights at the paper's range round to 1).
            Default: ``torch.float32``.

    Returns:
        a tensor ``[K]`` of ``dtype``.

    Raises:
        ValueError: ``counts`` is not one-dimensional and non-empty, or holds a NaN, an
            infinity or a negative number (a count of states is none of these).

    Examples:
        >>> counts_to_weights(torch.tensor([0, 50, 100]), (-2.0, 2.0))
        tensor([0.1192, 0.5000, 0.8808])
        >>> counts_to_weights(torch.tensor([7, 7]))
        tensor([1., 1.])
    """
    low, high = _check_range(sigmoid_range)
    if not isinstance(counts, torch.Tensor) or counts.ndim != 1 or counts.numel() == 0:
        got = tuple(counts.shape) if isinstance(counts, torch.Tensor) else type(counts).__name__
        raise ValueError(f"counts must be a non-empty 1-D tensor [K] of per-cluster counts, got {got}.")
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"dtype must be a floating torch dtype (weights lie in (0, 1)), got {dtype!r}.")
    c = counts.to(torch.float64)
    if not torch.isfinite(c).all() or (c < 0).any():
        raise ValueError(
            f"counts must be finite and non-negative (states per cluster), got min {c.min().item()!r}, "
            f"max {c.max().item()!r}; pass the counts of a k-means fit, e.g. torch.bincount(labels)."
        )
    c_min, c_max = c.min(), c.max()
    if c_max == c_min:
        return torch.ones_like(c, dtype=dtype)
    x = low + (c - c_min) / (c_max - c_min) * (high - low)
    return torch.sigmoid(x).to(dtype)


def _check_range(sigmoid_range: Sequence[float]) -> tuple[float, float]:
    if isinstance(sigmoid_range, (str, bytes)):
        raise ValueError(f"sigmoid_range must be a pair (low, high) of numbers, got {sigmoid_range!r}.")
    try:
        low, high = (float(v) for v in sigmoid_range)
    except (TypeError, ValueError):
        raise ValueError(
            f"sigmoid_range must be a pair (low, high) of numbers, got {sigmoid_range!r}."
        ) from None
    if not (math.isfinite(low) and math.isfinite(high)) or low >= high:
        raise ValueError(
            f"sigmoid_range must satisfy low < high with finite values, got {sigmoid_range!r}; "
            "the paper uses (-10.0, 25.0)."
        )
    return low, high
