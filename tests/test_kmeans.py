import warnings

import numpy as np
import pytest
import torch
from tensordict import MemoryMappedTensor

from torchrl_duq import DegenerateFitWarning, KMeans, NotFittedError
from torchrl_duq.kmeans import fit_centers


def blobs(sizes, d=3, spread=0.05, sep=10.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(len(sizes), d, generator=g) * sep
    x = torch.cat([means[i] + spread * torch.randn(n, d, generator=g) for i, n in enumerate(sizes)])
    truth = torch.cat([torch.full((n,), i) for i, n in enumerate(sizes)])
    return x, truth


def same_partition(a: torch.Tensor, b: torch.Tensor) -> bool:
    pairs = set(zip(a.tolist(), b.tolist()))
    return len(pairs) == len(set(a.tolist())) == len(set(b.tolist()))


def naive_lloyd(x, centers, n_iter):
    for _ in range(n_iter):
        labels = torch.cdist(x.double(), centers.double()).argmin(1)
        new = torch.stack([x[labels == j].mean(0) if (labels == j).any() else centers[j] for j in range(len(centers))])
        centers = new
    return centers, torch.cdist(x.double(), centers.double()).argmin(1)


class TestClearCut:
    sizes = [100, 200, 300, 400]

    @pytest.mark.parametrize(
        "backend,algorithm",
        [("torch", "lloyd"), ("torch", "minibatch"), ("sklearn", "lloyd"), ("sklearn", "minibatch")],
    )
    def test_counts_match_the_truth(self, backend, algorithm):
        x, truth = blobs(self.sizes)
        kwargs = {"batch_size": 256} if algorithm == "minibatch" else {}
        centers, labels, inertia, _ = fit_centers(x, 4, backend=backend, algorithm=algorithm, seed=0, **kwargs)
        assert sorted(torch.bincount(labels, minlength=4).tolist()) == self.sizes
        assert same_partition(labels, truth)
        # Lloyd's centres are the blob means; mini-batch centres are running
        # estimates, within a fraction of the blob's spread (0.05)
        atol = 1e-4 if algorithm == "lloyd" else 0.02
        for j in range(4):
            torch.testing.assert_close(centers[j], x[labels == j].mean(0), atol=atol, rtol=0)

    def test_torch_and_sklearn_agree(self):
        x, _ = blobs(self.sizes, seed=3)
        _, a, ia, _ = fit_centers(x, 4, backend="torch", seed=1)
        _, b, ib, _ = fit_centers(x, 4, backend="sklearn", seed=1)
        assert same_partition(a, b)
        assert ia == pytest.approx(ib, rel=1e-4)


def test_float64_points_far_from_the_origin_keep_their_spread():
    # two groups 1e-2 apart at 1e5: rounded to float32 before centring they are one point
    g = torch.Generator().manual_seed(0)
    group = torch.arange(400) % 2
    x = 1e5 + 1e-2 * group.double().unsqueeze(1) + 1e-4 * torch.randn(400, 2, generator=g, dtype=torch.float64)
    km = KMeans(2, seed=0).fit(x)
    assert km.cluster_centers_.dtype == torch.float64
    assert sorted(km.counts_.tolist()) == [200, 200]
    assert len(set(zip(group.tolist(), km.labels_.tolist()))) == 2  # the groups, exactly
    true_inertia = sum(float((x[group == i] - x[group == i].mean(0)).square().sum()) for i in (0, 1))
    assert km.inertia_ == pytest.approx(true_inertia, rel=1e-2)
    assert torch.equal(km.predict(x), km.labels_)
    # scikit-learn's backend too: centred before float32 and before the assignment
    centers, labels, inertia, _ = fit_centers(x, 2, backend="sklearn", seed=0)
    assert len(set(zip(group.tolist(), labels.tolist()))) == 2
    assert inertia == pytest.approx(true_inertia, rel=1e-2)
    torch.testing.assert_close(centers.double(), torch.stack([x[labels == j].mean(0) for j in (0, 1)]), rtol=0, atol=0.01)


def test_integer_points_far_from_the_origin_keep_their_spread():
    # 1e8 + {0, 3, 6, 9}: float32's step there is 8, so a cast before centring merged the values
    # into two clusters (counts 0, 0, ~2000, ~2000, inertia 0)
    g = torch.Generator().manual_seed(0)
    value = 3 * torch.randint(0, 4, (4000, 1), generator=g)
    x = 100_000_000 + value
    km = KMeans(4, seed=0).fit(x)
    assert len(set(zip(value.squeeze(1).tolist(), km.labels_.tolist()))) == 4  # the four values, exactly
    assert sorted(km.counts_.tolist()) == sorted(torch.bincount(value.squeeze(1) // 3).tolist())
    assert km.inertia_ == 0.0 and torch.equal(km.predict(x), km.labels_)
    assert km.cluster_centers_.dtype == torch.float64  # as scikit-learn gives them (float32 rounded 1e8 + 3 to 1e8)
    torch.testing.assert_close(km.cluster_centers_.sort(0).values.squeeze(1),
                               torch.tensor([1e8, 1e8 + 3, 1e8 + 6, 1e8 + 9], dtype=torch.float64), rtol=0, atol=1e-5)


def test_parameter_errors():
    x = torch.randn(100, 2)
    with pytest.raises(ValueError, match="coarse_size=10 is below n_clusters=64.*coarse_size >= n_clusters"):
        KMeans(64, coarse_size=10).fit(x)
    with pytest.raises(ValueError, match="max_iter must be a positive int, got 0"):
        KMeans(4, max_iter=0).fit(x)
    with pytest.raises(ValueError, match="tol must be a number >= 0, got -1.0"):
        KMeans(4, tol=-1.0).fit(x)
    with pytest.raises(ValueError, match="tol must be a number >= 0, got '1e-4'"):
        KMeans(4, tol="1e-4").fit(x)
    for seed in (1.5, -(2**63) - 1, 2**64):
        with pytest.raises(ValueError, match=rf"seed must be an int in \[-2\*\*63, 2\*\*64\) or None \(a fresh seed\), got {seed}"):
            KMeans(4, seed=seed).fit(x)
    with pytest.raises(ValueError, match="init_size must be an int >= 0 or None"):
        KMeans(4, init_size=30.5).fit(x)
    with pytest.raises(ValueError, match=r"coarse_size must be an int >= n_clusters or None \(its default: 64 per cluster\), got -1"):
        KMeans(4, coarse_size=-1).fit(x)  # (said "0 and None: its default", and 0 is refused)
    with pytest.raises(ValueError, match="max_no_improvement must be an int >= 0, or None to turn the check off, got -1"):
        KMeans(4, algorithm="minibatch", max_no_improvement=-1).fit(x)
    # what torch's generators take, and the defaults' spellings, as before
    assert torch.equal(KMeans(4, seed=-1).fit(x).cluster_centers_, KMeans(4, seed=2**64 - 1).fit(x).cluster_centers_)
    assert torch.equal(KMeans(4, seed=0, init_size=0).fit(x).cluster_centers_, KMeans(4, seed=0).fit(x).cluster_centers_)
    # DUQ judges its seed when built, before a dataset is loaded
    from torchrl_duq import DUQTransform

    with pytest.raises(ValueError, match="seed must be an int"):
        DUQTransform(4, seed="0")
    # numpy integers, as a config or a grid gives them, are ints; None turns the mini-batch check off
    import numpy as np

    a = KMeans(4, seed=np.int64(3), init_size=np.int64(50)).fit(x)
    b = KMeans(4, seed=3, init_size=50).fit(x)
    assert torch.equal(a.cluster_centers_, b.cluster_centers_)
    off = KMeans(4, algorithm="minibatch", batch_size=10, max_no_improvement=None, tol=0.0, max_iter=3, seed=0).fit(x)
    assert off.n_iter_ == 3 * 10  # every step of max_iter epochs: neither stop applies


class TestLloyd:
    @pytest.mark.filterwarnings("ignore::torchrl_duq.kmeans.DegenerateFitWarning")
    @pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")  # scikit-learn's twin of it
    def test_it_stops_when_no_label_changes(self):
        # 200 distinct points, 256 clusters: the empty clusters' relocation moved centres on every
        # iteration (the shift never reached tol), so the fit ran all 300; scikit-learn stops at 2
        from sklearn.cluster import KMeans as SkKMeans

        g = torch.Generator().manual_seed(0)
        x = torch.randn(200, 4, generator=g).repeat(100, 1)
        x = x[torch.randperm(len(x), generator=g)]
        km = KMeans(256, seed=0, coarse_size=10**9).fit(x)
        sk = SkKMeans(256, n_init=1, random_state=0).fit(x.numpy())
        # (scikit-learn counts the labelling that found nothing changed as an iteration of its own)
        assert (km.n_iter_, sk.n_iter_) == (1, 2)
        assert int((km.counts_ > 0).sum()) == 200 and km.inertia_ < 1e-6  # every distinct point is a centre's
        assert torch.equal(km.predict(x), km.labels_)

    def test_labels_agree_with_predict_on_float32_data_far_from_the_origin(self):
        # the centres plus the shift, rounded to float32, less the shift again are not the centres
        # the labels were scored against: 2 points on a boundary changed cluster in predict
        g = torch.Generator().manual_seed(0)
        x = torch.randn(20000, 3, generator=g) * 0.5 + 3000.0
        km = KMeans(128, seed=0).fit(x)
        assert torch.equal(km.predict(x), km.labels_)
        assert torch.equal(torch.bincount(km.predict(x), minlength=128), km.counts_)
        # centres set by hand after the fit are the ones predict uses, replaced or edited in place
        km.cluster_centers_ = x[:128].clone()
        assert torch.equal(km.predict(x), torch.cdist(x.double(), x[:128].double()).argmin(1))
        fitted = KMeans(2, seed=0).fit(torch.tensor([[0.0], [1.0], [10.0], [11.0]]))
        upper = int(fitted.cluster_centers_.argmax())  # the centre near 10.5, moved to -100: 99 goes to the other
        fitted.cluster_centers_[upper] = -100.0
        assert fitted.predict(torch.tensor([[99.0], [-99.0]])).tolist() == [1 - upper, upper]

    def test_bounded_lloyd_equals_plain_lloyd(self, monkeypatch):
        # 128 centres: the grouped (Yinyang) path with 4 groups of 32. The first iterations re-score
        # every point (too many suspects); by 30 the bounds leave a few hundred, re-scored locally
        from torchrl_duq import kmeans

        local = []
        rescore = kmeans._rescore_local
        monkeypatch.setattr(kmeans, "_rescore_local", lambda *a: local.append(a[-1].numel()) or rescore(*a))
        g = torch.Generator().manual_seed(0)
        x = torch.randn(4000, 5, generator=g)
        init = x[torch.randperm(4000, generator=g)[:128]].clone()
        km = KMeans(128, init=init, max_iter=30, tol=0.0, coarse_size=10**9).fit(x)
        ref_centers, ref_labels = naive_lloyd(x, init, 30)
        # centre i grew from init[i], though the fit works on them grouped into blocks
        torch.testing.assert_close(km.cluster_centers_.double(), ref_centers.double(), atol=1e-4, rtol=0)
        assert torch.equal(km.labels_, ref_labels)
        assert km.n_iter_ == 30
        assert len(local) >= 10 and 0 < max(local) < 4000  # the bounded path ran, on some points

    def test_labels_counts_inertia_consistent(self):
        x = torch.randn(3000, 4, generator=torch.Generator().manual_seed(1))
        km = KMeans(256, seed=0).fit(x)
        assert torch.equal(km.predict(x), km.labels_)
        assert torch.equal(km.counts_, torch.bincount(km.labels_, minlength=256))
        ref = (x - km.cluster_centers_[km.labels_]).square().sum().item()
        assert km.inertia_ == pytest.approx(ref, rel=1e-5)
        # converged before max_iter: Lloyd's fixed point, each centre the mean of its points
        assert km.n_iter_ < km.max_iter and (km.counts_ > 0).all()
        means = torch.stack([x[km.labels_ == j].mean(0) for j in range(256)])
        torch.testing.assert_close(km.cluster_centers_, means, atol=1e-5, rtol=0)

    def test_seed_determinism(self):
        x = torch.randn(2000, 3, generator=torch.Generator().manual_seed(2))
        a = KMeans(64, seed=7).fit(x)
        b = KMeans(64, seed=7).fit(x)
        c = KMeans(64, seed=8).fit(x)
        assert torch.equal(a.cluster_centers_, b.cluster_centers_)
        assert not torch.equal(a.cluster_centers_, c.cluster_centers_)

    def test_coarse_stage_quality(self, monkeypatch):
        x, _ = blobs([300] * 40, d=6, spread=1.0, sep=4.0)
        full = KMeans(128, seed=0, coarse_size=10**9).fit(x)
        stages, lloyd = [], KMeans._lloyd

        def spy(self, points, *args):  # (points scored, iterations run) of each Lloyd stage
            out = lloyd(self, points, *args)
            stages.append((len(points), out[2]))
            return out

        monkeypatch.setattr(KMeans, "_lloyd", spy)
        coarse = KMeans(128, seed=0, coarse_size=2000).fit(x)
        # a subsample of 2000 first, then all 12000 points from its centres; n_iter_ counts both
        assert [points for points, _ in stages] == [2000, 12000]
        assert coarse.n_iter_ == sum(iters for _, iters in stages)
        assert coarse.inertia_ <= 1.01 * full.inertia_

    def test_far_from_origin(self):
        # blobs near 1000 with spread 0.05: uncentred float32 distances would cancel
        x, truth = blobs([200, 200, 200], d=2, spread=0.05, sep=0.3)
        x = x + 1000.0
        km = KMeans(3, seed=0).fit(x)
        assert same_partition(km.labels_, truth)
        assert torch.equal(km.predict(x), km.labels_)

    def test_empty_cluster_is_repaired(self):
        x = torch.cat([torch.zeros(50, 2), torch.ones(50, 2), 2 * torch.ones(50, 2)]) + 0.01 * torch.randn(150, 2)
        init = torch.tensor([[0.0, 0.0], [1.0, 1.0], [100.0, 100.0]])  # the last wins no point
        km = KMeans(3, init=init, seed=0).fit(x)
        assert sorted(km.counts_.tolist()) == [50, 50, 50]
        # repaired into the three groups themselves: each centre its group's mean, and the
        # inertia the groups' own squared spread
        truth = torch.arange(150) // 50
        assert same_partition(km.labels_, truth)
        means = torch.stack([x[truth == i].mean(0) for i in range(3)])
        torch.testing.assert_close(km.cluster_centers_, means[km.labels_[[0, 50, 100]].argsort()], atol=1e-5, rtol=0)
        spread = sum(float((x[truth == i] - means[i]).double().square().sum()) for i in range(3))
        assert km.inertia_ == pytest.approx(spread, rel=1e-4)


@pytest.mark.parametrize("seed", range(4))
def test_kmeans_plusplus_keeps_the_best_candidate(seed):
    # greedy k-means++: of the drawn candidates, the one of the lowest potential. With far more
    # trials than points every point of non-zero D^2 is drawn, so the second centre must be the
    # brute-force best one given the first
    from torchrl_duq.kmeans import kmeans_plusplus

    x = torch.cat([torch.arange(9.0) / 10, 10 + torch.arange(9.0) / 10 * 3]).unsqueeze(1)  # odd groups: one best
    c = kmeans_plusplus(x, 2, torch.Generator().manual_seed(seed), n_local_trials=2000)
    d0 = (x[:, 0] - c[0, 0]).square()
    potential = torch.stack([torch.minimum(d0, (x[:, 0] - p).square()).sum() for p in x[:, 0]])
    assert c[1, 0] == x[int(potential.argmin()), 0]
    assert c[0, 0] in x[:, 0]


class TestMiniBatch:
    def test_memmap_input(self, tmp_path):
        x, truth = blobs([500, 1500], d=4)
        mm = MemoryMappedTensor.from_tensor(x, filename=tmp_path / "x.memmap")
        km = KMeans(2, algorithm="minibatch", batch_size=128, seed=0).fit(mm)
        assert sorted(km.counts_.tolist()) == [500, 1500]
        assert same_partition(km.labels_, truth)

    def test_numpy_float64_input(self):
        x, _ = blobs([30, 70], d=2)
        km = KMeans(2, seed=0).fit(x.double().numpy())
        assert km.cluster_centers_.dtype == torch.float64  # the points' precision, as in scikit-learn
        assert sorted(km.counts_.tolist()) == [30, 70]


    def test_dead_centres_restart_even_when_the_first_epoch_barely_moves(self):
        # three far-apart starts, one of them near all the data: the tol stop came before the
        # end of the first epoch, where dead centres restart, and two centres never got a point
        x = torch.randn(100_000, 2, generator=torch.Generator().manual_seed(0))
        init = torch.tensor([[0.0, 0.0], [50.0, 50.0], [-50.0, 50.0]])
        km = KMeans(3, init=init, algorithm="minibatch", batch_size=4096, seed=0).fit(x)
        assert km.n_iter_ >= 25  # one epoch is ceil(100000 / 4096) = 25 steps
        assert (km.counts_ > 0).all()
        # the counts and inertia are those of the centres' own labelling
        assert torch.equal(km.predict(x), km.labels_)
        assert torch.equal(km.counts_, torch.bincount(km.labels_, minlength=3))
        assert km.inertia_ == pytest.approx(float((x - km.cluster_centers_[km.labels_]).double().square().sum()), rel=1e-5)
        # three live centres split the cloud about as well as Lloyd's from k-means++ (92658 here);
        # two dead centres leave the one-centre inertia (~2 * 100000), one dead centre ~136000
        lloyd = KMeans(3, seed=0).fit(x)
        assert km.inertia_ < 1.2 * lloyd.inertia_
        assert km.counts_.min() > 0.2 * len(x)  # each centre holds a share of the cloud, not a stray point


class TestErrors:
    def test_predict_refuses_nan_and_init_is_checked(self):
        km = KMeans(2, seed=0).fit(torch.randn(20, 2))
        with pytest.raises(ValueError, match="2 of 2 points contain NaN or inf"):
            km.predict(torch.tensor([[float("nan"), 0.0], [float("inf"), 0.0]]))  # labelled [0, 1] before
        with pytest.raises(ValueError, match="1 of 2 init centres contain NaN or inf"):
            KMeans(2, init=torch.tensor([[float("nan"), 0.0], [0.0, 0.0]])).fit(torch.randn(20, 2))
        # numpy centres and numpy integers, as scikit-learn takes them
        x, _ = blobs([30, 70], d=2)
        start = x[[0, 99]].numpy()
        km = KMeans(np.int64(2), init=start, seed=0).fit(x)
        assert km.n_clusters == 2 and sorted(km.counts_.tolist()) == [30, 70]
        with pytest.raises(ValueError, match="n_clusters must be a positive int, got True"):
            KMeans(True).fit(x)


    def test_not_fitted(self):
        km = KMeans(3)
        assert not hasattr(km, "cluster_centers_")
        with pytest.raises(NotFittedError, match="call fit"):
            km.predict(torch.zeros(2, 2))

    def test_too_many_clusters(self):
        with pytest.raises(ValueError, match="n_clusters=5 is larger than the number of points"):
            KMeans(5).fit(torch.zeros(3, 2))

    def test_nan(self):
        x = torch.zeros(10, 2)
        x[4, 1] = float("nan")
        with pytest.raises(ValueError, match="1 of 10 points contain NaN or inf \\(first at row 4\\)"):
            KMeans(2).fit(x)

    def test_bad_shape_and_params(self):
        with pytest.raises(ValueError, match="shape \\[N, D\\]"):
            KMeans(2).fit(torch.zeros(5))
        with pytest.raises(ValueError, match="algorithm"):
            KMeans(2, algorithm="elkan").fit(torch.randn(5, 2))
        with pytest.raises(ValueError, match="init has shape"):
            KMeans(2, init=torch.zeros(3, 2)).fit(torch.randn(5, 2))
        with pytest.raises(ValueError, match="fitted on 2"):
            KMeans(2, seed=0).fit(torch.randn(5, 2)).predict(torch.zeros(1, 3))

    def test_degenerate_warns(self):
        x = torch.tensor([[0.0], [0.0], [1.0], [1.0], [2.0]])
        with pytest.warns(DegenerateFitWarning, match="Only 3 distinct clusters"):
            km = KMeans(4, seed=0).fit(x)
        assert sorted(km.counts_.tolist()) == [0, 1, 2, 2]

    @pytest.mark.filterwarnings("ignore::torchrl_duq.kmeans.DegenerateFitWarning")
    def test_duplicate_centres_count_where_predict_looks(self):
        # 100 distinct states, each 10 times, in 128 clusters: twin centres. Lloyd's blocks (k a
        # multiple of 32, >= 128) broke a point's tie by their own order, predict by the lowest
        # index: its counts sat on a twin predict never picks, whose weight DUQ then read as 0
        from torchrl_duq.functional import counts_to_weights

        g = torch.Generator().manual_seed(0)
        x = torch.randn(100, 3, generator=g).repeat_interleave(10, 0)
        km = KMeans(128, seed=0, coarse_size=10**9).fit(x)
        assert torch.unique(km.cluster_centers_, dim=0).shape[0] < 128  # (the case)
        assert torch.equal(km.predict(x), km.labels_)
        assert torch.equal(km.counts_, torch.bincount(km.predict(x), minlength=128))
        # every state sits in a region of its 10 copies: the densest, so weight sigmoid(25)
        weights = counts_to_weights(km.counts_)[km.predict(x)]
        assert torch.allclose(weights, torch.sigmoid(torch.tensor(25.0)).expand(1000))

    def test_numpy_ints_a_featureless_input_and_a_graph_input(self):
        import numpy as np

        x = torch.tensor([[0.0], [0.2], [9.0], [9.2]], requires_grad=True)  # detached, not refused
        km = KMeans(np.int64(2), max_iter=np.int64(5), batch_size=np.int32(4), seed=0).fit(x)
        assert sorted(km.counts_.tolist()) == [2, 2] and not km.cluster_centers_.requires_grad
        with pytest.raises(ValueError, match=r"max_iter must be a positive int, got True"):
            KMeans(2, max_iter=True).fit(x)
        with pytest.raises(ValueError, match=r"Expected points of shape \[N, D\] with D >= 1 features, got shape \(4, 0\)"):
            KMeans(2).fit(torch.zeros(4, 0))

    def test_kmeans_plusplus_draws_at_most_one_centre_per_point(self):
        from torchrl_duq.kmeans import kmeans_plusplus

        with pytest.raises(ValueError, match=r"draws n_clusters=5 centres from 3 points: give 1 to 3 clusters"):
            kmeans_plusplus(torch.randn(3, 2), 5, torch.Generator().manual_seed(0))

    def test_input_and_backend_errors_name_the_fix(self, monkeypatch):
        import torchrl_duq.kmeans as km
        from sklearn.cluster import KMeans as SkKMeans

        with pytest.raises(TypeError, match="Expected a tensor or numpy array of points, got list"):
            KMeans(2).fit([[0.0], [1.0]])
        with pytest.raises(TypeError, match="Expected real-valued points, got dtype torch.bool"):
            KMeans(2).fit(torch.zeros(4, 1, dtype=torch.bool))
        with pytest.raises(ValueError, match="init must be 'k-means\\+\\+' or a tensor of centres, got 'random'"):
            KMeans(2, init="random").fit(torch.randn(8, 1))
        with pytest.raises(TypeError, match="backend object has no fit\\(\\); pass 'torch', 'sklearn' or an estimator"):
            fit_centers(torch.randn(8, 1), 2, backend=object())
        with pytest.raises(TypeError, match="were given with an estimator object, which would ignore them"):
            fit_centers(torch.randn(8, 1), 2, backend=SkKMeans(2), max_iter=3)
        with pytest.raises(ValueError, match=r"centres of shape \(3, 1\), expected \(2, 1\): build the estimator with n_clusters=2"):
            fit_centers(torch.randn(8, 1), 2, backend=SkKMeans(3, n_init=1, random_state=0))
        monkeypatch.setattr(km, "_IN_MEMORY_BYTES", 64)
        with pytest.raises(MemoryError, match="use algorithm='minibatch'"):
            KMeans(2).fit(torch.randn(100, 2))
        assert KMeans(2, algorithm="minibatch", batch_size=32, seed=0).fit(torch.randn(100, 2)).cluster_centers_.shape == (2, 2)

    def test_unknown_backend(self):
        with pytest.raises(ValueError, match="Unknown k-means backend 'faiss'"):
            fit_centers(torch.zeros(4, 1), 2, backend="faiss")

    def test_estimator_backend(self):
        from sklearn.cluster import KMeans as SkKMeans

        x, _ = blobs([10, 20], d=2)
        estimator = SkKMeans(2, n_init=3, random_state=0)
        centers, labels, _, _ = fit_centers(x, 2, backend=estimator)
        assert sorted(torch.bincount(labels).tolist()) == [10, 20]
        np.testing.assert_allclose(np.asarray(centers), estimator.cluster_centers_, rtol=1e-6)  # its own centres


def test_given_centres_start_lloyd_on_all_points_as_in_sklearn():
    # with init, the subsample stage ran first: max_iter=1 made two iterations, other centres than
    # scikit-learn's, and with seed=None two fits of one init differed
    from sklearn.cluster import KMeans as SkKMeans

    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(size=(1000, 2)), rng.normal(size=(1000, 2)) + 3])  # 2000 >= 2 * 64 * 3
    for max_iter in (1, 2, 300):
        sk = SkKMeans(3, init=x[:3], n_init=1, max_iter=max_iter).fit(x)
        ours = KMeans(3, init=x[:3], max_iter=max_iter).fit(x)
        np.testing.assert_allclose(ours.cluster_centers_.numpy(), sk.cluster_centers_, atol=1e-5)
        assert ours.n_iter_ == min(max_iter, sk.n_iter_) and torch.equal(ours.labels_, torch.from_numpy(sk.labels_))
    x32 = rng.normal(size=(4000, 2)).astype(np.float32)
    fits = [KMeans(8, init=x32[:8], max_iter=3).fit(x32).cluster_centers_ for _ in range(2)]
    assert torch.equal(*fits)
    # an init that requires grad is not followed by autograd (a warning on .item() before)
    points = torch.randn(500, 3, generator=torch.Generator().manual_seed(0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        km = KMeans(3, init=points[:3].clone().requires_grad_()).fit(points)
    assert not km.cluster_centers_.requires_grad


def test_fit_and_predict_under_inference_mode():
    # inference tensors keep no version counter: fit read it and failed
    x = torch.randn(3000, 4, generator=torch.Generator().manual_seed(0))
    outside = KMeans(5, seed=0).fit(x)
    with torch.inference_mode():
        inside = KMeans(5, seed=0).fit(x)
        assert torch.equal(inside.predict(x), outside.labels_)
    assert torch.equal(inside.cluster_centers_, outside.cluster_centers_) and torch.equal(inside.labels_, outside.labels_)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_matches_cpu():
    x, truth = blobs([100, 200, 300, 400])
    cpu = KMeans(4, seed=0).fit(x)
    gpu = KMeans(4, seed=0, device="cuda").fit(x)
    assert gpu.cluster_centers_.device.type == "cuda"
    assert same_partition(gpu.labels_.cpu(), truth) and same_partition(gpu.labels_.cpu(), cpu.labels_)
    assert sorted(gpu.counts_.tolist()) == sorted(cpu.counts_.tolist())
    # the centres DUQ assigns states with: each its cluster's mean, as on the CPU
    labels = gpu.labels_.cpu()
    for j in range(4):
        torch.testing.assert_close(gpu.cluster_centers_[j].cpu(), x[labels == j].mean(0), atol=1e-4, rtol=1e-4)
    assert gpu.inertia_ == pytest.approx(cpu.inertia_, rel=1e-4)
    assert torch.equal(gpu.predict(x).cpu(), labels)
