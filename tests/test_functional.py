import math

import pytest
import torch

from torchrl_duq import functional as F


def sigmoid(v):
    return 1.0 / (1.0 + math.exp(-v))


class TestCountsToWeights:
    def test_paper_range_exact(self):
        # c_min = 10, c_max = 80: x = -10 + (c - 10) / 70 * 35
        counts = torch.tensor([10, 24, 80, 45])
        expected = [sigmoid(-10.0), sigmoid(-3.0), sigmoid(25.0), sigmoid(7.5)]
        assert F.counts_to_weights(counts).tolist() == pytest.approx(expected, rel=1e-6)

    def test_custom_range_and_dtype(self):
        w = F.counts_to_weights(torch.tensor([0.0, 50.0, 100.0]), (-2.0, 2.0))
        assert w.dtype == torch.float32
        assert w.tolist() == pytest.approx([sigmoid(-2), 0.5, sigmoid(2)], rel=1e-6)

    def test_dtype_must_be_floating(self):
        # an integer dtype truncated every weight to 0, where equal counts still gave 1
        for bad in (torch.int64, torch.bool, None, "float64"):
            with pytest.raises(TypeError, match="dtype must be a floating torch dtype"):
                F.counts_to_weights(torch.tensor([0, 50, 100]), dtype=bad)
        w = F.counts_to_weights(torch.tensor([0, 50, 100]), (-2.0, 2.0), dtype=torch.float64)
        assert w.dtype == torch.float64 and w.tolist() == [1 / (1 + math.exp(2.0)), 0.5, 1 / (1 + math.exp(-2.0))]

    def test_equal_counts_give_ones(self):
        assert F.counts_to_weights(torch.tensor([7, 7, 7])).tolist() == [1.0, 1.0, 1.0]

    def test_monotone(self):
        counts = torch.randint(0, 3000, (1024,), generator=torch.Generator().manual_seed(0))
        w = F.counts_to_weights(counts)
        order = counts.argsort()
        assert (w[order].diff() >= 0).all()
        assert ((w > 0) & (w <= 1)).all()

    @pytest.mark.parametrize("bad", [(5.0, 5.0), (3.0, 1.0), (float("nan"), 1.0), (0.0, float("inf")), "ab", "12", (1.0,)])
    def test_bad_range(self, bad):
        with pytest.raises(ValueError, match="sigmoid_range"):
            F.counts_to_weights(torch.tensor([1, 2]), bad)

    @pytest.mark.parametrize(
        "bad, match",
        [
            (torch.tensor([1.0, float("nan"), 3.0]), "finite and non-negative"),
            (torch.tensor([-5, 0, 3]), "finite and non-negative.*min -5.0"),
            (torch.tensor([1.0, float("inf")]), "finite and non-negative"),
            (torch.tensor([[1, 2], [3, 4]]), r"1-D tensor \[K\].*got \(2, 2\)"),
            (torch.tensor([], dtype=torch.long), r"non-empty 1-D.*got \(0,\)"),
            ([1, 2, 3], "1-D tensor.*got list"),
        ],
    )
    def test_bad_counts(self, bad, match):
        # NaN counts gave all-NaN weights, negative ones weights near 0 and 1, a 2-D input was shaped elementwise
        with pytest.raises(ValueError, match=match):
            F.counts_to_weights(bad)


class TestStandardization:
    def test_matches_population_std(self):
        x = torch.randn(1000, 5, dtype=torch.float64) * torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0]) + 7
        loc, scale = F.standardization_stats(x, chunk_size=128)
        torch.testing.assert_close(loc, x.mean(0).float())
        torch.testing.assert_close(scale, x.std(0, unbiased=False).float())
        z = F.standardize(x, loc, scale)
        assert z.dtype == torch.float32
        torch.testing.assert_close(z.mean(0), torch.zeros(5), atol=1e-5, rtol=0)

    def test_constant_column_scale_one(self):
        x = torch.tensor([[1.0, 3.0], [2.0, 3.0], [3.0, 3.0]])
        loc, scale = F.standardization_stats(x)
        assert loc.tolist() == [2.0, 3.0]
        assert scale[1].item() == 1.0
        assert F.standardize(x, loc, scale)[:, 1].tolist() == [0.0, 0.0, 0.0]

    def test_points_must_be_a_matrix(self):
        # 1-D points gave a [N]-shaped "mean" without a word; 3-D a broadcast error
        for bad in (torch.tensor([0.0, 2.0, 4.0]), torch.zeros(2, 3, 4)):
            with pytest.raises(ValueError, match=r"standardization_stats takes \[N, D\] points, got shape"):
                F.standardization_stats(bad)

    def test_no_rows(self):
        with pytest.raises(ValueError, match=r"No rows to standardise \(shape \(0, 3\)\)"):
            F.standardization_stats(torch.zeros(0, 3))

    def test_integer_input(self):
        loc, scale = F.standardization_stats(torch.tensor([[0], [2]]))
        assert loc.tolist() == [1.0] and scale.tolist() == [1.0]


class TestNearestCenter:
    @pytest.mark.parametrize("k", [10, 1024])  # flat argmax and two-level paths
    def test_matches_brute_force(self, k):
        g = torch.Generator().manual_seed(0)
        x = torch.randn(3000, 17, generator=g)
        c = torch.randn(k, 17, generator=g)
        labels, dist = F.nearest_center(x, F.augment_centers(c), return_distances=True, chunk_size=700)
        ref = torch.cdist(x.double(), c.double()).square()
        ref_d, ref_l = ref.min(1)
        # Away from float ties the labels agree exactly.
        gap = ref.topk(2, largest=False).values.diff(dim=1).squeeze(1)
        clear = gap > 1e-3
        assert clear.float().mean() > 0.99
        assert torch.equal(labels[clear], ref_l[clear])
        torch.testing.assert_close(dist.double(), ref_d, atol=1e-3, rtol=1e-4)

    def test_tie_breaks_to_lowest_index(self):
        c = torch.zeros(128, 1)
        c[5] = 1.0
        c[70] = 1.0
        # every other centre sits at 0; a point at 1.0 ties between 5 and 70
        assert F.nearest_center(torch.tensor([[1.0]]), F.augment_centers(c)).tolist() == [5]

    def test_no_centroids_and_a_bad_chunk_size_are_named(self):
        with pytest.raises(ValueError, match=r"got no centroids \(a \[D \+ 1, 0\] matrix\)"):
            F.nearest_center(torch.zeros(3, 2), F.augment_centers(torch.zeros(0, 2)))
        for bad in (0, -1, 2.5, True):
            with pytest.raises(ValueError, match="chunk_size must be a positive int"):
                F.nearest_center(torch.zeros(3, 2), F.augment_centers(torch.eye(2)), chunk_size=bad)

    def test_dimension_mismatch(self):
        with pytest.raises(ValueError, match="3 features but the centroids have 2"):
            F.nearest_center(torch.zeros(4, 3), F.augment_centers(torch.zeros(5, 2)))

    def test_a_single_point_and_a_dtype_mismatch_name_the_fix(self):
        aug = F.augment_centers(torch.zeros(5, 2))
        with pytest.raises(ValueError, match=r"takes \[N, D\] points .* got shapes \(2,\) and \(3, 5\); a single "
                                             r"point is x.unsqueeze\(0\)"):
            F.nearest_center(torch.zeros(2), aug)
        with pytest.raises(TypeError, match="Points are torch.float64 but the centroids torch.float32: cast one"):
            F.nearest_center(torch.zeros(4, 2, dtype=torch.float64), aug)
