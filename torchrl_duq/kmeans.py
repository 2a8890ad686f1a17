"""k-means in torch (k-means++ start, Lloyd or mini-batch), CPU and CUDA, with scikit-learn's conventions.

:class:`KMeans` follows :class:`sklearn.cluster.KMeans`: the constructor stores
parameters, :meth:`KMeans.fit` returns ``self``, fitted attributes end in an
underscore. It is not a drop-in estimator: one run (no ``n_init``), ``seed`` for
``random_state``, ``init`` of ``"k-means++"`` or an array only, no ``y`` or
``sample_weight`` in ``fit``, no ``transform``/``score``/``get_params`` (so no
``sklearn.base.clone`` or ``Pipeline``), and torch tensors out for numpy in.
:func:`fit_centers` is the one entry point the DUQ transform uses;
it also runs scikit-learn's estimators (the paper's choice) or any estimator
with ``fit`` and ``cluster_centers_``.
"""
from __future__ import annotations

import inspect

import math
import numbers
import warnings
from typing import Any

import numpy as np
import torch

from torchrl_duq.exceptions import DegenerateFitWarning, NotFittedError
from torchrl_duq.functional import (
    _block_of,
    _rows_per_chunk,
    _version_of,
    augment_centers,
    iter_chunks,
    nearest_center,
    standardization_stats,
)

__all__ = ["KMeans", "fit_centers", "kmeans_plusplus"]

# Above this many bytes the data are not copied to float32 on the device at
# once but read chunk by chunk on every pass (a memory-mapped dataset stays on disk).
_IN_MEMORY_BYTES = 4 << 30
_READ_CHUNK = 1 << 17
# Above this fraction of points whose bounds overlap, one full scoring pass is
# cheaper than gathering and re-scoring them one group at a time (measured).
_FULL_PASS_FRACTION = 0.25


def _as_tensor(x: Any) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(x)
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"Expected a tensor or numpy array of points, got {type(x).__name__}.")
    if x.ndim != 2 or x.shape[1] == 0:
        hint = " (one feature per point: x.reshape(-1, 1); a single point: x.reshape(1, -1))" if x.ndim == 1 else ""
        raise ValueError(f"Expected points of shape [N, D] with D >= 1 features, got shape {tuple(x.shape)}{hint}.")
    if x.dtype == torch.bool or x.is_complex():
        raise TypeError(f"Expected real-valued points, got dtype {x.dtype}.")
    return x.detach()  # (clustering is not differentiated through)


def check_finite(x: torch.Tensor, what: str = "points") -> None:
    """Raises a ``ValueError`` naming how many rows of ``x`` hold NaN or inf."""
    if not x.dtype.is_floating_point:
        return
    bad = 0
    first = None
    for sl in iter_chunks(x.shape[0], _READ_CHUNK):
        rows = ~torch.isfinite(x[sl]).all(1)
        n_bad = int(rows.sum())
        if n_bad and first is None:
            first = sl.start + int(rows.nonzero()[0, 0])
        bad += n_bad
    if bad:
        raise ValueError(
            f"{bad} of {x.shape[0]} {what} contain NaN or inf (first at row {first}); "
            "drop or repair those rows (transitions) first."
        )


def _balanced_blocks(centers: torch.Tensor, block: int) -> torch.Tensor:
    """A permutation of the centres that puts near centres in the same block of ``block``.

    Recursive bisection along the principal axis: balanced and spatially coherent
    groups, which is what the per-group bounds of :meth:`KMeans._lloyd` need.
    """
    def split(idx: torch.Tensor) -> list[torch.Tensor]:
        if idx.numel() <= block:
            return [idx]
        pts = centers[idx] - centers[idx].mean(0)
        axis = torch.linalg.svd(pts, full_matrices=False).Vh[0]
        order = idx[(pts @ axis).argsort()]
        half = (idx.numel() // block + 1) // 2 * block
        return split(order[:half]) + split(order[half:])

    return torch.cat(split(torch.arange(centers.shape[0], device=centers.device)))


def _score_groups(x: torch.Tensor, centers: torch.Tensor, group: int):
    """Nearest centre, its distance, and a lower bound on the distance to each group.

    Centres are taken in consecutive groups of ``group``. For every group but
    the point's own, the bound is the distance to the group's nearest centre;
    for its own group, to the runner-up inside it.
    """
    aug = augment_centers(centers)
    weight, bias = aug[:-1], aug[-1]
    n, k = x.shape[0], centers.shape[0]
    n_groups = k // group
    labels = torch.empty(n, dtype=torch.long, device=x.device)
    upper = torch.empty(n, dtype=torch.float32, device=x.device)
    lower = torch.empty(n, n_groups, dtype=torch.float32, device=x.device)
    for sl in iter_chunks(n, _rows_per_chunk(k)):
        xc = x[sl]
        rows = torch.arange(xc.shape[0], device=x.device)
        scores = torch.addmm(bias, xc, weight).view(-1, n_groups, group)
        group_best = scores.amax(2)
        best, g = group_best.max(1)
        own = scores[rows, g]
        inner = own.argmax(1)
        own[rows, inner] = -torch.inf
        group_best[rows, g] = own.amax(1)
        x_sq = xc.square().sum(1)
        labels[sl] = g * group + inner
        upper[sl] = (x_sq - 2.0 * best).clamp_min_(0.0).sqrt_()
        lower[sl] = (x_sq[:, None] - 2.0 * group_best).clamp_min_(0.0).sqrt_()
    return labels, upper, lower


def _rescore_local(x, centers, group, labels, upper, lower, points):
    """Yinyang's local filter: re-scores ``points`` against the groups their bounds do not rule out.

    ``upper[points]`` must be exact. A group whose lower bound is at least the
    point's distance to its own centre cannot hold a nearer centre, so only the
    point's own group and the groups with a lower bound below it are scored.
    Updates ``labels``, ``upper`` and ``lower`` in place.
    """
    n_groups = centers.shape[0] // group
    u = upper[points]
    own = labels[points] // group
    mask = lower[points] < u[:, None]
    mask[torch.arange(points.numel(), device=x.device), own] = True
    pair_group, pair_point = mask.T.nonzero(as_tuple=True)  # sorted by group
    sizes = torch.bincount(pair_group, minlength=n_groups).tolist()
    best_d = torch.empty(pair_point.numel(), device=x.device)
    best_i = torch.empty(pair_point.numel(), dtype=torch.long, device=x.device)
    second_d = torch.empty(pair_point.numel(), device=x.device)
    aug = augment_centers(centers)
    xs = x[points]
    xs_sq = xs.square().sum(1)
    start = 0
    for g, size in enumerate(sizes):
        if not size:
            continue
        sl = slice(start, start + size)
        start += size
        cols = slice(g * group, (g + 1) * group)
        scores = torch.addmm(aug[-1, cols], xs[pair_point[sl]], aug[:-1, cols])
        best, index = scores.max(1)
        scores[torch.arange(size, device=x.device), index] = -torch.inf
        x_sq = xs_sq[pair_point[sl]]
        best_d[sl] = (x_sq - 2.0 * best).clamp_min_(0.0).sqrt_()
        second_d[sl] = (x_sq - 2.0 * scores.amax(1)).clamp_min_(0.0).sqrt_()
        best_i[sl] = index + g * group
    new_u = torch.full_like(u, torch.inf).scatter_reduce_(0, pair_point, best_d, "amin")
    winner = best_d == new_u[pair_point]
    # The lowest-numbered winning centre, for a deterministic tie-break.
    big = torch.iinfo(torch.long).max
    new_label = torch.full_like(own, big).scatter_reduce_(
        0, pair_point, torch.where(winner, best_i, big), "amin"
    )
    new_group = new_label // group
    bound = torch.where(pair_group == new_group[pair_point], second_d, best_d)
    rows = points[pair_point]
    labels[points] = new_label
    upper[points] = new_u
    lower[rows, pair_group] = bound


def _relocate(x, centers, empty, dist):
    # scikit-learn's repair: an empty cluster restarts at the point farthest
    # from its centre (here by the upper bound of that distance)
    far = dist.topk(int(empty.sum())).indices
    centers = centers.clone()
    centers[empty] = x[far]
    return centers


def kmeans_plusplus(
    x: torch.Tensor, n_clusters: int, generator: torch.Generator, n_local_trials: int | None = None
) -> torch.Tensor:
    """Greedy k-means++ seeding (Arthur & Vassilvitskii, 2007), as scikit-learn runs it.

    Each new centre is the best of ``n_local_trials`` candidates drawn with
    probability proportional to the squared distance to the nearest centre so
    far, "best" meaning the lowest total potential.

    Args:
        x (Tensor): ``[N, D]`` float32 points on the device to compute on.
        n_clusters (int): how many centres.
        generator (torch.Generator): the source of randomness (on ``x``'s device).
        n_local_trials (int, optional): candidates per centre; scikit-learn's
            ``2 + int(log(n_clusters))`` by default.

    Returns:
        the ``[n_clusters, D]`` centres.

    Examples:
        >>> x = torch.tensor([[0.0], [0.1], [10.0], [10.1]])
        >>> c = kmeans_plusplus(x, 2, torch.Generator().manual_seed(0))
        >>> sorted(round(v) for v in c.flatten().tolist())
        [0, 10]
    """
    n, _ = x.shape
    if not 1 <= n_clusters <= n:
        raise ValueError(f"k-means++ draws n_clusters={n_clusters} centres from {n} points: give 1 to {n} clusters.")
    if n_local_trials is None:
        n_local_trials = 2 + int(math.log(n_clusters))
    x_sq = x.square().sum(1)
    x_t = x.T.contiguous()
    centers = torch.empty(n_clusters, x.shape[1], dtype=x.dtype, device=x.device)
    first = int(torch.randint(n, (1,), generator=generator, device=x.device))
    centers[0] = x[first]
    closest = (x_sq + x_sq[first] - 2.0 * (x @ x[first])).clamp_min_(0.0)
    potential = closest.sum()
    for c in range(1, n_clusters):
        cumulative = torch.cumsum(closest, 0, dtype=torch.float64)
        draws = torch.rand(n_local_trials, generator=generator, device=x.device, dtype=torch.float64)
        candidates = torch.searchsorted(cumulative, draws * potential).clamp_max_(n - 1)
        cx = x[candidates]
        dist = torch.addmm(x_sq[candidates, None], cx, x_t, alpha=-2.0).add_(x_sq).clamp_min_(0.0)
        torch.minimum(dist, closest, out=dist)
        potentials = dist.sum(1)
        best = int(potentials.argmin())
        closest = dist[best]
        potential = potentials[best]
        centers[c] = cx[best]
    return centers


class KMeans:
    """k-means clustering in torch, scikit-learn style, for CPU and CUDA.

    The start is greedy k-means++ on a random subsample of ``init_size``
    points (on a few tens of thousands of points the start is as good as on
    all of them, at a fraction of the cost). ``algorithm="lloyd"`` then runs
    exact Lloyd iterations, first on a subsample of ``coarse_size`` points and
    then on all of them, until the centres move less than ``tol``
    (scikit-learn's criterion: total squared shift relative to the mean
    per-feature variance), with per-group distance bounds (Yinyang k-means) so
    that points that cannot change cluster are not scored again; ``algorithm="minibatch"`` runs Sculley's mini-batch
    updates, reading only ``batch_size`` points at a time, for data that do not
    fit in memory. Lloyd stops, as scikit-learn's does, when the centres move
    less than ``tol`` or when an iteration changes no label (scikit-learn counts
    one iteration more there, the pass that finds the labels unchanged; the
    centres and labels are the same). Either way
    ``labels_`` and ``counts_`` are those of the final centres (the bounds'
    labels are exact; mini-batch ends with a full pass), and agree with
    :meth:`predict`.

    Where it differs from scikit-learn's ``MiniBatchKMeans``: ``tol`` is scaled by
    ``batch_size / N`` (a batch's shift against the dataset's tolerance) and
    defaults to ``1e-4`` (scikit-learn: 0, off); ``max_no_improvement`` counts only
    after a first full epoch; dead centres are restarted once, after that epoch,
    rather than by ``reassignment_ratio``. A cluster that Lloyd leaves empty takes
    the point farthest from its centre by the upper bound (scikit-learn: by the
    exact distance). On CUDA the per-cluster sums use atomic adds, so two fits
    with one seed may differ in the last bits (and a point on a boundary may
    change cluster); on CPU a seed gives the same fit.

    Distances are computed in float32, on points centred on their mean (in float64 first for
    float64 and integer points), as ``x . c - |c|^2 / 2``: a point whose two nearest centres
    are closer in squared distance than about 1e-7 of its squared distance from the mean may
    take the farther one, so structure finer than a few 1e-4 of the data's extent is not
    resolved (scikit-learn's float64 fit is exact there). DUQ's z-scored states are far from
    that; ``labels_`` and :meth:`predict` always agree.

    Args:
        n_clusters (int): number of clusters ``K``.

    Keyword Args:
        init (str or Tensor, optional): ``"k-means++"`` or a ``[K, D]`` tensor of
            starting centres. Default: ``"k-means++"``.
        algorithm (str, optional): ``"lloyd"`` or ``"minibatch"``. Default: ``"lloyd"``.
        max_iter (int, optional): Lloyd iterations, or mini-batch epochs. Default: ``300``.
        tol (float, optional): relative tolerance on the centre shift. Default: ``1e-4``.
        init_size (int, optional): points used by k-means++; default (``None`` or ``0``)
            ``max(20 * n_clusters, 10_000)`` capped at ``N``.
        batch_size (int, optional): mini-batch size. Default: ``4096``.
        max_no_improvement (int, optional): mini-batch early stop after this many
            steps without a better smoothed inertia; ``None`` turns it off (scikit-learn's
            convention). Default: ``10``.
        coarse_size (int, optional): Lloyd first converges on a random subsample
            of this many points, then polishes on all; no subsample when it is at
            least half of ``N``, or when ``init`` gives the centres (Lloyd starts
            from them on all points, ``max_iter`` iterations at most, as in
            scikit-learn). Default: ``64 * n_clusters``.
        seed (int, optional): seed of the run's own generator. Default: ``None``.
        device (str or torch.device, optional): where to compute; by default the
            data's device.
        verbose (bool, optional): print each iteration's progress (Lloyd: the centre shift
            and the points re-scored; mini-batch: the batch's inertia). Default: ``False``.

    Attributes:
        cluster_centers_ (Tensor): ``[K, D]`` centres, float32 (float64 for float64
            and integer points, as in scikit-learn).
        labels_ (Tensor): ``[N]`` index of each fitted point's centre.
        counts_ (Tensor): ``[K]`` points per centre (the Voronoi cell sizes).
        inertia_ (float): sum of squared distances to the nearest centre.
        n_iter_ (int): Lloyd iterations over both stages (subsample, then all
            points; up to ``2 * max_iter`` from a k-means++ start), or mini-batch steps.

    Examples:
        >>> x = torch.cat([torch.randn(100, 2) * 0.1, torch.randn(50, 2) * 0.1 + 5])
        >>> km = KMeans(2, seed=0).fit(x)
        >>> sorted(km.counts_.tolist())
        [50, 100]
        >>> km.predict(torch.tensor([[5.0, 5.0], [0.0, 0.0]])).tolist() == [
        ...     int(km.predict(x[100:101])), int(km.predict(x[:1]))]
        True
    """

    _FITTED = ("cluster_centers_", "labels_", "counts_", "inertia_", "n_iter_")

    def __init__(
        self,
        n_clusters: int = 8,
        *,
        init: str | torch.Tensor = "k-means++",
        algorithm: str = "lloyd",
        max_iter: int = 300,
        tol: float = 1e-4,
        init_size: int | None = None,
        batch_size: int = 4096,
        max_no_improvement: int = 10,
        coarse_size: int | None = None,
        seed: int | None = None,
        device: str | torch.device | None = None,
        verbose: bool = False,
    ):
        # any integer type counts (numpy's too, as in scikit-learn); a bool does not
        def as_int(value):
            integral = isinstance(value, numbers.Integral) and not isinstance(value, bool)
            return int(value) if integral else value

        self.n_clusters = as_int(n_clusters)
        self.init = torch.from_numpy(init) if isinstance(init, np.ndarray) else init
        self.algorithm = algorithm
        self.max_iter = as_int(max_iter)
        self.tol = tol
        self.init_size = as_int(init_size)
        self.batch_size = as_int(batch_size)
        self.max_no_improvement = as_int(max_no_improvement)
        self.coarse_size = as_int(coarse_size)
        self.seed = as_int(seed)
        self.device = device
        self.verbose = verbose

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_clusters={self.n_clusters}, algorithm={self.algorithm!r})"

    def __getattr__(self, name: str):
        # Only reached when normal lookup failed: a fitted attribute before fit.
        if name in KMeans._FITTED:
            raise NotFittedError(
                f"This {type(self).__name__} instance is not fitted yet: call "
                f"fit(points) before using {name}."
            )
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def _check_params(self, n: int, d: int) -> None:
        if not _int_at_least(self.n_clusters, 1):
            raise ValueError(f"n_clusters must be a positive int, got {self.n_clusters!r}.")
        if n == 0:
            raise ValueError("No points to cluster (0 rows): fit needs at least n_clusters points.")
        if self.n_clusters > n:
            raise ValueError(
                f"n_clusters={self.n_clusters} is larger than the number of points ({n}); "
                f"use at most {n} clusters or more data."
            )
        for name in ("max_iter", "batch_size"):
            if not _int_at_least(getattr(self, name), 1):
                raise ValueError(f"{name} must be a positive int, got {getattr(self, name)!r}.")
        if self.init_size is not None and not _int_at_least(self.init_size, 0):
            raise ValueError(f"init_size must be an int >= 0 or None (0 and None: its default), got {self.init_size!r}.")
        if self.coarse_size is not None and not _int_at_least(self.coarse_size, 0):
            raise ValueError(
                f"coarse_size must be an int >= n_clusters or None (its default: 64 per cluster), got {self.coarse_size!r}."
            )
        if self.coarse_size is not None and self.coarse_size < self.n_clusters:
            raise ValueError(
                f"coarse_size={self.coarse_size} is below n_clusters={self.n_clusters}: the first Lloyd "
                "pass needs at least one point per cluster; use coarse_size >= n_clusters (or None: 64 per cluster)."
            )
        if not isinstance(self.tol, numbers.Real) or isinstance(self.tol, bool) or not self.tol >= 0:
            raise ValueError(f"tol must be a number >= 0, got {self.tol!r}.")
        check_seed(self.seed)
        if self.max_no_improvement is not None and not _int_at_least(self.max_no_improvement, 0):
            raise ValueError(f"max_no_improvement must be an int >= 0, or None to turn the check off, "
                             f"got {self.max_no_improvement!r}.")
        if self.algorithm not in ("lloyd", "minibatch"):
            raise ValueError(f"algorithm must be 'lloyd' or 'minibatch', got {self.algorithm!r}.")
        if isinstance(self.init, torch.Tensor):
            if self.init.shape != (self.n_clusters, d):
                raise ValueError(
                    f"init has shape {tuple(self.init.shape)}, expected (n_clusters, D) = "
                    f"{(self.n_clusters, d)}."
                )
            check_finite(self.init, "init centres")
        elif self.init != "k-means++":
            raise ValueError(f"init must be 'k-means++' or a tensor of centres, got {self.init!r}.")

    def _device(self, x: torch.Tensor) -> torch.device:
        return torch.device(self.device) if self.device is not None else x.device

    def _read(self, x: torch.Tensor, index, device) -> torch.Tensor:
        # Raw rows, centred: distances of points far from the origin would
        # otherwise cancel in float32 (the regions do not change).
        return self._centred(x[index], device)

    def _centred(self, rows: torch.Tensor, device) -> torch.Tensor:
        # float64 and integer rows are centred before they are rounded to float32: data far
        # from the origin keep their spread (rounded first, 1e5 +- 1e-3 or 1e8 + 3 collapses)
        if rows.dtype == torch.float64 or not rows.dtype.is_floating_point:
            return (rows.to(device) - self._shift.to(device, torch.float64)).float()
        return rows.to(device=device, dtype=torch.float32) - self._shift

    def fit(self, x) -> "KMeans":
        """Clusters ``x`` (``[N, D]``: a tensor, memory-mapped tensor or array) and returns ``self``."""
        x = _as_tensor(x)
        n, d = x.shape
        x_dtype = x.dtype
        self._check_params(n, d)
        check_finite(x)
        device = self._device(x)
        generator = torch.Generator(device=device)
        generator.manual_seed(self.seed if self.seed is not None else int(torch.randint(2**62, ())))
        shift, spread = standardization_stats(x, eps=0.0)
        self._shift = shift.to(device)
        # scikit-learn's tolerance: relative to the mean per-feature variance
        tol = self.tol * float(spread.square().mean())
        if self.algorithm == "lloyd":
            if n * d * 4 > _IN_MEMORY_BYTES:
                raise MemoryError(
                    f"{n} x {d} points need {n * d * 4 / 2**30:.1f} GiB as float32, more than "
                    "Lloyd's in-memory pass allows; use algorithm='minibatch', which reads "
                    "batch_size points at a time."
                )
            x = self._centred(x, device)
            rows = x.__getitem__
        else:
            raw = x
            rows = lambda index: self._read(raw, index.to(raw.device), device)  # noqa: E731
        k = self.n_clusters
        if isinstance(self.init, torch.Tensor):
            centers = self._centred(self.init.detach(), device)
        else:
            init_size = self.init_size or max(20 * k, 10_000)
            init_size = min(n, max(init_size, k))
            sub = torch.randperm(n, generator=generator, device=device)[:init_size].sort().values
            centers = kmeans_plusplus(rows(sub), k, generator)
        if self.algorithm == "lloyd":
            coarse = self.coarse_size if self.coarse_size is not None else 64 * k
            n_iter = 0
            # given centres are where Lloyd starts, as in scikit-learn: no subsample stage first
            if coarse < n // 2 and not isinstance(self.init, torch.Tensor):
                # Lloyd's early iterations move centres far and need every point
                # scored again; run them on a subsample, then polish on all
                # points, where the bounds let most points skip.
                part = torch.randperm(n, generator=generator, device=device)[:coarse]
                centers, _, n_iter, order = self._lloyd(x[part], centers, device, tol)
            else:
                order = torch.arange(k, device=device)
            centers, labels, n_full, again = self._lloyd(x, centers, device, tol)
            n_iter += n_full
            # _lloyd groups the centres into blocks; give them back in the order
            # they started in (centre i grew from init[i], as in scikit-learn)
            origin = order[again]  # centres[j] grew from init[origin[j]]
            centers, labels = centers[torch.argsort(origin)], origin[labels]
            if torch.unique(centers, dim=0).shape[0] < k:
                # duplicate centres (fewer distinct points than clusters): _lloyd gave a point
                # equally near several the first in its block order; predict (and DUQ's
                # weighting) gives it the lowest index. Label as predict does, so that counts_
                # sit where the weights are read, not on a twin that predict never picks.
                aug = augment_centers(centers)
                labels = torch.cat([nearest_center(x[sl], aug) for sl in iter_chunks(n, _READ_CHUNK)])
            dist = torch.cat(
                [(x[sl] - centers[labels[sl]]).square().sum(1) for sl in iter_chunks(n, _READ_CHUNK)]
            )
        else:
            centers, n_iter = self._minibatch(x, centers, device, generator, tol)
            labels, dist = self._assign(x, centers, device)
        counts = torch.bincount(labels, minlength=k)
        n_distinct = int((counts > 0).sum())
        if n_distinct < k:
            warnings.warn(
                f"Only {n_distinct} distinct clusters were found out of n_clusters={k} "
                "(the data hold fewer distinct points than clusters, or some centres ended nearest to no "
                "point); the empty ones get count 0.",
                DegenerateFitWarning,
                stacklevel=2,
            )
        # in float64 for float64 and integer points (scikit-learn's convention), else float32
        out = torch.float64 if x_dtype == torch.float64 or not x_dtype.is_floating_point else torch.float32
        self.cluster_centers_ = centers.to(out) + self._shift.to(out)
        # the centres labels_ were scored against: predict scores against them too (the centres
        # less the shift again differ in their last bits, which moves points on a boundary)
        self._scored = (self.cluster_centers_, _version_of(self.cluster_centers_), centers)
        self.labels_ = labels
        self.counts_ = counts
        self.inertia_ = float(dist.sum(dtype=torch.float64))
        self.n_iter_ = n_iter
        return self

    def _assign(self, x, centers, device):
        # x raw, centers centred
        aug = augment_centers(centers)
        labels, dist = [], []
        for sl in iter_chunks(x.shape[0], _READ_CHUNK):
            lab, dst = nearest_center(self._read(x, sl, device), aug, return_distances=True)
            labels.append(lab)
            dist.append(dst)
        return torch.cat(labels), torch.cat(dist)

    def _lloyd(self, x, centers, device, tol):
        # Exact Lloyd iterations, accelerated with per-group bounds (Yinyang
        # k-means, Ding et al. 2015): an upper bound on each point's distance to
        # its centre and a lower bound on its distance to each group of centres.
        # When centres move, the bounds move by at most the movement, so only
        # points whose bounds overlap are scored again, and only against the
        # groups their bounds do not rule out: the labels and centres are those
        # plain Lloyd gives, at a fraction of its cost once few points change
        # cluster. Groups are blocks of nearby centres, so a far-moving centre
        # only loosens the bounds of its own group. Returns labels exact for
        # the returned centres.
        k, d = centers.shape
        group = _block_of(k)
        order = torch.arange(k, device=centers.device)
        if group < k:
            order = _balanced_blocks(centers, group)
            centers = centers[order]
        labels, upper, lower = _score_groups(x, centers, group)
        n_iter = 0
        while n_iter < self.max_iter:
            n_iter += 1
            sums = torch.zeros(k, d, dtype=torch.float32, device=device).index_add_(0, labels, x)
            counts = torch.bincount(labels, minlength=k)
            new = sums / counts.clamp_min(1).unsqueeze(1).float()
            empty = counts == 0
            if empty.any():
                new = _relocate(x, new, empty, upper)
            moved = (new - centers).norm(dim=1)
            shift = float(moved.square().sum())
            centers = new
            upper += moved[labels]
            lower -= moved.view(-1, group).amax(1)
            # Half the distance to the nearest other centre: a point that close
            # to its own centre cannot belong to another (Hamerly's test).
            gaps = torch.cdist(centers, centers).fill_diagonal_(torch.inf)
            bound = torch.maximum(lower.amin(1), 0.5 * gaps.amin(1)[labels])
            suspect = (upper > bound).nonzero().squeeze(1)
            n_rescored, changed = 0, False
            if suspect.numel() > _FULL_PASS_FRACTION * x.shape[0]:
                # Gathering that many points costs more than scoring them all.
                before = labels
                labels, upper, lower = _score_groups(x, centers, group)
                n_rescored, changed = x.shape[0], not torch.equal(before, labels)
            elif suspect.numel():
                tight = (x[suspect] - centers[labels[suspect]]).norm(dim=1)
                upper[suspect] = tight
                redo = suspect[tight > bound[suspect]]
                n_rescored = redo.numel()
                if n_rescored:
                    before = labels[redo]
                    _rescore_local(x, centers, group, labels, upper, lower, redo)
                    changed = not torch.equal(before, labels[redo])
            if self.verbose:
                print(f"iteration {n_iter}: centre shift {shift:.3g}, {n_rescored} points re-scored, "
                      f"labels {'changed' if changed else 'unchanged'}")
            # scikit-learn's two stops: the centres moved less than tol, or no label changed (the
            # next means would be these centres again; with fewer distinct points than clusters,
            # the empty clusters' relocation would move centres on forever)
            if shift <= tol or not changed:
                break
        return centers, labels, n_iter, order

    def _minibatch(self, x, centers, device, generator, tol):
        n = x.shape[0]
        k, d = centers.shape
        weight_sums = torch.zeros(k, dtype=torch.float32, device=device)
        steps_per_epoch = math.ceil(n / self.batch_size)
        tol = tol * self.batch_size / n
        ewa, best, stale = None, math.inf, 0
        alpha = min(1.0, 2.0 * self.batch_size / (n + 1))
        step = 0
        for step in range(1, self.max_iter * steps_per_epoch + 1):
            idx = torch.randint(n, (self.batch_size,), generator=generator, device=device)
            xb = self._read(x, idx.to(x.device), device)
            lab, dist = nearest_center(xb, augment_centers(centers), return_distances=True)
            counts = torch.bincount(lab, minlength=k).float()
            sums = torch.zeros(k, d, dtype=torch.float32, device=device).index_add_(0, lab, xb)
            seen = counts > 0
            total = weight_sums + counts
            new = centers.clone()
            new[seen] = (centers[seen] * weight_sums[seen, None] + sums[seen]) / total[seen, None]
            weight_sums = total
            if step == steps_per_epoch and (weight_sums == 0).any():
                # after one epoch a centre that never won a point restarts at a random point
                dead = weight_sums == 0
                pick = torch.randint(n, (int(dead.sum()),), generator=generator, device=device)
                new[dead] = self._read(x, pick.to(x.device), device)
            shift = float((new - centers).square().sum())
            centers = new
            batch_inertia = float(dist.mean())
            ewa = batch_inertia if ewa is None else ewa * (1 - alpha) + batch_inertia * alpha
            if self.verbose:
                print(f"step {step}: batch inertia {batch_inertia:.6g}, smoothed {ewa:.6g}")
            # not before the first epoch: its end restarts the dead centres
            if tol and shift <= tol and step >= steps_per_epoch:
                break
            if ewa < best:
                best, stale = ewa, 0
            else:
                stale += 1
                if self.max_no_improvement is not None and stale >= self.max_no_improvement and step >= steps_per_epoch:
                    break
        return centers, step

    def predict(self, x) -> torch.Tensor:
        """Index of the nearest fitted centre of each row of ``x``."""
        centers = self.cluster_centers_
        x = _as_tensor(x)
        if x.shape[1] != centers.shape[1]:
            raise ValueError(
                f"Points have {x.shape[1]} features but the model was fitted on {centers.shape[1]}."
            )
        check_finite(x)  # as scikit-learn's predict: a NaN row has no nearest centre
        fitted, version, scored = self.__dict__.get("_scored", (None, None, None))
        # centres set or edited by hand after the fit (or of unknown version: recomputed)
        if fitted is not centers or version is None or version != _version_of(centers):
            scored = (centers - self._shift.to(centers.dtype)).float()
        return self._assign(x, scored, centers.device)[0]

    def fit_predict(self, x) -> torch.Tensor:
        """Fits, then returns ``labels_``."""
        return self.fit(x).labels_


def _int_at_least(value: Any, low: int) -> bool:
    # an int (a bool is not one) of at least ``low``
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


def check_seed(seed: Any) -> None:
    """Refuses a seed torch's generators do not take (naming it), before any data are read.

    Examples:
        >>> check_seed(0), check_seed(-1), check_seed(None)  # None: a fresh seed
        (None, None, None)
        >>> check_seed(1.5)
        Traceback (most recent call last):
        ...
        ValueError: seed must be an int in [-2**63, 2**64) or None (a fresh seed), got 1.5.
    """
    integral = isinstance(seed, numbers.Integral) and not isinstance(seed, bool)
    if seed is not None and not (integral and -(2**63) <= int(seed) < 2**64):
        raise ValueError(f"seed must be an int in [-2**63, 2**64) or None (a fresh seed), got {seed!r}.")


def check_backend(backend: Any, algorithm: str, kwargs: dict) -> type | None:
    """Checks a backend, its algorithm and its keyword arguments before any data is read.

    Returns the estimator class :func:`fit_centers` builds (:class:`KMeans`, or
    scikit-learn's ``KMeans`` / ``MiniBatchKMeans``), ``None`` for an estimator object.

    Examples:
        >>> check_backend("torch", "lloyd", {"max_iter": 5}).__name__
        'KMeans'
        >>> check_backend("torch", "lloyd", {"maxiter": 5})
        Traceback (most recent call last):
        ...
        TypeError: Unknown k-means arguments ['maxiter'] for backend 'torch'; it takes ...
    """
    if isinstance(backend, str):
        if backend not in ("torch", "sklearn"):
            raise ValueError(
                f"Unknown k-means backend {backend!r}: use 'torch', 'sklearn' or an estimator "
                "object with fit() and cluster_centers_."
            )
        if algorithm not in ("lloyd", "minibatch"):
            raise ValueError(f"algorithm must be 'lloyd' or 'minibatch', got {algorithm!r}.")
        if backend == "torch":
            cls, own = KMeans, {"n_clusters", "algorithm", "seed", "device"}
        else:
            from sklearn.cluster import KMeans as SkKMeans, MiniBatchKMeans

            cls, own = (SkKMeans if algorithm == "lloyd" else MiniBatchKMeans), {"n_clusters", "random_state"}
        accepted = set(inspect.signature(cls.__init__).parameters) - {"self"} - own
        unknown = sorted(set(kwargs) - accepted)
        if unknown:
            raise TypeError(
                f"Unknown k-means arguments {unknown} for backend {backend!r}; it takes "
                f"{sorted(accepted)}."
            )
        return cls
    if not hasattr(backend, "fit"):
        raise TypeError(
            f"backend {type(backend).__name__} has no fit(); pass 'torch', 'sklearn' or an "
            "estimator with fit(points) and cluster_centers_."
        )
    if kwargs:
        raise TypeError(
            f"k-means arguments {sorted(kwargs)} were given with an estimator object, which "
            "would ignore them; configure the estimator itself."
        )
    return None


def fit_centers(
    x: torch.Tensor,
    n_clusters: int,
    *,
    backend: Any = "torch",
    algorithm: str = "lloyd",
    seed: int | None = None,
    device: str | torch.device | None = None,
    **kwargs,
) -> tuple[torch.Tensor, torch.Tensor, float, int]:
    """Fits k-means on ``x`` with the chosen backend.

    Args:
        x (Tensor): ``[N, D]`` float32 points.
        n_clusters (int): ``K``.

    Keyword Args:
        backend: ``"torch"`` (:class:`KMeans`), ``"sklearn"`` (scikit-learn's
            ``KMeans`` or ``MiniBatchKMeans`` with their defaults, as in the
            paper), or an estimator object with ``fit(points)`` and
            ``cluster_centers_`` (a configured scikit-learn estimator, a faiss
            wrapper...). Default: ``"torch"``.
        algorithm (str): ``"lloyd"`` or ``"minibatch"``. Default: ``"lloyd"``.
        seed (int, optional): random seed.
        device: where the torch backend computes, and where results are put.
        **kwargs: forwarded to the backend's constructor.

    Returns:
        ``(centers, labels, inertia, n_iter)``: float32 ``[K, D]`` centres, the
        ``[N]`` label of each point for those centres, the inertia and the
        iterations the backend reported. Other backends' labels are recomputed
        with :func:`~torchrl_duq.functional.nearest_center`, the assignment the
        transform uses on sampling.

    Examples:
        >>> x = torch.tensor([[0.0], [0.2], [9.0], [9.2]])
        >>> centers, labels, inertia, _ = fit_centers(x, 2, backend="sklearn", seed=0)
        >>> sorted(round(v, 1) for v in centers.flatten().tolist()), round(inertia, 3)
        ([0.1, 9.1], 0.04)
    """
    out_device = torch.device(device) if device is not None else x.device
    cls = check_backend(backend, algorithm, kwargs)
    if cls is KMeans:
        km = KMeans(n_clusters, algorithm=algorithm, seed=seed, device=device, **kwargs).fit(x)
        return km.cluster_centers_.float(), km.labels_, km.inertia_, km.n_iter_
    estimator = backend if cls is None else cls(n_clusters=n_clusters, random_state=seed, **kwargs)
    # the points in their own precision (far from the origin a float32 cast of float64 points
    # merges nearby ones; scikit-learn centres them itself), and its centres as it gives them
    points = x.detach().cpu()
    estimator.fit((points if points.dtype in (torch.float32, torch.float64) else points.float()).numpy())
    fitted = torch.as_tensor(np.asarray(estimator.cluster_centers_), dtype=torch.float64)
    if fitted.shape != (n_clusters, x.shape[1]):
        raise ValueError(
            f"The backend returned centres of shape {tuple(fitted.shape)}, expected "
            f"{(n_clusters, x.shape[1])}: build the estimator with n_clusters={n_clusters} (the "
            "transform's own), and give it the points' features unchanged."
        )
    # assigned centred (in float64, then float32): the |c|^2 - 2 x.c form loses the points'
    # differences far from the origin
    shift = points.double().mean(0)
    labels, dist = nearest_center(
        (points.double() - shift).float().to(out_device),
        augment_centers((fitted - shift).float().to(out_device)),
        return_distances=True,
    )
    inertia = float(dist.sum(dtype=torch.float64))
    return fitted.float().to(out_device), labels, inertia, int(getattr(estimator, "n_iter_", 0))
