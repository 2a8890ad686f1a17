"""DUQTransform: exact values on hand-built data, and TorchRL's transform test matrix."""
import copy
import math
import re
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs import Compose, ObservationNorm, ParallelEnv, RewardScaling, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv

from torchrl_duq import DUQTransform, NotFittedError
from torchrl_duq.functional import counts_to_weights


def sigmoid(v):
    return 1.0 / (1.0 + math.exp(-v))


# Three tight groups of states holding 10, 30 and 60 of the 100 states.
# With sigmoid_range (-10, 25): x = -10 + (c - 10) / 50 * 35 -> -10, 4, 25.
SIZES = (10, 30, 60)
WEIGHTS = (sigmoid(-10.0), sigmoid(4.0), sigmoid(25.0))
CENTERS = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])


def assert_records(records, loc, scale, standard_normal=False):
    """A fit's record of the transforms its states went through: one ObservationNorm of s', with
    its statistics as float64 copies."""
    ((name, keys, stats),) = records
    assert (name, keys) == ("ObservationNorm", (("next", "observation"),))
    assert stats["standard_normal"] is standard_normal
    for key, value in (("loc", loc), ("scale", scale)):
        assert stats[key].dtype == torch.float64
        torch.testing.assert_close(stats[key], torch.as_tensor(value, dtype=torch.float64))


def hand_built(seed=0):
    """100 transitions; s in group g_s, s' in group g_next (a different rotation), known rewards."""
    g = torch.Generator().manual_seed(seed)
    group = torch.cat([torch.full((n,), i) for i, n in enumerate(SIZES)])
    obs = CENTERS[group] + 0.01 * torch.randn(100, 2, generator=g)
    next_group = group[torch.randperm(100, generator=g)]
    next_obs = CENTERS[next_group] + 0.01 * torch.randn(100, 2, generator=g)
    reward = torch.linspace(-1.0, 2.0, 100).unsqueeze(1)
    action = torch.randn(100, 1, generator=g)
    td = TensorDict(
        {
            "observation": obs,
            "action": action,
            "next": {"observation": next_obs, "reward": reward.clone(), "done": torch.zeros(100, 1, dtype=torch.bool)},
        },
        batch_size=[100],
    )
    return td, group, next_group


def full_buffer(td, cls=TensorDictReplayBuffer, storage=None):
    rb = cls(storage=storage if storage is not None else LazyTensorStorage(len(td)), sampler=SamplerWithoutReplacement(), batch_size=len(td))
    rb.extend(td)
    return rb


def expected_weight(groups):
    return torch.tensor(WEIGHTS)[groups]


def sample_shaped_silently(rb, td, next_group):
    """A batch of ``rb`` sampled with every warning an error, its rewards checked: the hand-built
    rewards of its rows times the weights of their next states' groups."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        batch = rb.sample()
    idx = batch["index"]
    torch.testing.assert_close(batch["next", "reward"].squeeze(1), td["next", "reward"][idx].squeeze(1) * expected_weight(next_group[idx]))
    return batch


def hand_built_rows(batch):
    """The hand-built rows a batch holds, told apart by their original rewards (``linspace(-1, 2, 100)``):
    for buffers that return no ``"index"``, or may store rows in another order."""
    return ((batch["next", "reward_original"].squeeze(-1) + 1.0) * 33.0).round().long()


class TestExactValues:
    def test_counts_weights_and_reward(self):
        td, group, next_group = hand_built()
        rb = full_buffer(td)
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        assert sorted(duq.counts_.tolist()) == list(SIZES)
        assert sorted(duq.weights_.tolist()) == pytest.approx(sorted(WEIGHTS), rel=1e-6)
        assert duq.n_iter_.item() >= 1
        rb.append_transform(duq)
        batch = rb.sample()
        idx = batch["index"]
        # Eq. 7: r * W(s')
        expected = td["next", "reward"][idx].squeeze(1) * expected_weight(next_group[idx])
        torch.testing.assert_close(batch["next", "reward"].squeeze(1), expected)
        torch.testing.assert_close(batch["next", "reward_original"], td["next", "reward"][idx])
        # the cluster column rides along: fit token * K + cluster
        assert torch.equal(batch["next", "duq_cluster"] % 3, duq.predict(td[idx]))

    def test_fit_summary(self):
        td, _, _ = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        summary = duq.fit_summary()
        assert (summary["counts_min"], summary["counts_median"], summary["counts_max"]) == (10, 30.0, 60)
        assert summary["weights_mean"] == pytest.approx(sum(WEIGHTS) / 3, rel=1e-6)
        # weights averaged over the 100 states: (10 w0 + 30 w1 + 60 w2) / 100
        assert summary["state_weight_mean"] == pytest.approx(
            sum(n * w for n, w in zip(SIZES, WEIGHTS)) / 100, rel=1e-6
        )
        assert summary["weight_below_0.5"] == 1  # sigmoid(-10) only
        assert (summary["n_clusters"], summary["sigmoid_range"]) == (3, [-10.0, 25.0])
        # the inertia: squared distances of the standardised states to their nearest centroid
        z = (td["observation"].double() - td["observation"].double().mean(0)) / td["observation"].double().std(0, unbiased=False)
        expected = torch.cdist(z, duq.cluster_centers_.double()).min(1).values.square().sum()
        assert summary["inertia"] == pytest.approx(float(expected), rel=1e-4)
        assert summary["inertia"] == float(duq.inertia_)
        with pytest.raises(NotFittedError):
            DUQTransform(n_clusters=3).fit_summary()

    def test_empty_clusters_warn_and_take_the_lowest_weight(self):
        from torchrl_duq import DegenerateFitWarning

        # 2 distinct states for 3 clusters: one region holds none, and its count 0 sets c_min
        with pytest.warns(DegenerateFitWarning, match="1 of n_clusters=3 clusters hold no state"):
            duq = DUQTransform(n_clusters=3, sigmoid_range=(-1.0, 1.0), seed=0).fit(torch.tensor([[0.0], [0.0], [0.0], [5.0]]))
        assert sorted(duq.counts_.tolist()) == [0, 1, 3]
        expected = {0: sigmoid(-1.0), 1: sigmoid(-1.0 + 1 / 3 * 2.0), 3: sigmoid(1.0)}
        for c, w in zip(duq.counts_.tolist(), duq.weights_.tolist()):
            assert w == pytest.approx(expected[c], rel=1e-6)

    def test_standardisation_statistics(self):
        td, _, _ = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        obs = td["observation"].double()
        torch.testing.assert_close(duq.loc_, obs.mean(0).float())
        torch.testing.assert_close(duq.scale_, obs.std(0, unbiased=False).float())
        # centroids live in standardised units
        raw = duq.cluster_centers_ * duq.scale_ + duq.loc_
        assert torch.cdist(raw, CENTERS).min(1).values.max() < 0.01

    def test_no_normalisation(self):
        td, _, _ = hand_built()
        duq = DUQTransform(n_clusters=3, normalize=False, seed=0).fit(td)
        # centred (it leaves the regions as they are) but not scaled
        torch.testing.assert_close(duq.loc_, td["observation"].double().mean(0).float())
        assert duq.scale_.tolist() == [1.0, 1.0]
        assert torch.cdist(duq.cluster_centers_ + duq.loc_, CENTERS).min(1).values.max() < 0.01

    def test_far_from_origin_no_normalisation(self):
        # states near 1000 with a spread of 0.05: uncentred float32 scores would cancel
        g = torch.Generator().manual_seed(0)
        centers = 1000.0 + torch.tensor([[0.0, 0.0], [0.3, 0.0], [0.0, 0.3]])
        group = torch.arange(300) % 3
        x = centers[group] + 0.05 * torch.randn(300, 2, generator=g)
        duq = DUQTransform(n_clusters=3, normalize=False, seed=0).fit(x)
        truth = torch.cdist(x.double(), (duq.cluster_centers_ + duq.loc_).double()).argmin(1)
        assert torch.equal(duq.predict(x), truth)
        # the fit itself is the clustering of the same states moved to the origin in float64, where
        # nothing cancels (scikit-learn's, 10 starts): the same partition, inertia and centres
        # (cancelled float32 scores near 1000 would merge or split the groups)
        from sklearn.cluster import KMeans as SkKMeans

        sk = SkKMeans(3, n_init=10, random_state=0).fit((x.double() - 1000.0).numpy())
        labels, ref = duq.predict(x), torch.from_numpy(sk.labels_)
        assert len(set(zip(labels.tolist(), ref.tolist()))) == 3  # one-to-one: the same partition
        assert sorted(duq.counts_.tolist()) == sorted(torch.bincount(ref).tolist()) == [100, 100, 100]
        assert float(duq.inertia_) == pytest.approx(sk.inertia_, rel=1e-4)
        order = [int(ref[labels == j][0]) for j in range(3)]  # scikit-learn's cluster of our cluster j
        torch.testing.assert_close((duq.cluster_centers_ + duq.loc_).double(),
                                   torch.from_numpy(sk.cluster_centers_[order]) + 1000.0, atol=1e-3, rtol=0)
        # equal counts: no region is rarer than another, so every weight is 1 (c_max = c_min)
        torch.testing.assert_close(duq.weights_, torch.ones(3))

    def test_weight_on_current(self):
        td, group, _ = hand_built()
        duq = DUQTransform(n_clusters=3, weight_on="current", seed=0).fit(td)
        torch.testing.assert_close(duq.weight(td), expected_weight(group))
        out = duq(td.clone())
        torch.testing.assert_close(out["next", "reward"].squeeze(1), td["next", "reward"].squeeze(1) * expected_weight(group))

    def test_state_action_features(self):
        td, group, _ = hand_built()
        # actions split the 60-state group in two: 4 clusters of (s, a)
        td["action"] = (torch.arange(100) % 2 * 20.0 * (group == 2)).unsqueeze(1).float()
        duq = DUQTransform(n_clusters=4, features="state_action", normalize=False, seed=0).fit(td)
        assert duq.weight_on == "current"
        assert sorted(duq.counts_.tolist()) == [10, 30, 30, 30]
        feats = torch.cat([td["observation"], td["action"]], 1)
        torch.testing.assert_close(duq.weight(td), duq.weight(feats))
        # c_min = 10, c_max = 30: the small cluster gets sigmoid(-10), the others sigmoid(25)
        expected = torch.where(group == 0, sigmoid(-10.0), sigmoid(25.0))
        torch.testing.assert_close(duq.weight(td), expected.float())

    def test_sigmoid_range_reshape(self):
        td, _, next_group = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        duq.set_sigmoid_range((-1.0, 1.0))
        # x = -1 + (c - 10) / 50 * 2 -> -1, -0.2, 1
        expected = torch.tensor([sigmoid(-1.0), sigmoid(-0.2), sigmoid(1.0)])[next_group]
        torch.testing.assert_close(duq.weight(td), expected)
        # setting the attribute re-shapes too (it once changed the saved range, not the weights)
        duq.sigmoid_range = (-10.0, 25.0)
        torch.testing.assert_close(duq.weight(td), expected_weight(next_group))
        assert duq.fit_summary()["sigmoid_range"] == [-10.0, 25.0]

    def test_dtypes(self):
        td, _, next_group = hand_built()
        td64 = td.clone()
        td64["observation"] = td64["observation"].double()
        td64["next", "observation"] = td64["next", "observation"].double()
        td64["next", "reward"] = td64["next", "reward"].double()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td64)
        out = duq(td64.clone())
        assert out["next", "reward"].dtype == torch.float64
        torch.testing.assert_close(out["next", "reward"].squeeze(1).float(), td["next", "reward"].squeeze(1) * expected_weight(next_group))
        ints = torch.tensor([[0], [0], [0], [5]])
        w = DUQTransform(n_clusters=2, sigmoid_range=(-1.0, 1.0), seed=0).fit(ints).weight(ints)
        torch.testing.assert_close(w, torch.tensor([sigmoid(1.0)] * 3 + [sigmoid(-1.0)]))
        # one-hot bool states (TorchRL's OneHot specs): 10, 30 and 60 of 100 in three places
        group = torch.cat([torch.full((n,), i) for i, n in enumerate(SIZES)])
        one_hot = torch.nn.functional.one_hot(group, 3).bool()
        duq = DUQTransform(n_clusters=3, seed=0).fit(one_hot)
        assert sorted(duq.counts_.tolist()) == list(SIZES)
        torch.testing.assert_close(duq.weight(one_hot), expected_weight(group))

    def test_seed_determinism(self):
        x = torch.randn(2000, 4, generator=torch.Generator().manual_seed(0))
        a = DUQTransform(n_clusters=64, seed=3).fit(x)
        b = DUQTransform(n_clusters=64, seed=3).fit(x)
        assert torch.equal(a.cluster_centers_, b.cluster_centers_)
        assert torch.equal(a.counts_, b.counts_)
        other = DUQTransform(n_clusters=64, seed=4).fit(x)  # the seed is used: another lands elsewhere
        assert not torch.equal(a.cluster_centers_, other.cluster_centers_)

    def test_float64_states_far_from_the_origin_keep_their_groups(self):
        # a float64 column near 1.7e9 (float32's spacing there is 128) in groups 100 apart:
        # rounded before centring, the groups would mix
        g = torch.Generator().manual_seed(0)
        group = torch.arange(300) % 3
        x = 1.7e9 + 100.0 * group.double().unsqueeze(1) + 5.0 * torch.randn(300, 1, generator=g, dtype=torch.float64)
        duq = DUQTransform(n_clusters=3, seed=0).fit(x)
        assert duq.counts_.tolist() == [100, 100, 100]
        labels = duq.predict(x)
        assert all(len(set(labels[group == i].tolist())) == 1 for i in range(3))
        assert len(set(labels.tolist())) == 3

    def test_a_refit_keeps_the_modules_float_dtype(self):
        td, _, _ = hand_built()
        single = DUQTransform(n_clusters=3, seed=0).fit(td)
        for duq in (DUQTransform(n_clusters=3, seed=0).double(), copy.deepcopy(single).double()):
            duq.fit(td)  # .double() before the first fit, or between two
            for name in ("loc_", "scale_", "cluster_centers_", "weights_"):
                assert getattr(duq, name).dtype == torch.float64, name
                torch.testing.assert_close(getattr(duq, name), getattr(single, name).double())
            assert torch.equal(duq.counts_, single.counts_)

    def test_sklearn_backend_matches(self):
        td, _, next_group = hand_built()
        duq = DUQTransform(n_clusters=3, backend="sklearn", seed=0).fit(td)
        torch.testing.assert_close(duq.weight(td), expected_weight(next_group))


class TestCache:
    def test_cached_equals_search(self):
        td, _, _ = hand_built()
        rb = full_buffer(td)
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        codes = rb.storage._storage["next", "duq_cluster"]
        assert torch.equal(codes % 3, duq.predict(td))
        rb.append_transform(duq)
        cached = rb.sample()
        searched = duq.clone()
        searched.cache_key = None
        plain = searched(td[cached["index"]].clone())
        torch.testing.assert_close(cached["next", "reward"], plain["next", "reward"])

    def test_stale_cache_is_not_used(self):
        td, _, _ = hand_built()
        rb = full_buffer(td)
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        rb.append_transform(duq)
        # refit on other data: the buffer's column now belongs to an old fit
        other = torch.cat([td["observation"][:50], 3 * td["observation"][50:]])
        duq.fit(other)
        batch = rb.sample()
        expected = td["next", "reward"][batch["index"]] * duq.weight(td[batch["index"]]).unsqueeze(1)
        torch.testing.assert_close(batch["next", "reward"], expected)

    def test_extend_after_fit_writes_the_column(self):
        td, _, next_group = hand_built()
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200), sampler=SamplerWithoutReplacement(), batch_size=100)
        rb.extend(td[:50])
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)  # fitted on all 100, not on the buffer
        rb.append_transform(duq)
        rb.extend(td[50:])  # inverse pass labels these rows
        codes = rb.storage._storage["next", "duq_cluster"][:100]
        fingerprint = duq._fingerprint(td["next", "observation"], duq._token())
        assert (codes[:50] == 0).all()
        # the multiple of 3 just below 2**62 marks the column as DUQ's; code % 3 is the cluster
        assert torch.equal(codes[50:], (2**62 // 3 * 3) + fingerprint[50:] * 3 + duq.predict(td[50:]))
        assert torch.equal(codes[50:] % 3, duq.predict(td[50:]))
        batch = rb.sample()
        expected = td["next", "reward"][batch["index"]].squeeze(1) * expected_weight(next_group[batch["index"]])
        torch.testing.assert_close(batch["next", "reward"].squeeze(1), expected)

    @pytest.mark.parametrize("where", ["appended", "inserted first"])
    def test_after_a_multi_step_transform(self, where):
        # MultiStepTransform holds its last n steps back on extend, to join them to the next
        # extend's rows. Either way DUQ weighs the n-step reward by W of the state n steps on;
        # appended after it, DUQ writes no column on extend (it would run on the rows before
        # they are folded) and says how to keep one
        from torchrl.envs.transforms import MultiStepTransform

        td, _, next_group = hand_built()
        td["next", "terminated"] = td["next", "done"].clone()
        td["next", "truncated"] = td["next", "done"].clone()
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=SamplerWithoutReplacement(), batch_size=97,
                                    transform=MultiStepTransform(n_steps=3, gamma=0.9))
        rb.extend(td[:50])
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            rb.append_transform(duq) if where == "appended" else rb.insert_transform(0, duq)
            rb.extend(td[50:])
        assert len(rb) == 97
        r, t = td["next", "reward"].squeeze(1), torch.arange(97)
        n_step = r[t] + 0.9 * r[t + 1] + 0.81 * r[t + 2]
        batch = rb.sample()
        i = batch["index"]
        torch.testing.assert_close(batch["next", "observation"], td["next", "observation"][i + 2])
        torch.testing.assert_close(batch["next", "reward_original"].squeeze(1), n_step[i])
        torch.testing.assert_close(batch["next", "reward"].squeeze(1), n_step[i] * expected_weight(next_group[i + 2]))
        stored = rb.storage._storage
        messages = [str(w.message) for w in caught]
        if where == "appended":
            assert ("next", "duq_cluster") not in stored.keys(True)
            assert len(messages) == 1 and "MultiStepTransform comes before this DUQTransform" in messages[0]
            assert "rb.insert_transform(0, duq)" in messages[0]
        else:
            codes = stored["next", "duq_cluster"][:97]
            assert (codes[:47] == 0).all()  # stored before the fit (on the TensorDict: no column)
            assert torch.equal(codes[47:] % 3, duq.predict(td[49:99]))
            assert messages == []

    def test_per_step_weights_in_an_n_step_sum_by_shaping_before_folding(self):
        # the documented way to weigh each step of an n-step reward by W of its own s' (the
        # paper's Eq. 7 per step): shape the transitions (duq(td)) and extend them into the
        # buffer whose MultiStepTransform folds them
        from torchrl.envs.transforms import MultiStepTransform

        td, _, next_group = hand_built()
        td["next", "terminated"] = td["next", "done"].clone()
        td["next", "truncated"] = td["next", "done"].clone()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=SamplerWithoutReplacement(), batch_size=97,
                                    transform=MultiStepTransform(n_steps=3, gamma=0.9))
        rb.extend(duq(td))
        shaped = td["next", "reward"].squeeze(1) * expected_weight(next_group)
        t = torch.arange(97)
        batch = rb.sample()
        i = batch["index"]
        torch.testing.assert_close(
            batch["next", "reward"].squeeze(1), (shaped[t] + 0.9 * shaped[t + 1] + 0.81 * shaped[t + 2])[i]
        )

    def test_circular_overwrite_without_inverse_pass(self):
        # rows rewritten before the transform is on the buffer keep old codes:
        # their fingerprints no longer match, so they are searched, not trusted
        td, _, _ = hand_built()
        rb = full_buffer(td)
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        other, _, _ = hand_built(seed=1)
        other["next", "observation"] = other["next", "observation"].flip(0)
        rb.extend(other)  # the buffer is full: overwrites every row
        rb.append_transform(duq)
        with pytest.warns(UserWarning, match="None of the 100 sampled rows.*If the stored data were replaced, or another.*the weights are right"):
            batch = rb.sample()
        # the new rows' s' (fitted on the old rows' states, whose groups the new ones share)
        new_next_group = hand_built(seed=1)[2].flip(0)
        expected = batch["next", "reward_original"] * expected_weight(new_next_group[batch["index"]]).unsqueeze(1)
        torch.testing.assert_close(batch["next", "reward"], expected)
        assert not torch.equal(duq.weight(batch), duq.weight(td[batch["index"]]))

    @pytest.mark.parametrize("features", ["state", "state_action"])
    def test_current_state_column(self, features):
        td, group, _ = hand_built()
        rb = full_buffer(td)
        duq = DUQTransform(n_clusters=3, weight_on="current", features=features, seed=0).fit(rb)
        assert "duq_cluster" in rb.storage._storage.keys() and ("next", "duq_cluster") not in rb.storage._storage.keys(True)
        rb.append_transform(duq)
        batch = rb.sample()
        expected = batch["next", "reward_original"] * duq.weight(batch).unsqueeze(1)
        torch.testing.assert_close(batch["next", "reward"], expected)
        if features == "state":  # W(s): the group of each row's own state
            torch.testing.assert_close(duq.weight(batch), expected_weight(group[batch["index"]]))
        searched = DUQTransform(n_clusters=3, weight_on="current", features=features, cache_key=None)
        searched.load_state_dict(duq.state_dict())
        torch.testing.assert_close(searched(td[batch["index"]].clone())["next", "reward"], batch["next", "reward"])

    def test_refit_on_the_same_buffer_and_a_loaded_clone(self):
        td, _, next_group = hand_built()
        rb = full_buffer(td)
        first = DUQTransform(n_clusters=3, seed=0).fit(rb)
        clone = DUQTransform(n_clusters=3)
        clone.load_state_dict(first.state_dict())
        rb.append_transform(clone)
        batch = rb.sample()
        torch.testing.assert_close(batch["next", "reward"], batch["next", "reward_original"] * first.weight(batch).unsqueeze(1))
        # the hand-built rewards times the weights of the s' groups (10, 30, 60 states: Eq. 7)
        shaped = td["next", "reward"][batch["index"]].squeeze(1) * expected_weight(next_group[batch["index"]])
        torch.testing.assert_close(batch["next", "reward"].squeeze(1), shaped)
        # a refit (another seed and range) replaces the column; the clone's codes no longer pass,
        # and it searches every row, without the warning meant for a column of other states
        second = DUQTransform(n_clusters=3, sigmoid_range=(-1.0, 1.0), seed=1).fit(rb)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            batch = rb.sample()
        torch.testing.assert_close(batch["next", "reward"], batch["next", "reward_original"] * clone.weight(batch).unsqueeze(1))
        # still the first fit's weights (range (-10, 25)), not those of the refit's range (-1, 1)
        shaped = td["next", "reward"][batch["index"]].squeeze(1) * expected_weight(next_group[batch["index"]])
        torch.testing.assert_close(batch["next", "reward"].squeeze(1), shaped)
        assert second.fit_token_ != clone.fit_token_

    def test_a_fit_of_other_n_clusters_replaces_the_column_unless_given_its_own(self, monkeypatch):
        # two DUQs of other K fitted on one buffer share the column by default: the later fit's
        # replaces the earlier's, which then searches (right weights) and says why, naming the
        # refit among the causes; with a cache_key each, both keep their look-up
        td, _, next_group = hand_built()
        rb = full_buffer(td)
        first = DUQTransform(n_clusters=3, seed=0).fit(rb)
        DUQTransform(n_clusters=4, seed=0).fit(rb)
        rb.append_transform(first)
        with pytest.warns(UserWarning, match=r"None of the 100 sampled rows.*or another DUQTransform \(other "
                          r"n_clusters or features\) was fitted on this buffer since.*label\(rb\) restores"):
            batch = rb.sample()
        torch.testing.assert_close(batch["next", "reward"].squeeze(1),
                                   td["next", "reward"][batch["index"]].squeeze(1) * expected_weight(next_group[batch["index"]]))
        rb = full_buffer(td)
        first = DUQTransform(n_clusters=3, seed=0, cache_key="duq_k3").fit(rb)
        second = DUQTransform(n_clusters=4, seed=0, cache_key="duq_k4").fit(rb)
        stored = rb.storage._storage
        assert torch.equal(stored["next", "duq_k3"] % 3, first.predict(td))
        assert torch.equal(stored["next", "duq_k4"] % 4, second.predict(td))
        rb.append_transform(first)
        monkeypatch.setattr(DUQTransform, "_assign", lambda *a: pytest.fail("searched a labelled batch"))
        sample_shaped_silently(rb, td, next_group)

    @pytest.mark.parametrize("weight_on", ["next", "current"])
    def test_label_writes_a_loaded_fits_column(self, weight_on, monkeypatch):
        td, _, _ = hand_built()
        fitted_rb, fresh_rb = full_buffer(td), full_buffer(td)
        fitted = DUQTransform(n_clusters=3, weight_on=weight_on, seed=0).fit(fitted_rb)
        key = ("next", "duq_cluster") if weight_on == "next" else "duq_cluster"
        loaded = DUQTransform(n_clusters=3, weight_on=weight_on)
        loaded.load_state_dict(fitted.state_dict())
        assert key not in fresh_rb.storage._storage.keys(True)
        assert loaded.label(fresh_rb) is loaded
        # the column the fit wrote on its own buffer, value for value
        assert torch.equal(fresh_rb.storage._storage[key], fitted_rb.storage._storage[key])
        fresh_rb.append_transform(loaded)
        monkeypatch.setattr(DUQTransform, "_assign", lambda *a: pytest.fail("searched a labelled batch"))
        batch = fresh_rb.sample()
        torch.testing.assert_close(batch["next", "reward"].squeeze(1), td["next", "reward"][batch["index"]].squeeze(1)
                                   * fitted.weights_[batch[key][...] % 3])
        with pytest.raises(NotFittedError):
            DUQTransform(n_clusters=3).label(fresh_rb)

    def test_fingerprint_of_the_cpu_matrix_product_is_the_wrapped_sum_cuda_takes(self):
        # the CPU path hashes with torch.mv, CUDA (no integer matmul) with a product and a sum: the
        # same wrapped int64 arithmetic, so a column written on one device is read on the other
        duq = DUQTransform(n_clusters=1024)
        features = torch.randn(500, 17, generator=torch.Generator().manual_seed(0)) * 100
        token = 123456789
        got = duq._fingerprint(features, token)
        bits = features.contiguous().view(torch.int32).to(torch.int64)
        mult = duq.__dict__["_fp_mult"]
        mask = (1 << (62 - 1024 .bit_length())) - 1
        expected = (bits * mult).sum(-1).add(token * 0x9E3779B97F4A7C15 % 2**62).bitwise_and(mask)
        assert torch.equal(got, expected)
        assert got.unique().numel() == 500 and 2**62 + int(got.max()) * 1024 + 1023 < 2**63  # codes fit in int64
        # the two ways (CPU's matrix product, CUDA's product and sum) run here on CPU tensors
        from torchrl_duq.transform import _hash_rows

        wrapped = (bits * mult).sum(-1)
        assert torch.equal(_hash_rows(bits.clone(), mult, matmul=True), wrapped)
        assert torch.equal(_hash_rows(bits.clone(), mult, matmul=False), wrapped)

    def test_split_trajectories_padding_is_no_state(self):
        # TorchRL's padded-trajectory layout (split_trajectories; split_trajs=True of its datasets and
        # collectors): [trajectories, max_len] with zeros after each end and a "mask". Fitted as
        # states, the zeros would make a region of their own; DUQ fits the valid rows only.
        from torchrl.collectors.utils import split_trajectories

        td, _, next_group = hand_built()
        td["next", "done"][[9, 19, 99]] = True  # episodes of 10, 10 and 80 steps
        split = split_trajectories(td)
        assert split.shape == (3, 80) and int(split["mask"].sum()) == 100
        flat = DUQTransform(n_clusters=3, seed=0).fit(td)
        for data in (split, full_buffer(split)):
            duq = DUQTransform(n_clusters=3, seed=0).fit(data)
            assert torch.equal(duq.counts_, flat.counts_) and duq.counts_.sum() == 100
            torch.testing.assert_close(duq.loc_, flat.loc_, rtol=0, atol=0)
            torch.testing.assert_close(duq.weights_, flat.weights_, rtol=0, atol=0)
        rb = full_buffer(split)
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        assert ("next", "duq_cluster") not in rb.storage._storage.keys(True)  # its rows hold padding
        rb.append_transform(duq)
        batch = rb.sample()  # whole trajectories; each valid step weighed by W(s') of its s'
        mask = batch["mask"]
        rows = hand_built_rows(batch[mask])
        expected = td["next", "reward"][rows].squeeze(1) * expected_weight(next_group[rows])
        torch.testing.assert_close(batch["next", "reward"][mask].squeeze(1), expected)
        assert not batch["next", "reward"][~mask].any()

    def test_bad_next_states_are_named_at_fit_without_a_column(self, tmp_path):
        td, _, _ = hand_built()
        td["next", "observation"][7, 1] = float("nan")
        for data, kwargs in ((full_buffer(td, storage=LazyMemmapStorage(100, scratch_dir=tmp_path)), {}),
                             (full_buffer(td), {"cache_key": None}), (td, {})):
            duq = DUQTransform(n_clusters=3, seed=0, **kwargs)
            with pytest.raises(ValueError, match=r"1 of 100 next states contain NaN or inf \(first at row 7\)"):
                duq.fit(data)
            assert not duq.is_fitted
        # weighing s (weight_on="current"), s' is never read
        assert DUQTransform(n_clusters=3, seed=0, weight_on="current").fit(td).is_fitted

    def test_extended_rows_of_another_buffers_unwritten_column_are_coded(self):
        # a DUQ fitted on a TensorDict leaves rows without codes (0) in a buffer's column; a slice
        # of them extended into another DUQ buffer is its own kind of column, not the user's
        td, _, next_group = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        part = td[:10].clone()
        part["next", "duq_cluster"] = torch.zeros(10, dtype=torch.int64)
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=10, sampler=SamplerWithoutReplacement())
        rb.append_transform(duq)
        rb.extend(part)
        codes = rb.storage._storage["next", "duq_cluster"]
        assert (codes != 0).all()
        torch.testing.assert_close(codes % 3, duq.predict(td["next", "observation"][:10]))
        batch = rb.sample()
        expected = td["next", "reward"][batch["index"]].squeeze(1) * expected_weight(next_group[batch["index"]])
        torch.testing.assert_close(batch["next", "reward"].squeeze(1), expected)
        # a non-zero integer column that is no DUQ code stays refused
        part["next", "duq_cluster"] = torch.arange(10)
        with pytest.raises(ValueError, match="data being extended hold .* not a DUQ cluster column"):
            rb.extend(part)

    def test_memmap_storage_is_left_untouched(self, tmp_path):
        td, _, next_group = hand_built()
        from tensordict import MemoryMappedTensor

        rb = full_buffer(td, storage=LazyMemmapStorage(100, scratch_dir=tmp_path))
        assert isinstance(rb.storage._storage["next", "observation"], MemoryMappedTensor)
        files = sorted(p.name for p in tmp_path.rglob("*"))
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        assert sorted(p.name for p in tmp_path.rglob("*")) == files
        assert ("next", "duq_cluster") not in rb.storage._storage.keys(True)
        rb.append_transform(duq)
        batch = rb.sample()
        expected = td["next", "reward"][batch["index"]].squeeze(1) * expected_weight(next_group[batch["index"]])
        torch.testing.assert_close(batch["next", "reward"].squeeze(1), expected)


def test_a_transform_moved_before_its_fit_fits_where_it_was_moved(monkeypatch):
    # duq.to(device).fit(rb), the PyTorch habit: its empty buffers went there, so the fit goes
    # there too ("meta" stands in for a GPU; the k-means is stopped before it would compute)
    import torchrl_duq.transform as transform_mod

    class Stop(Exception):
        pass

    seen = []

    def fit_centers(z, n_clusters, *, device=None, **kwargs):
        seen.append((z.device.type, torch.device(device).type))
        raise Stop

    monkeypatch.setattr(transform_mod, "fit_centers", fit_centers)
    td, _, _ = hand_built()
    for duq, where in ((DUQTransform(n_clusters=3).to("meta"), "meta"), (DUQTransform(n_clusters=3), "cpu"),
                       (DUQTransform(n_clusters=3, device="cpu").to("meta"), "cpu")):  # device= wins
        with pytest.raises(Stop):
            duq.fit(td)
        assert seen.pop() == (where, where) and not duq.is_fitted


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_storage_matches_cpu(monkeypatch):
    td, _, next_group = hand_built()
    rb = full_buffer(td.to("cuda"), storage=LazyTensorStorage(100, device="cuda"))
    duq = DUQTransform(n_clusters=3, seed=0).fit(rb)  # the cluster column's fingerprint runs on CUDA
    assert duq.cluster_centers_.device.type == "cuda"
    assert rb.storage._storage["next", "duq_cluster"].device.type == "cuda"
    rb.append_transform(duq)
    # every row's fingerprint checks out on CUDA: sampling reads the column and searches nothing
    monkeypatch.setattr(DUQTransform, "_assign", lambda *a, **k: pytest.fail("a CUDA column's rows were searched"))
    batch = rb.sample()
    idx = batch["index"].cpu()
    expected = td["next", "reward"][idx].squeeze(1) * expected_weight(next_group[idx])
    torch.testing.assert_close(batch["next", "reward"].squeeze(1).cpu(), expected)


class TestStateDict:
    def test_round_trip(self, tmp_path):
        td, _, _ = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        fresh = DUQTransform(n_clusters=3)
        assert not fresh.is_fitted
        fresh.load_state_dict(duq.state_dict())
        assert fresh.is_fitted
        for name in ("loc_", "scale_", "cluster_centers_", "counts_", "weights_", "inertia_", "n_iter_", "fit_token_"):
            assert torch.equal(getattr(fresh, name), getattr(duq, name))
        torch.testing.assert_close(fresh.weight(td), duq.weight(td))
        path = tmp_path / "duq.pt"
        torch.save(duq, path)
        loaded = torch.load(path, weights_only=False)
        torch.testing.assert_close(loaded.weight(td), duq.weight(td))
        moved = duq.to(torch.device("cpu"))
        assert moved.cluster_centers_.device.type == "cpu"

    def test_load_checks_the_configuration_first(self):
        td, _, _ = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        with pytest.raises(ValueError, match="weight_on='next' \\(this transform: 'current'\\)"):
            DUQTransform(n_clusters=3, weight_on="current").load_state_dict(duq.state_dict())
        other = DUQTransform(n_clusters=4, seed=0).fit(torch.randn(50, 2))
        before = {k: v.clone() for k, v in other.state_dict().items() if isinstance(v, torch.Tensor)}
        with pytest.raises(ValueError, match="n_clusters=3 \\(this transform: 4\\)"):
            other.load_state_dict(duq.state_dict())
        for k, v in other.state_dict().items():
            if isinstance(v, torch.Tensor):
                assert torch.equal(v, before[k])  # nothing was half-loaded
        ranged = DUQTransform(n_clusters=3, seed=0, sigmoid_range=(-1.0, 1.0))
        with pytest.warns(UserWarning, match=r"sigmoid_range \(-10.0, 25.0\) replaces this transform's \(-1.0, 1.0\)") as record:
            ranged.load_state_dict(duq.state_dict())
        assert record[0].filename == __file__  # the user's call, not torch's module.py
        assert ranged.sigmoid_range == (-10.0, 25.0)  # the loaded weights' range
        torch.testing.assert_close(ranged.weights_, duq.weights_, rtol=0, atol=0)

    def test_a_partial_fit_is_not_loaded(self):
        # strict=False would load the part, and the transform would call itself fitted
        td, _, _ = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        partial = {k: v for k, v in duq.state_dict().items() if k != "weights_"}
        other = DUQTransform(n_clusters=3, seed=1).fit(td[:50])
        before = {k: v.clone() for k, v in other.state_dict().items() if isinstance(v, torch.Tensor)}
        for target in (DUQTransform(n_clusters=3), other):
            with pytest.raises(ValueError, match="This state_dict holds part of a fit: weights_ is missing or empty"):
                target.load_state_dict(partial, strict=False)
        assert all(torch.equal(v, before[k]) for k, v in other.state_dict().items() if isinstance(v, torch.Tensor))
        partial["weights_"] = torch.empty(0)
        with pytest.raises(ValueError, match="weights_ is missing or empty"):
            DUQTransform(n_clusters=3).load_state_dict(partial)

    def test_a_clone_owns_its_fit(self):
        # TorchRL's Transform.clone shares tensors: loading into the clone changed the original
        td, _, next_group = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        clone = duq.clone()
        torch.testing.assert_close(clone.weight(td), expected_weight(next_group))
        clone.weights_.mul_(0)  # the clone's own tensors (TorchRL's clone shares them)
        torch.testing.assert_close(duq.weight(td), expected_weight(next_group))
        clone = duq.clone()
        clone.load_state_dict(DUQTransform(n_clusters=3, seed=1).fit(torch.randn(50, 2)).state_dict())
        torch.testing.assert_close(duq.weight(td), expected_weight(next_group))
        assert not torch.equal(clone.cluster_centers_, duq.cluster_centers_)

    def test_unfitted_saves_copies_and_loads(self, tmp_path):
        td, _, _ = hand_built()
        # a checkpoint taken before the fit: the transform alone, in a Compose, in an env
        assert all(v.numel() == 0 for k, v in DUQTransform(n_clusters=3).state_dict().items() if k != "_extra_state")
        Compose(DUQTransform(n_clusters=3)).state_dict()
        TransformedEnv(ContinuousActionVecMockEnv(), DUQTransform(n_clusters=3)).state_dict()
        copied = copy.deepcopy(DUQTransform(n_clusters=3, seed=0))
        assert not copied.is_fitted
        torch.testing.assert_close(copied.fit(td).weight(td), DUQTransform(n_clusters=3, seed=0).fit(td).weight(td))
        torch.save(DUQTransform(n_clusters=3), tmp_path / "unfitted.pt")
        assert not torch.load(tmp_path / "unfitted.pt", weights_only=False).is_fitted
        # loading an unfitted state_dict unfits; loading the fit back restores it
        fitted = DUQTransform(n_clusters=3, seed=0).fit(td)
        fit_state = copy.deepcopy(fitted.state_dict())
        fitted.load_state_dict(DUQTransform(n_clusters=3).state_dict())
        assert not fitted.is_fitted and not hasattr(fitted, "counts_")
        fitted.load_state_dict(fit_state)
        assert fitted.is_fitted and sorted(fitted.counts_.tolist()) == list(SIZES)

    def test_double_precision_module(self):
        td, _, _ = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        expected = duq.weight(td)
        doubled = copy.deepcopy(duq).double()
        assert doubled.cluster_centers_.dtype == torch.float64
        torch.testing.assert_close(doubled.weight(td).float(), expected)
        # cast after the fit, the weights are recomputed at float64 (not float32's values in float64)
        assert torch.equal(doubled.weights_, counts_to_weights(duq.counts_, duq.sigmoid_range, dtype=torch.float64))
        assert torch.equal(copy.deepcopy(doubled).float().weights_, duq.weights_)  # and back
        doubled.sigmoid_range = (-1.0, 1.0)  # re-shaped weights keep the module's dtype (were float32)
        assert doubled.weights_.dtype == torch.float64
        # and its precision: the float64 sigmoid, not float32's rounded to float64 (~2e-8 off)
        exact = counts_to_weights(duq.counts_, (-1.0, 1.0), dtype=torch.float64)
        assert torch.equal(doubled.weights_, exact) and not torch.equal(exact, counts_to_weights(duq.counts_, (-1.0, 1.0)).double())
        refit = DUQTransform(n_clusters=3, seed=0, sigmoid_range=(-1.0, 1.0)).double().fit(td)
        assert torch.equal(refit.weights_, exact)

    def test_load_keeps_a_fitted_modules_dtype_and_old_pickles_load(self):
        td, _, _ = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        doubled = copy.deepcopy(duq).double()
        doubled.load_state_dict(duq.state_dict())  # float32 values into a float64 module
        assert doubled.cluster_centers_.dtype == torch.float64 and doubled.counts_.dtype == torch.int64
        # unfitted too, as PyTorch loads into a cast module (it went back to float32 before)
        unfitted = DUQTransform(n_clusters=3).double()
        unfitted.load_state_dict(duq.state_dict())
        assert torch.equal(unfitted.weights_, counts_to_weights(duq.counts_, duq.sigmoid_range, dtype=torch.float64))
        assert [getattr(unfitted, n).dtype for n in ("loc_", "scale_", "cluster_centers_", "weights_", "inertia_")] == [
            torch.float64] * 5 and unfitted.counts_.dtype == torch.int64
        single = DUQTransform(n_clusters=3)
        single.load_state_dict(unfitted.state_dict())  # and a float32 module keeps float32 (the inertia is float64)
        assert [getattr(single, n).dtype for n in ("cluster_centers_", "weights_", "inertia_")] == [
            torch.float32, torch.float32, torch.float64]
        torch.testing.assert_close(single.weight(td), duq.weight(td))
        # a module pickled when sigmoid_range was a plain attribute
        import pickle

        old = copy.deepcopy(duq)
        old.__dict__["sigmoid_range"] = old.__dict__.pop("_sigmoid_range")
        loaded = pickle.loads(pickle.dumps(old))
        assert loaded.sigmoid_range == (-10.0, 25.0) and "sigmoid_range=(-10.0, 25.0)" in repr(loaded)
        torch.testing.assert_close(loaded.weight(td), duq.weight(td))

    def test_a_partial_load_of_the_range_alone_reshapes_the_counts_kept(self):
        # TorchRL's EnvCreator loads a state_dict whose tensors it removed (strict=False): the range
        # was set and the weights kept, so that sigmoid_range, fit_summary and state_dict told of another
        td, _, _ = hand_built()
        saved = DUQTransform(n_clusters=3, seed=0, sigmoid_range=(-1.0, 1.0)).fit(td)
        duq = saved.clone()
        duq.sigmoid_range = (-10.0, 25.0)
        with pytest.warns(UserWarning, match=r"The state_dict's sigmoid_range \(-1.0, 1.0\) replaces this transform's "
                          r"\(-10.0, 25.0\), and re-shapes its counts \(the state_dict holds no fit"):
            duq.load_state_dict({"_extra_state": saved.state_dict()["_extra_state"]}, strict=False)
        assert duq.sigmoid_range == (-1.0, 1.0) and torch.equal(duq.weights_, saved.weights_)
        # with the fit, the loaded weights are the fit's own (not re-shaped), as before
        other = DUQTransform(n_clusters=3, seed=1, sigmoid_range=(-1.0, 1.0)).fit(td)
        with pytest.warns(UserWarning, match=r"The loaded fit's sigmoid_range \(-1.0, 1.0\) replaces"):
            fresh = DUQTransform(n_clusters=3)
            fresh.load_state_dict(other.state_dict())
        assert torch.equal(fresh.weights_, other.weights_)

    def test_rb_state_dict_carries_the_fit(self):
        td, _, _ = hand_built()
        rb = full_buffer(td)
        rb.append_transform(DUQTransform(n_clusters=3, seed=0).fit(rb))
        # TorchRL's buffer state_dict holds the storage, not the transforms:
        # the fit travels with the buffer's transform
        state = rb.transform.state_dict()
        fresh = Compose(DUQTransform(n_clusters=3))
        fresh.load_state_dict(state)
        torch.testing.assert_close(fresh[0].weight(td), rb.transform[0].weight(td))


class TestReplayBuffers:
    @pytest.mark.parametrize("cls", [ReplayBuffer, TensorDictReplayBuffer])
    def test_buffer_classes(self, cls):
        td, _, next_group = hand_built()
        rb = cls(storage=LazyTensorStorage(100), batch_size=100, sampler=SamplerWithoutReplacement())
        rb.extend(td)
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        rb.append_transform(duq)
        batch = rb.sample()
        # weights are recovered from s' whichever rows were drawn (a ReplayBuffer returns no
        # "index": each row is told by its original reward)
        w = batch["next", "reward"] / batch["next", "reward_original"]
        torch.testing.assert_close(w.squeeze(1), expected_weight(next_group[hand_built_rows(batch)]))
        assert sorted(set(round(v, 6) for v in w.squeeze(1).tolist())) == sorted(round(v, 6) for v in WEIGHTS)

    @pytest.mark.parametrize("storage", [LazyTensorStorage, LazyMemmapStorage])
    def test_a_buffer_saved_with_dumps_loads_back_its_fit(self, tmp_path, storage):
        # TorchRL's rb.dumps saves the transforms' state_dict; rb.loads puts the fit back into an
        # unfitted DUQ of a new buffer, and its cluster column (written on a tensor storage) with
        # the storage
        def new_storage(name):
            return storage(100) if storage is LazyTensorStorage else storage(100, scratch_dir=tmp_path / name)

        td, _, next_group = hand_built()
        rb = full_buffer(td, storage=new_storage("saved"))
        rb.append_transform(DUQTransform(n_clusters=3, seed=0).fit(rb))
        rb.dumps(tmp_path / "rb")
        loaded = TensorDictReplayBuffer(storage=new_storage("loaded"), sampler=SamplerWithoutReplacement(), batch_size=100)
        loaded.append_transform(DUQTransform(n_clusters=3, seed=0))
        loaded.loads(tmp_path / "rb")
        duq = loaded.transform[0]
        assert duq.is_fitted and sorted(duq.counts_.tolist()) == list(SIZES)
        assert (("next", "duq_cluster") in loaded.storage[:].keys(True)) == (storage is LazyTensorStorage)
        batch = loaded.sample()
        idx = batch["index"]
        torch.testing.assert_close(batch["next", "reward"].squeeze(1),
                                   td["next", "reward"][idx].squeeze(1) * expected_weight(next_group[idx]))

    def test_compose(self):
        td, _, next_group = hand_built()
        rb = full_buffer(td)
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        rb.append_transform(Compose(duq, RewardScaling(loc=0.0, scale=2.0, in_keys=[("next", "reward")])))
        batch = rb.sample()
        idx = batch["index"]
        expected = 2.0 * td["next", "reward"][idx].squeeze(1) * expected_weight(next_group[idx])
        torch.testing.assert_close(batch["next", "reward"].squeeze(1), expected)

    def test_a_batch_shaped_before_is_refused(self):
        # appended twice (a re-run notebook cell), the weight was applied twice and the
        # kept original overwritten by the shaped reward; now it is an error naming the fix
        td, _, _ = hand_built()
        rb = full_buffer(td)
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        rb.append_transform(duq)
        batch = rb.sample()
        rb.append_transform(duq.clone())
        with pytest.raises(ValueError, match=r"already holds \('next', 'reward_original'\).*Append the transform once.*restore the original reward"):
            rb.sample()
        # a shaped batch passed through again: refused before anything is written
        again = batch.clone()
        with pytest.raises(ValueError, match="shaped before"):
            duq(again)
        assert (again == batch).all()
        # without the kept entry, a batch is shaped as any other
        fresh = batch.exclude(("next", "reward_original"))
        torch.testing.assert_close(duq(fresh.clone())["next", "reward"], fresh["next", "reward"] * duq.weight(fresh).unsqueeze(1))

    def test_shaped_data_extended_into_a_duq_buffer_are_refused_before_anything_is_written(self):
        # stored, the kept-original column made every later sample fail as shaped before (the rows
        # written earlier holding 0 there), so that one extend broke the buffer
        td, _, next_group = hand_built()
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200), sampler=SamplerWithoutReplacement(), batch_size=10)
        rb.extend(td)
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        rb.append_transform(duq)
        shaped = duq(td[:5])
        for data in (shaped, rb.sample()):
            with pytest.raises(ValueError, match=r"hold \('next', 'reward_original'\).*nothing was written.*td.exclude") as error:
                rb.extend(data)
        assert len(rb) == 100 and ("next", "reward_original") not in rb.storage._storage.keys(True)
        # the fix the error names, run as it is written (its exclude is not in place: it said
        # td.exclude(...), which left td as it was and the extend refused again)
        fix = str(error.value).split("Restore the original reward (", 1)[1].split(") before extending", 1)[0]
        assert fix == "td.set(('next', 'reward'), td.get(('next', 'reward_original'))), then td = td.exclude(('next', 'reward_original'))"
        scope = {"td": shaped}
        for statement in fix.split(", then "):
            exec(statement, scope)
        rb.extend(scope["td"])
        assert len(rb) == 105
        batch = rb.sample()
        idx = batch["index"]
        rows = torch.cat([td["next", "reward"], td["next", "reward"][:5]])[idx].squeeze(1)
        groups = torch.cat([next_group, next_group[:5]])[idx]
        torch.testing.assert_close(batch["next", "reward"].squeeze(1), rows * expected_weight(groups))

    def test_storage_unchanged_by_sampling(self):
        td, _, _ = hand_built()
        rb = full_buffer(td)
        rb.append_transform(DUQTransform(n_clusters=3, seed=0).fit(rb))
        for _ in range(3):
            rb.sample()
        torch.testing.assert_close(rb.storage._storage["next", "reward"], td["next", "reward"])

    @pytest.mark.parametrize("original_reward_key", [("next", "reward_original"), None])
    def test_indexing_a_full_buffer_leaves_the_storage_alone(self, original_reward_key):
        # TorchRL 0.15's rb[:] on a full buffer hands the transforms the storage's own TensorDict:
        # shaping it in place rewrote the stored rewards (every later sample then refused as shaped
        # before, or, keeping no original, weighed W^k after k looks)
        td, _, next_group = hand_built()
        rb = full_buffer(td)
        rb.append_transform(DUQTransform(n_clusters=3, seed=0, original_reward_key=original_reward_key).fit(rb))
        stored = rb.storage._storage
        before = stored.clone()
        for _ in range(3):
            out = rb[:]
            torch.testing.assert_close(out["next", "reward"].squeeze(1), td["next", "reward"].squeeze(1) * expected_weight(next_group))
        assert (stored == before).all() and ("next", "reward_original") not in stored.keys(True)
        batch = rb.sample()  # and sampling still works
        expected = td["next", "reward"][batch["index"]].squeeze(1) * expected_weight(next_group[batch["index"]])
        torch.testing.assert_close(batch["next", "reward"].squeeze(1), expected)

    def test_fit_on_states_the_buffers_transforms_make(self):
        # a state key made by the buffer's transforms (RenameTransform, CatTensors) is not in the
        # storage: fit read the storage and refused the key that sampling shows
        from torchrl.envs import RenameTransform

        td, _, next_group = hand_built()
        rb = full_buffer(td)
        rb.append_transform(RenameTransform(["observation", ("next", "observation")], ["obs", ("next", "obs")]))
        duq = DUQTransform(n_clusters=3, seed=0, state_key="obs").fit(rb)
        torch.testing.assert_close(duq.loc_, td["observation"].mean(0))
        rb.append_transform(duq)
        batch = rb.sample()
        torch.testing.assert_close((batch["next", "reward"] / batch["next", "reward_original"]).squeeze(1),
                                   expected_weight(next_group[batch["index"]]))

    def test_a_transform_making_the_states_but_not_the_next_ones_is_refused_at_fit(self):
        # CatTensors of s's parts alone: sampling would lack s' and blame state_key; fit says it,
        # before the transform or the storage changes
        from torchrl.envs import CatTensors

        td, _, next_group = hand_built()
        td["x"], td["y"] = td["observation"][:, :1], td["observation"][:, 1:]
        td["next", "x"], td["next", "y"] = td["next", "observation"][:, :1], td["next", "observation"][:, 1:]
        rb = full_buffer(td)
        rb.append_transform(CatTensors(in_keys=["x", "y"], out_key="obs", del_keys=False))
        duq = DUQTransform(n_clusters=3, seed=0, state_key="obs")
        with pytest.raises(ValueError, match=r"make the states 'obs' but not the next states \('next', 'obs'\).*"
                           r"out_key=\('next', 'obs'\).*weight_on='current'"):
            duq.fit(rb)
        assert not duq.is_fitted and ("next", "duq_cluster") not in rb.storage._storage.keys(True)
        current = DUQTransform(n_clusters=3, seed=0, state_key="obs", weight_on="current").fit(rb)  # needs s alone
        torch.testing.assert_close(current.loc_, td["observation"].mean(0))
        rb.append_transform(CatTensors(in_keys=[("next", "x"), ("next", "y")], out_key=("next", "obs"), del_keys=False))
        rb.append_transform(DUQTransform(n_clusters=3, seed=0, state_key="obs").fit(rb))
        batch = rb.sample()
        torch.testing.assert_close((batch["next", "reward"] / batch["next", "reward_original"]).squeeze(1),
                                   expected_weight(next_group[batch["index"]]))

    def test_a_state_changing_transform_added_after_fit_warns_once(self):
        from torchrl.envs import ObservationNorm

        td, _, _ = hand_built()
        rb = full_buffer(td)
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            Compose(duq.clone())(rb.sample())  # the column matches the stored states: no warning
        rb.append_transform(ObservationNorm(loc=5.0, scale=2.0, in_keys=["observation", ("next", "observation")]))
        rb.append_transform(duq)
        with pytest.warns(UserWarning, match=r"ObservationNorm comes before this DUQTransform.*writes \('next', 'observation'\), but.*Fit again after adding it") as record:
            rb.sample()
        assert len(record) == 1 and record[0].filename == __file__  # (the column's own check says no more)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            rb.sample()  # once per transform

    @pytest.mark.parametrize("fit_on", ["buffer", "storage"])
    def test_a_state_changing_transform_added_after_fit_warns_without_a_column(self, tmp_path, fit_on):
        # a memory-mapped storage holds no cluster column, whose check was the only one: the weights
        # of normalised states against centroids of raw ones came without a word
        td, _, _ = hand_built()
        rb = full_buffer(td, storage=LazyMemmapStorage(100, scratch_dir=tmp_path))
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb if fit_on == "buffer" else rb.storage)
        assert ("next", "duq_cluster") not in rb.storage._storage.keys(True)
        rb.append_transform(ObservationNorm(loc=5.0, scale=2.0, in_keys=["observation", ("next", "observation")]))
        rb.append_transform(duq)
        with pytest.warns(UserWarning, match="ObservationNorm comes before this DUQTransform.*clustered the states as stored"):
            rb.sample()

    def test_next_states_a_compact_buffer_leaves_nan_are_refused_at_fit_naming_weight_on_current(self):
        # TorchRL's NextStateReconstructor rebuilds s' from the next row and leaves NaN at each
        # trajectory's end: the fit went through and every sample then failed, its error naming
        # no way out
        from torchrl.data.replay_buffers.samplers import SliceSampler
        from torchrl.envs.transforms.rb_transforms import NextStateReconstructor

        td, group, _ = hand_built()
        td = td.exclude(("next", "observation"))
        td["collector", "traj_ids"] = torch.arange(100) // 10
        td["next", "done"] = (torch.arange(100) % 10 == 9).unsqueeze(1)

        def compact_buffer():
            rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=20, transform=NextStateReconstructor(),
                                        sampler=SliceSampler(slice_len=5, traj_key=("collector", "traj_ids")))
            rb.extend(td)
            return rb

        duq = DUQTransform(n_clusters=3, seed=0)
        with pytest.raises(ValueError, match=r"10 of 100 next states contain NaN.*NextStateReconstructor.*weight_on='current'"):
            duq.fit(compact_buffer())
        assert not duq.is_fitted
        rb = compact_buffer()
        rb.append_transform(DUQTransform(n_clusters=3, seed=0, weight_on="current").fit(rb))
        assert "duq_cluster" in rb.storage._storage.keys()  # s is stored as is: its column is written
        batch = rb.sample()
        idx = batch["index"].reshape(-1)  # (the slice sampler's indices come as a column)
        torch.testing.assert_close(batch["next", "reward"].squeeze(-1), td["next", "reward"][idx].squeeze(-1) * expected_weight(group[idx]))

    def test_transforms_there_at_fit_that_leave_the_states_alone_are_not_warned_about(self):
        # a cast or an identity norm before DUQ at its fit: the fit saw the states as stored, and
        # the check of transforms added later warned about these very ones, calling right weights wrong
        from torchrl.envs import DoubleToFloat

        td, _, next_group = hand_built()
        keys = ["observation", ("next", "observation")]
        for before in (DoubleToFloat(in_keys=keys), ObservationNorm(loc=0.0, scale=1.0, in_keys=keys)):
            rb = full_buffer(td.clone())
            rb.append_transform(before)
            duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
            assert duq.state_dict()["_extra_state"]["fit_states"] == "through"
            rb.append_transform(duq)
            sample_shaped_silently(rb, td, next_group)

    def test_a_fit_saved_by_older_code_or_a_later_version_loads(self):
        # checkpoints of runs in progress hold fits saved before the extra state recorded what the
        # fit clustered; a later version may add keys of its own
        td, _, next_group = hand_built()
        state = DUQTransform(n_clusters=3, seed=0).fit(full_buffer(td)).state_dict()
        older = {**state, "_extra_state": {k: v for k, v in state["_extra_state"].items() if k != "fit_states"}}
        later = {**state, "_extra_state": {**state["_extra_state"], "a_later_key": 1}}
        for saved in (older, later):
            rb = full_buffer(td)
            loaded = DUQTransform(n_clusters=3)
            loaded.load_state_dict(saved)
            rb.append_transform(loaded.label(rb))
            sample_shaped_silently(rb, td, next_group)

    def test_a_fit_through_the_buffers_transforms_is_not_warned_about_and_loads_as_such(self, tmp_path):
        # fitted as sampling gives the states, it writes no column; a loaded copy of it wrote one of
        # the stored states, which never matched, and warned on every new buffer that the weights were wrong
        td, _, next_group = hand_built()
        norm = lambda: ObservationNorm(loc=5.0, scale=2.0, in_keys=["observation", ("next", "observation")])
        rb = full_buffer(td)
        rb.append_transform(norm())
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        loaded = DUQTransform(n_clusters=3, seed=0)
        loaded.load_state_dict(duq.state_dict())
        for transform in (duq, loaded):
            again = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=SamplerWithoutReplacement(), batch_size=100)
            again.append_transform(norm())
            again.append_transform(transform)
            again.extend(td)
            assert ("next", "duq_cluster") not in again.storage._storage.keys(True)
            sample_shaped_silently(again, td, next_group)
        # a fit of a TensorDict says nothing of its states' units: not checked
        normalised = norm()(td.clone())
        rb = full_buffer(td)
        rb.append_transform(norm())
        rb.append_transform(DUQTransform(n_clusters=3, seed=0).fit(normalised))
        sample_shaped_silently(rb, td, next_group)

    def test_a_fit_through_a_transform_then_put_in_front_of_it_warns_once(self, tmp_path):
        # fitted through the buffer's ObservationNorm, then inserted before it: DUQ weighed raw states
        # against centroids of normalised ones, the sampled weights all but one region's, without a word
        td, _, next_group = hand_built()
        norm = lambda: ObservationNorm(loc=5.0, scale=2.0, in_keys=["observation", ("next", "observation")])  # noqa: E731
        rb = full_buffer(td)
        rb.append_transform(norm())
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        torch.save(duq.state_dict(), tmp_path / "fit.pt")
        rb.insert_transform(0, duq)
        with pytest.warns(UserWarning, match=r"The fit clustered the states as ObservationNorm \(writing \('next', 'observation'\)\) "
                          r"gave them .* in this buffer this DUQTransform weighs them after no transform that writes them") as record:
            batch = rb.sample()
        assert len(record) == 1 and record[0].filename == __file__
        idx = batch["index"]
        weights = (batch["next", "reward"] / batch["next", "reward_original"]).squeeze(1)
        assert not torch.allclose(weights, expected_weight(next_group[idx]))  # (the case: wrong weights)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            rb.sample()  # once per fit
        # the loaded fit knows what it went through (torch.load's weights_only default reads it)
        loaded = DUQTransform(n_clusters=3)
        loaded.load_state_dict(torch.load(tmp_path / "fit.pt"))
        assert_records(loaded.state_dict()["_extra_state"]["fit_through"], loc=5.0, scale=2.0)
        behind = full_buffer(td)
        behind.append_transform(norm())
        behind.append_transform(loaded)
        sample_shaped_silently(behind, td, next_group)  # where its fit read the states: right and silent
        before = full_buffer(td)
        before.append_transform(norm())
        before.insert_transform(0, loaded.clone())
        with pytest.warns(UserWarning, match="The fit clustered the states as ObservationNorm"):
            before.sample()

    def test_statistics_changed_in_place_after_the_fit_are_warned_of(self):
        # the digest of an ObservationNorm's loc and scale is cached between samples, and hashed
        # again once a tensor changes in place (as init_stats and load_state_dict change them)
        td, _, next_group = hand_built()
        rb = full_buffer(td)
        norm = ObservationNorm(loc=5.0, scale=2.0, in_keys=["observation", ("next", "observation")])
        rb.append_transform(norm)
        rb.append_transform(DUQTransform(n_clusters=3, seed=0).fit(rb))
        sample_shaped_silently(rb, td, next_group)
        norm.scale.mul_(3.0)
        with pytest.warns(UserWarning, match=r"the ObservationNorm before this DUQTransform in this buffer has other "
                          r"statistics \(loc and scale\)"):
            rb.sample()

    @pytest.mark.parametrize("same", [True, False])
    def test_statistics_are_compared_by_value_up_to_float32_rounding(self, same, tmp_path):
        # the same statistics as float64, or a scalar against its full vector, are the same units
        # (a byte digest called them other statistics); 1% off, or replaced by load_state_dict, are not
        td, _, next_group = hand_built()
        rb = full_buffer(td)
        rb.append_transform(ObservationNorm(loc=5.0, scale=2.0, in_keys=["observation", ("next", "observation")]))
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        torch.save(duq.state_dict(), tmp_path / "fit.pt")
        loaded = DUQTransform(n_clusters=3)
        loaded.load_state_dict(torch.load(tmp_path / "fit.pt", weights_only=True))  # the records load as saved
        assert_records(loaded.state_dict()["_extra_state"]["fit_through"], loc=5.0, scale=2.0)
        for transform in (duq.clone(), loaded):
            again = full_buffer(td)
            scale = torch.full((2,), 2.0, dtype=torch.float64) * (1.0 if same else 1.01)
            norm = ObservationNorm(loc=torch.full((2,), 5.0, dtype=torch.float64), scale=scale,
                                   in_keys=["observation", ("next", "observation")])
            again.append_transform(norm)
            again.append_transform(transform)
            if same:
                with warnings.catch_warnings():
                    warnings.simplefilter("error")
                    again.sample()
                norm.load_state_dict({**norm.state_dict(), "loc": torch.zeros(2, dtype=torch.float64)})
            with pytest.warns(UserWarning, match="has other statistics"):
                again.sample()

    def test_statistics_computed_in_inference_mode_are_checked(self):
        # inference tensors keep no version counter: reading it raised, and every sample failed
        td, _, next_group = hand_built()
        rb = full_buffer(td)
        with torch.inference_mode():
            norm = ObservationNorm(loc=torch.full((2,), 5.0), scale=torch.full((2,), 2.0),
                                   in_keys=["observation", ("next", "observation")])
        rb.append_transform(norm)
        rb.append_transform(DUQTransform(n_clusters=3, seed=0).fit(rb))
        sample_shaped_silently(rb, td, next_group)

    @pytest.mark.parametrize("fitted", ["through the cast", "before the cast came"])
    def test_a_cast_is_no_change_of_units(self, fitted):
        # DoubleToFloat leaves the states as stored: a DUQ fitted through it may go in front of it,
        # and one added before a DUQ fitted on the stored states is not warned about (it was, calling
        # right weights wrong)
        from torchrl.envs import DoubleToFloat

        td, _, next_group = hand_built()
        td = td.double()
        rb = full_buffer(td)
        cast = lambda: DoubleToFloat(in_keys=["observation", ("next", "observation"), ("next", "reward")])  # noqa: E731
        if fitted == "through the cast":
            rb.append_transform(cast())
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        assert duq.state_dict()["_extra_state"]["fit_states"] == ("through" if fitted == "through the cast" else "stored")
        if fitted == "through the cast":
            rb.insert_transform(0, duq)
        else:
            rb.append_transform(cast())
            rb.append_transform(duq)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            batch = rb.sample()
        idx = batch["index"]
        torch.testing.assert_close(batch["next", "reward"].squeeze(1),
                                   (td["next", "reward"][idx].squeeze(1) * expected_weight(next_group[idx]).double()).float())

    def test_a_transform_of_the_states_alone_or_the_next_states_alone_is_refused_at_fit(self):
        # the fit clusters s as the transforms give it, sampling weighs s': an ObservationNorm of
        # "observation" alone (copied from an env, where it covers s') gave weights of raw s' among
        # normalised centroids, without a word
        td, _, _ = hand_built()
        for keys, which, other in ((["observation"], "'observation'", "('next', 'observation')"),
                                   ([("next", "observation")], "('next', 'observation')", "'observation'")):
            rb = full_buffer(td)
            rb.append_transform(ObservationNorm(loc=5.0, scale=0.1, in_keys=keys))
            duq = DUQTransform(n_clusters=3, seed=0)
            with pytest.raises(ValueError, match=rf"change {re.escape(which)} but not {re.escape(other)}: the fit clusters the "
                               r"states 'observation' and each sample weighs its next states \('next', 'observation'\).*"
                               r"Give the transform both keys"):
                duq.fit(rb)
            assert not duq.is_fitted and ("next", "duq_cluster") not in rb.storage._storage.keys(True)
        # weighing the current state, the fit's and the weights' states are the same: fitted as the transform gives them
        rb = full_buffer(td)
        rb.append_transform(ObservationNorm(loc=5.0, scale=0.1, in_keys=["observation"]))
        duq = DUQTransform(n_clusters=3, seed=0, weight_on="current").fit(rb)
        assert duq.state_dict()["_extra_state"]["fit_states"] == "transformed"

    def test_a_fit_refitted_on_another_buffer_stays_in_the_first(self):
        td, _, _ = hand_built()
        first, second = full_buffer(td), full_buffer(td.clone())
        duq = DUQTransform(n_clusters=3, seed=0).fit(first)
        first.append_transform(duq)
        duq.fit(second)  # refitted, still held by the first
        with pytest.raises(AttributeError, match=r"held by the transforms of a replay buffer \(one it was appended to"):
            second.append_transform(duq)
        with pytest.raises(AttributeError, match=r"held by the transforms of a replay buffer \(one it was appended to"):
            TransformedEnv(ContinuousActionVecMockEnv(), duq)

    def test_a_stored_fit_saved_before_fit_through_was_recorded_is_checked_as_one(self):
        # state_dicts of the code before this change hold fit_states and no fit_through
        td, _, _ = hand_built()
        state = DUQTransform(n_clusters=3, seed=0).fit(full_buffer(td)).state_dict()
        state["_extra_state"] = {k: v for k, v in state["_extra_state"].items() if k != "fit_through"}
        loaded = DUQTransform(n_clusters=3)
        loaded.load_state_dict(state)
        rb = full_buffer(td)
        rb.append_transform(ObservationNorm(loc=5.0, scale=2.0, in_keys=["observation", ("next", "observation")]))
        rb.append_transform(loaded)
        with pytest.warns(UserWarning, match="ObservationNorm comes before this DUQTransform.*clustered the states as stored"):
            rb.sample()

    def test_keyword_call_as_torchrl_transforms(self):
        # TorchRL's Transform.forward dispatches keyword tensors named after its keys
        td, _, next_group = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        shaped, original = duq(next_observation=td["next", "observation"], next_reward=td["next", "reward"])
        torch.testing.assert_close(shaped.squeeze(1), td["next", "reward"].squeeze(1) * expected_weight(next_group))
        torch.testing.assert_close(original, td["next", "reward"])

    def test_a_batch_cast_as_a_whole_is_searched(self):
        # td.double() casts the int64 cluster column too: it is no column then (was an internal error)
        td, _, next_group = hand_built()
        rb = full_buffer(td)
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        sampled = rb.sample()
        idx, batch = sampled["index"], sampled.double()
        assert batch["next", "duq_cluster"].dtype == torch.float64
        out = duq(batch)
        assert out["next", "reward"].dtype == torch.float64
        torch.testing.assert_close(out["next", "reward"].squeeze(1),
                                   batch["next", "reward"].squeeze(1) * expected_weight(next_group[idx]).double())

    def test_inverse(self):
        # The inverse pass labels data on extend; it never changes stored values.
        td, _, _ = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        out = duq.inv(td.clone())
        torch.testing.assert_close(out["next", "reward"], td["next", "reward"])
        assert torch.equal(out["next", "duq_cluster"] % 3, duq.predict(td))


def fitted_on_mock(env):
    # The mock envs' 7-dim observations drift by about a unit over a rollout from
    # a random start: many regions on a unit Gaussian cloud make a rollout cross
    # several of them, with different weights.
    states = torch.randn(4000, env.observation_spec["observation"].shape[-1], generator=torch.Generator().manual_seed(0))
    return DUQTransform(n_clusters=64, sigmoid_range=(-2.0, 2.0), seed=0).fit(states)


def with_reward(duq):
    # the mock envs pay 0: shift the reward to 1 + r so that DUQ's scaling shows
    return Compose(RewardScaling(loc=1.0, scale=1.0), duq)


class TestEnvs:
    def _check_rollout(self, env, duq):
        seen = set()
        weighed = ("next", "observation") if duq.weight_on == "next" else "observation"
        for _ in range(8):  # each reset starts somewhere else
            td = env.rollout(16, break_when_any_done=False)
            # expected weights from an independent nearest-centroid search (float64 cdist)
            z = (td[weighed].double() - duq.loc_.double()) / duq.scale_.double()
            nearest = torch.cdist(z.reshape(-1, z.shape[-1]), duq.cluster_centers_.double()).argmin(1)
            w = duq.weights_[nearest].reshape(td.shape).unsqueeze(-1)
            assert (td["next", "reward_original"] != 0).all()
            torch.testing.assert_close(td["next", "reward"], td["next", "reward_original"] * w)
            seen.update(w.flatten().tolist())
        assert len(seen) > 1  # several regions visited: the check can fail

    def test_single_env(self):
        duq = fitted_on_mock(ContinuousActionVecMockEnv())
        env = TransformedEnv(ContinuousActionVecMockEnv(), with_reward(duq))
        check_env_specs(env)
        assert "reward_original" in env.observation_spec.keys()
        self._check_rollout(env, duq)

    def test_weight_on_the_current_state(self):
        # each step's reward weighed by the state it was taken in (the paper's Algorithm 2)
        states = torch.randn(4000, 7, generator=torch.Generator().manual_seed(0))
        duq = DUQTransform(n_clusters=64, sigmoid_range=(-2.0, 2.0), weight_on="current", seed=0).fit(states)
        env = TransformedEnv(ContinuousActionVecMockEnv(), with_reward(duq))
        check_env_specs(env)
        self._check_rollout(env, duq)

    def test_weight_on_the_current_state_is_that_of_the_state_duq_saw(self):
        # The step's input holds s after the transforms that follow DUQ (an ObservationNorm appended
        # after it), in other units than the fit's: DUQ records W(s) where it reads s' instead, at
        # reset and in each step's output, so s is weighed as the fit saw it, however the env nests
        torch.manual_seed(0)  # the mock envs' starts and actions: not what earlier tests drew
        states = torch.randn(4000, 7, generator=torch.Generator().manual_seed(0))
        duq = DUQTransform(n_clusters=64, sigmoid_range=(-2.0, 2.0), weight_on="current", seed=0).fit(states)
        norm = lambda: ObservationNorm(loc=torch.full((7,), 3.0), scale=torch.full((7,), 0.5), in_keys=["observation"])  # noqa: E731
        raw = lambda obs: (obs - 3.0) / 0.5  # noqa: E731  (ObservationNorm wrote x * scale + loc)

        def check(env, batch=()):
            td = env.rollout(4)
            check_env_specs(env)
            w = duq.weight(raw(td["observation"]))
            assert w.unique().numel() > 1  # the rollout's states fall in regions of different weights
            torch.testing.assert_close(td["duq_state_weight"], w)
            torch.testing.assert_close(td["next", "duq_state_weight"], duq.weight(raw(td["next", "observation"])))
            torch.testing.assert_close(td["next", "reward"], td["next", "reward_original"] * w.unsqueeze(-1))
            # not the weight of the state the input holds (normalised)
            assert not torch.allclose(w, duq.weight(td["observation"]))

        check(TransformedEnv(ContinuousActionVecMockEnv(), Compose(with_reward(duq.clone()), norm())))
        inner = lambda: TransformedEnv(ContinuousActionVecMockEnv(), with_reward(duq.clone()), auto_unwrap=False)  # noqa: E731
        check(TransformedEnv(inner(), norm(), auto_unwrap=False))
        serial = SerialEnv(2, inner)
        try:
            check(TransformedEnv(serial, norm()))
        finally:
            serial.close()
        # a step from an input without the recorded W(s) (not a reset's or a step's output) is refused
        env = TransformedEnv(ContinuousActionVecMockEnv(), with_reward(duq.clone()))
        td = env.reset().exclude("duq_state_weight")
        with pytest.raises(RuntimeError, match="records under 'duq_state_weight' at reset.*holds none"):
            env.rand_step(td)
        # two recording it would read each other's
        second = DUQTransform(n_clusters=64, sigmoid_range=(-2.0, 2.0), weight_on="current", original_reward_key=("next", "r2"))
        twice = Compose(with_reward(duq.clone()), second)
        twice[1].load_state_dict(duq.state_dict())
        with pytest.raises(RuntimeError, match="already records 'duq_state_weight'"):
            TransformedEnv(ContinuousActionVecMockEnv(), twice).rollout(2)

    def test_state_action_weight_on_current_refuses_a_later_state_transform(self):
        # state-action features read s from the step's input (a, the policy's, is there only):
        # a later transform that writes the state is refused, naming it
        states = torch.randn(4000, 7, generator=torch.Generator().manual_seed(0))
        td = TensorDict({"observation": states, "action": torch.rand(4000, 7) * 2 - 1}, batch_size=[4000])
        duq = DUQTransform(n_clusters=16, features="state_action", seed=0).fit(td)
        norm = ObservationNorm(loc=torch.full((7,), 3.0), scale=torch.full((7,), 0.5), in_keys=["observation"])
        env = TransformedEnv(ContinuousActionVecMockEnv(), Compose(with_reward(duq), norm))
        with pytest.raises(RuntimeError, match="after ObservationNorm, which follows this DUQTransform and writes \\['observation'\\].*Put the DUQTransform after ObservationNorm with a fit of the states as ObservationNorm gives them.*features='state'"):
            env.rollout(2)

    def test_state_action_features_weigh_the_action_where_duq_sits(self):
        # The step's input reaches DUQ's _step after every inverse pass: an action rescaling in
        # front of DUQ (whose inverse runs after DUQ's) rescaled the action DUQ weighed, so that a
        # policy's a was weighed as 2a, unlike the same rollout in a buffer with DUQ
        from torchrl.data import Bounded
        from torchrl.envs import Transform

        class HalveSpec(Transform):  # the policy acts in half the env's box; the env gets 2a
            def __init__(self):
                super().__init__(in_keys_inv=["action"], out_keys_inv=["action"])

            def _inv_apply_transform(self, action):
                return action * 2.0

            def transform_input_spec(self, input_spec):
                spec = input_spec["full_action_spec", "action"]
                input_spec["full_action_spec", "action"] = Bounded(spec.space.low / 2, spec.space.high / 2, shape=spec.shape)
                return input_spec

        g = torch.Generator().manual_seed(0)
        td = TensorDict({"observation": torch.randn(4000, 7, generator=g),
                         "action": torch.rand(4000, 7, generator=g) - 0.5}, batch_size=[4000])
        duq = DUQTransform(n_clusters=16, sigmoid_range=(-3.0, 3.0), features="state_action", seed=0).fit(td)
        weighed = {}
        for order, transforms in (("policy side", (HalveSpec(), with_reward(duq.clone()))),
                                  ("env side", (with_reward(duq.clone()), HalveSpec()))):
            env = TransformedEnv(ContinuousActionVecMockEnv(), Compose(*transforms))
            torch.manual_seed(0)
            rollout = env.rollout(30, break_when_any_done=False)
            weighed[order] = (rollout["next", "reward"] / rollout["next", "reward_original"]).squeeze(-1)
            features = torch.cat([rollout["observation"], rollout["action"] * (2.0 if order == "env side" else 1.0)], -1)
            torch.testing.assert_close(weighed[order], duq.weight(features))  # the action as DUQ's place sees it
        assert not torch.equal(duq.weight(torch.cat([rollout["observation"], rollout["action"]], -1)),
                               duq.weight(torch.cat([rollout["observation"], 2 * rollout["action"]], -1)))

    def test_a_fit_of_stored_states_behind_an_envs_state_transform_warns_once(self):
        # fitted on a buffer's raw states, then put in an env after an ObservationNorm: the buffer's
        # check warned of that order, the env's said nothing
        states = torch.randn(4001, 7, generator=torch.Generator().manual_seed(0))
        data = TensorDict({"observation": states[:-1], "next": {"observation": states[1:], "reward": torch.ones(4000, 1)}}, [4000])
        duq = DUQTransform(n_clusters=64, sigmoid_range=(-2.0, 2.0), seed=0).fit(full_buffer(data))
        norm = lambda: ObservationNorm(loc=torch.full((7,), 3.0), scale=torch.full((7,), 0.5), in_keys=["observation"])  # noqa: E731
        first = TransformedEnv(ContinuousActionVecMockEnv(), Compose(RewardScaling(loc=1.0, scale=1.0), duq.clone(), norm()))
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            first.rollout(4)
        behind = TransformedEnv(ContinuousActionVecMockEnv(), Compose(RewardScaling(loc=1.0, scale=1.0), norm(), duq))
        with pytest.warns(UserWarning, match="ObservationNorm comes before this DUQTransform in the env's transforms and writes "
                          "'observation', and the fit clustered a buffer's states as they were stored: unless they were "
                          "stored in the units ObservationNorm gives") as record:
            behind.rollout(4)
        assert len(record) == 1
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            behind.rollout(4)  # once per fit

    def test_a_buffers_duq_is_not_taken_over_by_an_env_or_another_buffer(self):
        # TransformedEnv(env, duq) took the buffer's DUQ over without a word (TorchRL refuses only a
        # transform whose env parent is set); the buffer then stored the env's shaped rollouts, and
        # every later sample failed
        rollout = TransformedEnv(ContinuousActionVecMockEnv(), RewardScaling(loc=1.0, scale=1.0)).rollout(300, break_when_any_done=False)
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(600), batch_size=32)
        rb.extend(rollout)
        duq = DUQTransform(n_clusters=8, seed=0).fit(rb)
        rb.append_transform(duq)
        other_env = TransformedEnv(ContinuousActionVecMockEnv(), Compose(RewardScaling(loc=1.0, scale=1.0)))
        other_rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
        for take_over in (lambda: TransformedEnv(ContinuousActionVecMockEnv(), duq),
                          lambda: TransformedEnv(ContinuousActionVecMockEnv(), Compose(RewardScaling(loc=1.0, scale=1.0), duq)),
                          lambda: other_env.append_transform(duq), lambda: other_env.insert_transform(0, duq),
                          lambda: other_rb.append_transform(duq), lambda: other_rb.insert_transform(0, duq)):
            with pytest.raises(AttributeError, match=r"held by the transforms of a replay buffer \(one it was appended to.*duq.clone\(\).*Nothing was added"):
                take_over()
            assert duq.__dict__["_container"]() is rb.transform  # still the buffer's
            # and the refused env or buffer is as it was (TorchRL lists a transform before setting its container)
            assert [type(t) for t in other_env.transform] == [RewardScaling] and len(other_rb.transform) == 0
        env = TransformedEnv(ContinuousActionVecMockEnv(), Compose(RewardScaling(loc=1.0, scale=1.0), duq.clone()))
        with pytest.raises(ValueError, match="nothing was written"):
            rb.extend(env.rollout(10))
        assert len(rb) == 300
        batch = rb.sample()
        torch.testing.assert_close(batch["next", "reward"], batch["next", "reward_original"] * duq.weight(batch).unsqueeze(-1))
        # and one an env holds is refused by a buffer (TorchRL's rule)
        with pytest.raises(AttributeError, match=r"parent of transform .* already set.*clone\(\)"):
            TensorDictReplayBuffer(storage=LazyTensorStorage(10)).append_transform(env.transform[1])
        # a Compose of the user's hands it on to the buffer (TorchRL flattens it), and it pickles
        import pickle

        flat = TensorDictReplayBuffer(storage=LazyTensorStorage(600), batch_size=32)
        flat.extend(rollout)
        handed = DUQTransform(n_clusters=8, seed=0).fit(flat)
        kept = Compose(RewardScaling(loc=0.0, scale=2.0, in_keys=[("next", "reward")]), handed)
        flat.append_transform(kept)
        assert flat.transform[1] is handed
        batch = flat.sample()
        torch.testing.assert_close(batch["next", "reward_original"], 2 * rollout["next", "reward"][batch["index"]])
        torch.testing.assert_close(batch["next", "reward"], batch["next", "reward_original"] * handed.weight(batch).unsqueeze(-1))
        assert torch.equal(pickle.loads(pickle.dumps(handed)).weights_, handed.weights_)
        # taken out of the buffer's transforms, it may go elsewhere
        rb.transform.pop(0)
        moved = TransformedEnv(ContinuousActionVecMockEnv(), Compose(RewardScaling(loc=1.0, scale=1.0), duq))
        assert moved.transform[1] is duq and duq.parent is not None

    def test_a_buffers_duq_fitted_elsewhere_or_copied_with_it_stays_there(self):
        # only fit(rb) made the buffer's DUQ its own: fitted on the buffer's storage or on the data,
        # or in a copy of the buffer (deepcopy, torch.save), the env took it over, and the buffer
        # then stored the env's shaped rollouts and failed every later sample
        import io

        td, _, _ = hand_built()

        def storage_fit(rb):
            return DUQTransform(n_clusters=3, seed=0).fit(rb.storage)

        def data_fit_then_sampled(rb):
            return DUQTransform(n_clusters=3, seed=0).fit(td)

        def copied(rb, how):
            rb.append_transform(DUQTransform(n_clusters=3, seed=0).fit(rb))
            return how(rb).transform[0]

        def saved(rb):
            buffer = io.BytesIO()
            torch.save(rb, buffer)
            buffer.seek(0)
            return torch.load(buffer, weights_only=False)

        for name, make in (("storage", storage_fit), ("data", data_fit_then_sampled),
                           ("deepcopy", lambda rb: copied(rb, copy.deepcopy)), ("saved", lambda rb: copied(rb, saved))):
            rb = full_buffer(td)
            duq = make(rb)
            if name in ("storage", "data"):
                rb.append_transform(duq)
            else:
                rb = duq.__dict__["_container"]()  # the copy's own transforms (a Compose)
            if name == "data":
                rb.sample()  # through the buffer: known as its own from then on
            with pytest.raises(AttributeError, match=r"held by the transforms of a replay buffer \(one it was appended to, "
                               r"fitted on, sampled or extended through, or a copy of one\).*duq.clone\(\)"):
                TransformedEnv(ContinuousActionVecMockEnv(), duq)
            assert duq.__dict__["_container"]() is (rb.transform if name in ("storage", "data") else rb), name
        # fitted on the data and appended, never sampled (append_transform, insert_transform or the
        # constructor's transform=, alone or in a Compose of the user's that the buffer keeps whole):
        # the buffer is known from the append; a clone is the fix
        def scaled(duq):
            return Compose(RewardScaling(loc=0.0, scale=2.0, in_keys=[("next", "reward")]), duq)

        for hold in (lambda rb, duq: rb.append_transform(duq), lambda rb, duq: rb.insert_transform(0, duq),
                     lambda rb, duq: TensorDictReplayBuffer(storage=LazyTensorStorage(10), transform=duq),
                     lambda rb, duq: TensorDictReplayBuffer(storage=LazyTensorStorage(10), transform=scaled(duq))):
            rb = full_buffer(td)
            duq = DUQTransform(n_clusters=3, seed=0).fit(td)
            kept = hold(rb, duq)  # (the constructor's buffer is kept alive, as a user's would be)
            with pytest.raises(AttributeError, match="held by the transforms of a replay buffer"):
                TransformedEnv(ContinuousActionVecMockEnv(), duq)
            clone = duq.clone()
            env = TransformedEnv(ContinuousActionVecMockEnv(), clone)
            assert env.transform is clone and "_held_by_buffer" not in clone.__dict__ and kept is not None
        # the buffer extended through first is known too: taken out of it, the DUQ may go
        rb = full_buffer(td[:50])
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        rb.append_transform(duq)
        rb.extend(td[50:])
        with pytest.raises(AttributeError, match="held by the transforms of a replay buffer"):
            TransformedEnv(ContinuousActionVecMockEnv(), duq)
        rb.transform.pop(0)
        assert TransformedEnv(ContinuousActionVecMockEnv(), duq).transform is duq
        # a Compose of the user's called on data is no buffer's: handed on to a buffer afterwards
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        pipeline = Compose(RewardScaling(loc=0.0, scale=2.0, in_keys=[("next", "reward")]), duq)
        pipeline(td)
        rb = full_buffer(td)
        rb.append_transform(pipeline)  # (TorchRL flattens it into the buffer's)
        assert rb.transform[1] is duq
        rb.sample()
        with pytest.raises(AttributeError, match="held by the transforms of a replay buffer"):
            TransformedEnv(ContinuousActionVecMockEnv(), duq)

    def test_an_env_checks_the_units_a_buffers_fit_went_through(self):
        # a fit through the buffer's ObservationNorm (of s and s', the buffer's names) in an env:
        # silent behind the same norm of "observation" (the env's name), warned of without it; a
        # rename the buffer needed is no change of units; a clone is warned of afresh
        from torchrl.envs import RenameTransform

        states = torch.randn(4001, 7, generator=torch.Generator().manual_seed(0))
        data = TensorDict({"obs": states[:-1], "next": {"obs": states[1:], "reward": torch.ones(4000, 1)}}, [4000])
        loc, scale = torch.full((7,), 3.0), torch.full((7,), 0.5)
        rb = full_buffer(data)
        rb.append_transform(RenameTransform(["obs", ("next", "obs")], ["observation", ("next", "observation")]))
        rb.append_transform(ObservationNorm(loc=loc, scale=scale, in_keys=["observation", ("next", "observation")]))
        duq = DUQTransform(n_clusters=64, sigmoid_range=(-2.0, 2.0), seed=0).fit(rb)
        assert_records(duq.state_dict()["_extra_state"]["fit_through"], loc=loc, scale=scale)
        env = lambda *ts: TransformedEnv(ContinuousActionVecMockEnv(), Compose(RewardScaling(loc=1.0, scale=1.0), *ts))  # noqa: E731
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            env(ObservationNorm(loc=loc, scale=scale, in_keys=["observation"]), duq.clone()).rollout(4)
        with pytest.warns(UserWarning, match=r"The fit clustered the states as ObservationNorm \(writing 'observation'\) gave "
                          r"them .* in this env this DUQTransform weighs them after no transform that writes them"):
            env(duq.clone()).rollout(4)
        # behind an ObservationNorm of other statistics (one whose init_stats ran on the env's own
        # rollouts, say): the same transform and keys, other units; it was silent
        with pytest.warns(UserWarning, match=r"The fit clustered the states as ObservationNorm gave them, but the "
                          r"ObservationNorm before this DUQTransform in this env has other statistics \(loc and scale\)"):
            env(ObservationNorm(loc=loc, scale=2 * scale, in_keys=["observation"]), duq.clone()).rollout(4)
        with warnings.catch_warnings():  # a fit saved before the statistics were recorded: by type and keys
            warnings.simplefilter("error")
            older = duq.clone()
            older.__dict__["_fit_through"] = [w[:2] for w in older.__dict__["_fit_through"]]
            env(ObservationNorm(loc=loc, scale=2 * scale, in_keys=["observation"]), older).rollout(4)
        # a fit of the stored states, warned of in the buffer, is warned of again in the env by its clone
        stored = full_buffer(data.rename_key_(("next", "obs"), ("next", "observation")).rename_key_("obs", "observation"))
        plain = DUQTransform(n_clusters=64, sigmoid_range=(-2.0, 2.0), seed=0).fit(stored)
        stored.append_transform(ObservationNorm(loc=loc, scale=scale, in_keys=["observation", ("next", "observation")]))
        stored.append_transform(plain)
        with pytest.warns(UserWarning, match="clustered the states as stored"):
            stored.sample()
        with pytest.warns(UserWarning, match="clustered a buffer's states as they were stored"):
            env(ObservationNorm(loc=loc, scale=scale, in_keys=["observation"]), plain.clone()).rollout(4)

    def test_a_bounded_reward_spec_takes_the_shaped_range(self):
        # r * W with W in (0, 1) lies between min(low, 0) and max(high, 0): a spec bounded away from 0
        # widens to it (check_env_specs failed: 0.5 * W < 0.5); one holding 0 stays as it is
        from torchrl.envs import RewardClipping

        duq = fitted_on_mock(ContinuousActionVecMockEnv())
        for (low, high), expected in [((0.5, 1.0), (0.0, 1.0)), ((-2.0, -1.0), (-2.0, 0.0)), ((-1.0, 2.0), (-1.0, 2.0))]:
            env = TransformedEnv(ContinuousActionVecMockEnv(), Compose(RewardClipping(low, high), duq.clone()))
            space = env.reward_spec.space
            assert (space.low.item(), space.high.item()) == expected
            check_env_specs(env)
            # the kept original, which a reset sets to 0 (as RewardSum's episode_reward), holds 0
            # too (its spec was the clipped range, which the reset's value lay outside)
            kept = env.observation_spec["reward_original"]
            assert (kept.space.low.item(), kept.space.high.item()) == expected
            assert kept.is_in(env.reset()["reward_original"])
            # and TorchRL's spec API called directly says the same as the env
            clipped = env.transform[0].transform_reward_spec(env.base_env.full_reward_spec.clone())
            direct = env.transform[1].transform_reward_spec(clipped)["reward"].space
            assert (direct.low.item(), direct.high.item()) == expected

    def test_serial_env(self):
        duq = fitted_on_mock(ContinuousActionVecMockEnv())
        env = TransformedEnv(SerialEnv(2, ContinuousActionVecMockEnv), with_reward(duq))
        check_env_specs(env)
        self._check_rollout(env, duq)

    def test_parallel_env(self):
        duq = fitted_on_mock(ContinuousActionVecMockEnv())
        env = TransformedEnv(ParallelEnv(2, ContinuousActionVecMockEnv, mp_start_method="fork"), with_reward(duq))
        try:
            check_env_specs(env)
            self._check_rollout(env, duq)
        finally:
            env.close()

    @pytest.mark.parametrize("batched", ["serial", "parallel"])
    def test_transform_inside_the_workers(self, batched):
        # workers may reuse a step's output buffers, which hold reward_original from the
        # step before: the transform must shape each step's own reward, not that one
        duq = fitted_on_mock(ContinuousActionVecMockEnv())

        def make():
            return TransformedEnv(ContinuousActionVecMockEnv(), with_reward(duq.clone()))

        env = SerialEnv(2, make) if batched == "serial" else ParallelEnv(2, make, mp_start_method="fork")
        try:
            self._check_rollout(env, duq)
        finally:
            env.close()

    def test_trans_env(self):
        duq = fitted_on_mock(ContinuousActionVecMockEnv())
        # (unwrapped into one env, TorchRL's default, asked for: its warning is once per process)
        env = TransformedEnv(TransformedEnv(ContinuousActionVecMockEnv(), RewardScaling(1.0, 1.0)), duq, auto_unwrap=True)
        check_env_specs(env)
        self._check_rollout(env, duq)

    def test_call_on_a_step_output(self):
        # TorchRL's Compose._call hands a transform the step's output alone: s' and r
        td, _, next_group = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        out = Compose(duq)._call(td["next"].clone())
        torch.testing.assert_close(out["reward"].squeeze(1), td["next", "reward"].squeeze(1) * expected_weight(next_group))
        torch.testing.assert_close(out["reward_original"], td["next", "reward"])
        current = DUQTransform(n_clusters=3, weight_on="current", seed=0).fit(td)
        with pytest.raises(RuntimeError, match="does not hold"):
            current._call(td["next"].clone())

    def test_a_step_input_holding_an_old_original_does_not_leak(self):
        # TransformedEnv._step copies the input's "next" entries the base env does not
        # produce into the step's output: an old reward_original is there before DUQ runs
        duq = fitted_on_mock(ContinuousActionVecMockEnv())
        env = TransformedEnv(ContinuousActionVecMockEnv(), with_reward(duq))
        td = env.rand_step(env.reset())
        td["next", "reward_original"] = torch.full_like(td["next", "reward_original"], 123.0)
        td = env.rand_step(td)  # no step_mdp: the old "next" is still in the input
        assert (td["next", "reward_original"] == 1.0).all()
        w = duq.weight(td["next", "observation"]).unsqueeze(-1)
        torch.testing.assert_close(td["next", "reward"], w)

    def test_duq_appended_twice_to_an_env_is_refused(self):
        duq = fitted_on_mock(ContinuousActionVecMockEnv())
        env = TransformedEnv(ContinuousActionVecMockEnv(), with_reward(duq))
        env.rollout(2)
        env.append_transform(duq.clone())
        with pytest.raises(RuntimeError, match="applies DUQ twice.*Append the transform once"):
            env.rollout(2)
        # inside nested Composes too; another original_reward_key is a deliberate second DUQ
        # (not first in a nested Compose: TorchRL 0.15's parent fails there, for its own RewardSum too)
        inner = Compose(RewardScaling(loc=0.0, scale=1.0), duq.clone())
        nested = TransformedEnv(ContinuousActionVecMockEnv(), Compose(with_reward(duq.clone()), inner))
        with pytest.raises(RuntimeError, match="applies DUQ twice"):
            nested.rollout(2)
        second = DUQTransform(n_clusters=64, sigmoid_range=(-2.0, 2.0), original_reward_key=("next", "reward_duq1"))
        second.load_state_dict(duq.state_dict())
        td = TransformedEnv(ContinuousActionVecMockEnv(), Compose(with_reward(duq.clone()), second)).rollout(2)
        w = duq.weight(td["next", "observation"]).unsqueeze(-1)
        torch.testing.assert_close(td["next", "reward"], w * w)
        # a second keeping no original reward is refused after any DUQ
        keeps_none = DUQTransform(n_clusters=64, sigmoid_range=(-2.0, 2.0), original_reward_key=None)
        keeps_none.load_state_dict(duq.state_dict())
        mixed = TransformedEnv(ContinuousActionVecMockEnv(), Compose(with_reward(duq.clone()), keeps_none))
        with pytest.raises(RuntimeError, match="the second keeping no original reward"):
            mixed.rollout(2)

    @pytest.mark.parametrize("inner", ["transformed_env", "serial_env"])
    def test_duq_already_applied_by_the_wrapped_env_is_refused(self, inner):
        # the Compose walk cannot see a DUQ in an inner TransformedEnv (auto_unwrap=False) or in a
        # batched env's workers: the reward came out weighed twice and "reward_original" once-shaped
        duq = fitted_on_mock(ContinuousActionVecMockEnv())

        def make():
            return TransformedEnv(ContinuousActionVecMockEnv(), with_reward(duq.clone()), auto_unwrap=False)

        base = make() if inner == "transformed_env" else SerialEnv(2, make)
        try:
            with pytest.raises(RuntimeError, match="applies DUQ twice: before this transform, the original reward"):
                TransformedEnv(base, duq.clone(), auto_unwrap=False).rollout(2)
        finally:
            base.close()

    def test_spec_api_called_directly_names_the_original_reward(self):
        # TorchRL's idiom env.transform.transform_observation_spec(env.base_env.observation_spec)
        duq = fitted_on_mock(ContinuousActionVecMockEnv())
        env = TransformedEnv(ContinuousActionVecMockEnv(), duq)
        spec = env.transform.transform_observation_spec(env.base_env.observation_spec.clone())
        assert spec["reward_original"] == env.base_env.full_reward_spec["reward"]
        assert "reward_original" in env.observation_spec.keys()
        check_env_specs(env)

    def test_state_weight_is_float32_whatever_the_fits_dtype(self):
        # W(s) is recorded as its spec says (float32), also from a fit made float64 by .double()
        states = torch.randn(500, 7, generator=torch.Generator().manual_seed(0))
        duq = DUQTransform(n_clusters=8, weight_on="current", seed=0).fit(states)
        single = duq.clone()
        env = TransformedEnv(ContinuousActionVecMockEnv(), duq.double())
        check_env_specs(env)
        td = env.reset()
        assert td["duq_state_weight"].dtype == torch.float32
        torch.testing.assert_close(td["duq_state_weight"], single.weights_[single.predict(td)], rtol=0, atol=0)
        spec = env.observation_spec["duq_state_weight"]  # a weight, in [0, 1] (it was unbounded)
        assert (spec.space.low.item(), spec.space.high.item()) == (0.0, 1.0) and spec.is_in(td["duq_state_weight"])

    def test_an_env_without_the_reward_key_is_named(self):
        duq = DUQTransform(n_clusters=4, reward_key=("next", "rew"), seed=0).fit(torch.randn(100, 7))
        env = TransformedEnv(ContinuousActionVecMockEnv(), duq)
        message = r"shapes the env's reward 'rew', which the env does not have; its rewards: \['reward'\]"
        with pytest.raises(KeyError, match=message):
            env.reward_spec
        with pytest.raises(KeyError, match=message):
            env.rollout(2)

    def test_unfitted_env_step(self):
        env = TransformedEnv(ContinuousActionVecMockEnv(), DUQTransform(n_clusters=4))
        with pytest.raises(NotFittedError):
            env.rollout(2)


class TestErrors:
    def test_original_reward_key_may_not_be_the_reward(self):
        with pytest.raises(ValueError, match="original_reward_key=\\('next', 'reward'\\) is the reward's own key"):
            DUQTransform(3, original_reward_key=("next", "reward"))

    @pytest.mark.parametrize("name", ["done", "reward", "observation", "episode", "reward_original"])
    def test_cache_key_may_not_name_a_dataset_entry(self, name):
        # cache_key="done" replaced the stored done flags with int64 codes
        with pytest.raises(ValueError, match=f"cache_key='{name}' names one of the dataset's own entries"):
            DUQTransform(3, cache_key=name)

    def test_a_stored_entry_under_the_cache_key_is_not_overwritten(self):
        td, _, _ = hand_built()
        td["next", "duq_cluster"] = torch.ones(100, 1)  # the user's own column, by chance under that name
        rb = full_buffer(td)
        before = rb.storage._storage.clone()
        duq = DUQTransform(n_clusters=3, seed=0)
        with pytest.raises(ValueError, match="already holds \\('next', 'duq_cluster'\\) \\(torch.float32.*another cache_key"):
            duq.fit(rb)
        assert not duq.is_fitted and (rb.storage._storage == before).all()
        fitted = DUQTransform(n_clusters=3, seed=0).fit(full_buffer(hand_built()[0]))
        rb.append_transform(fitted.clone())
        with pytest.raises(ValueError, match="data being extended hold \\('next', 'duq_cluster'\\) \\(torch.float32"):
            rb.extend(td[:5])  # the inverse pass would write the column into these rows
        assert (rb.storage._storage == before).all()

    def test_an_integer_column_of_the_users_under_the_cache_key_is_not_overwritten(self):
        # an int64 entry of the storage's shape was taken for an earlier cluster column and replaced;
        # DUQ's own codes carry a mark, so only its own column is replaced (a refit of another K too)
        td, _, _ = hand_built()
        td["next", "my_id"] = torch.arange(100)
        rb = full_buffer(td)
        with pytest.raises(ValueError, match="already holds \\('next', 'my_id'\\) \\(torch.int64, shape \\(100,\\)\\), which is not a DUQ cluster column"):
            DUQTransform(n_clusters=3, seed=0, cache_key="my_id").fit(rb)
        assert torch.equal(rb.storage._storage["next", "my_id"], torch.arange(100))
        DUQTransform(n_clusters=3, seed=0).fit(rb)
        first = rb.storage._storage["next", "duq_cluster"].clone()
        refit = DUQTransform(n_clusters=4, seed=1).fit(rb)  # its own earlier column: replaced
        assert not torch.equal(rb.storage._storage["next", "duq_cluster"], first)
        torch.testing.assert_close(rb.storage._storage["next", "duq_cluster"] % 4, refit.predict(td))

    def test_fit_on_a_buffer_whose_transforms_change_the_states_fits_what_sampling_gives(self):
        from torchrl.envs import ObservationNorm

        # fit read the stored states, sampling weighed the normalised ones: 81% of the rows of a
        # review's example got another region's weight
        td, _, next_group = hand_built()
        rb = full_buffer(td)
        rb.append_transform(ObservationNorm(loc=5.0, scale=2.0, in_keys=["observation", ("next", "observation")]))
        stored = rb.storage._storage.clone()
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        assert (rb.storage._storage == stored).all()  # nothing written: no column for other states
        torch.testing.assert_close(duq.loc_, (td["observation"] * 2.0 + 5.0).mean(0))
        rb.append_transform(duq)
        batch = rb.sample()
        ratio = (batch["next", "reward"] / batch["next", "reward_original"]).squeeze(1)
        torch.testing.assert_close(ratio, expected_weight(next_group[batch["index"]]))
        # data written after the fit get no column either: it would hold clusters of the stored
        # states, which sampling never weighs (each batch searched twice, and a false warning)
        more, _, more_next = hand_built(seed=1)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            rb.extend(more)
            assert ("next", "duq_cluster") not in rb.storage._storage.keys(True)
            batch = rb.sample()
        ratio = (batch["next", "reward"] / batch["next", "reward_original"]).squeeze(1)
        torch.testing.assert_close(ratio, expected_weight(more_next[batch["index"]]))
        # a transform that leaves the states alone keeps the stored-state fit and its column
        plain = full_buffer(hand_built()[0])
        plain.append_transform(RewardScaling(loc=0.0, scale=2.0, in_keys=[("next", "reward")]))
        DUQTransform(n_clusters=3, seed=0).fit(plain)
        assert ("next", "duq_cluster") in plain.storage._storage.keys(True)

    def test_fit_probes_only_the_transforms_before_it(self):
        from torchrl.envs import ObservationNorm

        td, _, next_group = hand_built()
        # appended (unfitted) beside another transform, then fitted: the probe ran it and raised NotFittedError
        rb = full_buffer(td)
        duq = DUQTransform(n_clusters=3, seed=0)
        rb.append_transform(duq)
        rb.append_transform(RewardScaling(loc=0.0, scale=2.0, in_keys=[("next", "reward")]))
        duq.fit(rb)
        torch.testing.assert_close(duq.loc_, td["observation"].mean(0))
        # a state-changing transform after it does not change what it is fitted on
        rb = full_buffer(td)
        duq = DUQTransform(n_clusters=3, seed=0)
        rb.append_transform(duq)
        rb.append_transform(ObservationNorm(loc=5.0, scale=2.0, in_keys=["observation", ("next", "observation")]))
        duq.fit(rb)
        torch.testing.assert_close(duq.loc_, td["observation"].mean(0))  # raw states, as it sees them

    def test_one_duq_appended_twice_keeping_no_original_is_refused(self):
        # no kept original marks a shaped batch, and the first look back found the transform itself
        td, _, _ = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0, original_reward_key=None).fit(td)
        rb = full_buffer(td)
        rb.append_transform(duq)
        rb.sample()
        rb.append_transform(duq)
        with pytest.raises(RuntimeError, match=r"This replay buffer holds this DUQTransform twice \(appended twice\?\): each sampled reward would be weighed twice"):
            rb.sample()
        twice = full_buffer(td)
        inner = Compose(duq.clone())
        twice.append_transform(Compose(inner, inner))
        with pytest.raises(RuntimeError, match=r"holds this DUQTransform twice"):
            twice.sample()

    def test_two_duqs_keeping_no_original_on_one_buffer_are_refused(self):
        td, _, _ = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0, original_reward_key=None).fit(td)
        rb = full_buffer(td)
        rb.append_transform(duq)
        rb.append_transform(duq.clone())
        with pytest.raises(RuntimeError, match=r"This replay buffer applies DUQ twice \(two DUQTransforms, the second keeping no original reward\): each sampled reward"):
            rb.sample()  # the reward came out weighed twice
        # a second one keeping none after one that keeps the original: weighed twice too, refused
        keeps = DUQTransform(n_clusters=3, seed=0).fit(td)
        mixed = full_buffer(td)
        mixed.append_transform(keeps)
        mixed.append_transform(duq.clone())
        with pytest.raises(RuntimeError, match=r"the second keeping no original reward"):
            mixed.sample()
        # one keeping none on another reward weighs each reward once: allowed
        two = td.clone()
        two["next", "reward_b"] = two["next", "reward"] * 2
        on_a = DUQTransform(n_clusters=3, seed=0, original_reward_key=("next", "reward_a_original")).fit(two)
        on_b = DUQTransform(n_clusters=3, seed=0, reward_key=("next", "reward_b"), original_reward_key=None)
        on_b.load_state_dict(on_a.state_dict())
        both = full_buffer(two)
        both.append_transform(on_a)
        both.append_transform(on_b)
        batch = both.sample()
        w = on_a.weights_[on_a.predict(batch["next", "observation"])].unsqueeze(-1)
        stored = two[batch["index"]]
        torch.testing.assert_close(batch["next", "reward"], stored["next", "reward"] * w)
        torch.testing.assert_close(batch["next", "reward_b"], stored["next", "reward"] * 2 * w)
        # the other order is a deliberate second DUQ: it keeps the once-weighed reward
        deliberate = full_buffer(td)
        deliberate.append_transform(duq.clone())
        deliberate.append_transform(keeps.clone())
        batch = deliberate.sample()
        w = keeps.weights_[keeps.predict(batch["next", "observation"])].unsqueeze(-1)
        torch.testing.assert_close(batch["next", "reward"], batch["next", "reward_original"] * w)
    @pytest.mark.parametrize("reward_key", [("next", "reward"), "reward"])
    def test_appended_inverted_is_refused_on_extend(self, reward_key):
        # rb.append_transform(duq, invert=True) runs the env's pass on whole transitions on extend:
        # it failed on a missing reward (the default keys), or stored r * W(s) where W(s') was asked
        # and then refused every sample as shaped (a root reward)
        td, _, _ = hand_built()
        if reward_key == "reward":
            td["reward"] = td["next"].pop("reward")
        before = td.clone()
        duq = DUQTransform(n_clusters=3, seed=0, reward_key=reward_key,
                           original_reward_key="reward_original" if reward_key == "reward" else ("next", "reward_original")).fit(td)
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=10)
        rb.append_transform(duq, invert=True)
        with pytest.raises(RuntimeError, match=r"a whole transition.*invert=True.*append it without invert=True.*duq\(td\)\. "
                           r"Nothing was written"):
            rb.extend(td)
        assert len(rb) == 0 and (td == before).all()

    def test_not_fitted(self):
        duq = DUQTransform(n_clusters=3)
        assert not hasattr(duq, "weights_")
        td, _, _ = hand_built()
        with pytest.raises(NotFittedError, match="call transform.fit"):
            duq(td)
        with pytest.raises(NotFittedError):
            duq.weight(torch.zeros(2, 2))
        assert issubclass(NotFittedError, ValueError) and issubclass(NotFittedError, AttributeError)

    def test_missing_keys(self):
        td, _, _ = hand_built()
        duq = DUQTransform(n_clusters=3, state_key="pixels")
        with pytest.raises(KeyError, match="pixels.*entries present.*observation"):
            duq.fit(td)
        assert not duq.is_fitted
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        bad = td.clone()
        del bad["next", "reward"]
        with pytest.raises(KeyError, match="next.*reward"):
            duq(bad)

    def test_per_agent_states_of_a_nested_tensordict(self):
        # TorchRL's multi-agent layout: the root of batch [N], the agents' group of batch [N, agents]
        from torchrl.testing.mocking_classes import NestedCountingEnv

        g = torch.Generator().manual_seed(0)
        obs, next_obs = torch.randn(60, 3, 2, generator=g), torch.randn(60, 3, 2, generator=g)
        agents = TensorDict({"observation": obs}, [60, 3])
        nxt = TensorDict({"observation": next_obs, "reward": torch.rand(60, 3, 1, generator=g)}, [60, 3])
        td = TensorDict({"agents": agents, "next": {"agents": nxt, "done": torch.zeros(60, 1, dtype=torch.bool)}}, [60])
        keys = dict(
            state_key=("agents", "observation"), reward_key=("next", "agents", "reward"),
            original_reward_key=("next", "agents", "reward_original"),
        )
        # each agent's state is a row: the fit of the 180 states
        flat = DUQTransform(n_clusters=4, seed=0).fit(obs.reshape(-1, 2))
        duq = DUQTransform(n_clusters=4, seed=0, **keys).fit(td)
        torch.testing.assert_close(duq.weights_, flat.weights_, rtol=0, atol=0)
        out = duq(td)
        expected = td["next", "agents", "reward"] * flat.weight(next_obs.reshape(-1, 2)).view(60, 3, 1)
        torch.testing.assert_close(out["next", "agents", "reward"], expected)
        # in a buffer: fitted the same, no cluster column (a stored row holds 3 agents), searched
        rb = full_buffer(td.clone())
        in_rb = DUQTransform(n_clusters=4, seed=0, **keys).fit(rb)
        torch.testing.assert_close(in_rb.weights_, flat.weights_, rtol=0, atol=0)
        rb.append_transform(in_rb)
        rb.extend(td[:5].clone())
        assert not any("duq_cluster" in str(k) for k in rb.storage._storage.keys(True, True))
        batch = rb.sample()
        weights = flat.weight(batch["next", "agents", "observation"]).unsqueeze(-1)
        torch.testing.assert_close(batch["next", "agents", "reward"], batch["next", "agents", "reward_original"] * weights)
        # a reward shared by the agents cannot take per-agent weights: named, nothing written
        shared = td.clone()
        shared["next", "reward"] = torch.ones(60, 1)
        one_reward = DUQTransform(n_clusters=4, seed=0, state_key=("agents", "observation")).fit(td)
        with pytest.raises(ValueError, match=r"The reward \('next', 'reward'\) has shape \(60, 1\), not one reward per weighed state: .* weights of shape \(60, 3\)"):
            one_reward(shared)
        assert (shared["next", "reward"] == 1.0).all() and ("next", "reward_original") not in shared.keys(True)
        # through a buffer transform that changes the states: the states as sampling gives them
        normed = full_buffer(td.clone())
        normed.append_transform(ObservationNorm(loc=1.0, scale=2.0, in_keys=[("agents", "observation"), ("next", "agents", "observation")]))
        as_sampled = DUQTransform(n_clusters=4, seed=0).fit((obs * 2.0 + 1.0).reshape(-1, 2))
        torch.testing.assert_close(DUQTransform(n_clusters=4, seed=0, **keys).fit(normed).weights_, as_sampled.weights_, rtol=0, atol=0)
        # and in an env whose observations and rewards are nested per agent
        env = NestedCountingEnv(nest_obs_action=True, nest_reward=True, nested_dim=3)
        rollout = env.rollout(8)
        env_duq = DUQTransform(
            n_clusters=2, seed=0, state_key=("data", "states"), reward_key=("next", "data", "reward"),
            original_reward_key=("next", "data", "reward_original"),
        ).fit(rollout)
        shaped = TransformedEnv(env, env_duq).rollout(5)
        torch.testing.assert_close(
            shaped["next", "data", "reward"],
            shaped["next", "data", "reward_original"] * env_duq.weight(shaped["next", "data", "states"]).unsqueeze(-1),
        )

    def test_in_and_out_keys_follow_the_named_keys(self):
        duq = DUQTransform(n_clusters=3, state_key="obs", reward_key=("next", "rew"), seed=0)
        assert duq.in_keys == [("next", "obs"), ("next", "rew")]
        assert duq.out_keys == [("next", "rew"), ("next", "reward_original")]
        current = DUQTransform(n_clusters=3, features="state_action", original_reward_key=None)
        assert current.in_keys == ["observation", "action", ("next", "reward")]
        assert current.out_keys == [("next", "reward")]
        duq.in_keys = [("next", "obs"), ("next", "rew")]  # the same keys: accepted
        # other keys would be ignored by the shaping (it reads state_key and reward_key): refused
        with pytest.raises(AttributeError, match=r"in_keys are \[\('next', 'obs'\), \('next', 'rew'\)\], set by its state_key.*DUQTransform\(state_key="):
            duq.in_keys = [("next", "observation"), ("next", "reward")]
        with pytest.raises(AttributeError, match="out_keys are"):
            duq.out_keys = ["reward"]
        with pytest.raises(AttributeError, match="in_keys are .*cannot be changed in place"):
            duq.in_keys.append(("next", "other"))
        with pytest.raises(AttributeError, match="out_keys are .*cannot be changed in place"):
            duq.out_keys[0] = ("next", "other")
        assert duq.in_keys == [("next", "obs"), ("next", "rew")]
        # reading them as TorchRL does: new lists, copies and pickles are plain
        assert duq.in_keys + ["x"] == [("next", "obs"), ("next", "rew"), "x"] and type(copy.copy(duq.in_keys)) is list

    def test_states_that_are_not_vectors_are_refused_before_any_change(self):
        td, _, _ = hand_built()
        # two agents per transition: states [100, 2 agents, 2] under a batch of [100]
        agents = td.apply(lambda x: torch.stack([x, x + 1.0], 1), batch_size=[100])
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        before = duq.weights_.clone()
        with pytest.raises(ValueError, match=r"one vector per transition, but 'observation' has shape \(2, 2\) per element of a batch of shape \(100,\).*FlattenObservation.*\[N, agents\]"):
            duq.fit(agents)
        rb = full_buffer(agents.clone())
        with pytest.raises(ValueError, match="one vector per transition"):
            duq.fit(rb)
        assert ("next", "duq_cluster") not in rb.storage._storage.keys(True)
        torch.testing.assert_close(duq.weights_, before, rtol=0, atol=0)
        with pytest.raises(ValueError, match=r"\('next', 'observation'\) has shape \(2, 2\)"):
            duq(agents[:4])
        # one number per transition (a discrete action's index): the message names both fixes
        scalar = td.clone()
        scalar["action"] = torch.zeros(100, dtype=torch.int64)
        with pytest.raises(ValueError, match=r"'action' holds one number per element of a batch of shape \(100,\).*One-hot.*UnsqueezeTransform\(-1\)"):
            DUQTransform(n_clusters=3, features="state_action", seed=0).fit(scalar)
        # the fix the message names: a batch of [N, agents] clusters each agent's state, the same
        # fit as the flattened [2N] rows
        per_agent = agents.clone()
        per_agent.batch_size = [100, 2]
        fitted = DUQTransform(n_clusters=3, seed=0).fit(per_agent)
        flat = DUQTransform(n_clusters=3, seed=0).fit(per_agent.reshape(-1))
        torch.testing.assert_close(fitted.weights_, flat.weights_, rtol=0, atol=0)
        torch.testing.assert_close(fitted.weight(per_agent[:4]), flat.weight(per_agent[:4].reshape(-1)).view(4, 2), rtol=0, atol=0)

    def test_nan_states_change_nothing(self):
        td, _, _ = hand_built()
        rb = full_buffer(td)
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        before = {k: v.clone() for k, v in duq.state_dict().items() if isinstance(v, torch.Tensor)}
        stored = rb.storage._storage.clone()
        bad = td.clone()
        bad["observation"][7, 0] = float("nan")
        with pytest.raises(ValueError, match="1 of 100 states contain NaN or inf \\(first at row 7\\)"):
            duq.fit(bad)
        # a NaN in the buffer's s' (only checked for the cluster column) fails before any change too
        bad_rb = full_buffer(td.clone())
        bad_rb.storage._storage["next", "observation"][3, 1] = float("inf")
        with pytest.raises(ValueError, match="1 of 100 next states contain NaN or inf \\(first at row 3\\)"):
            duq.fit(bad_rb)
        assert ("next", "duq_cluster") not in bad_rb.storage._storage.keys(True)
        for k, v in duq.state_dict().items():
            if isinstance(v, torch.Tensor):
                assert torch.equal(v, before[k])
        assert (rb.storage._storage == stored).all()
        batch = bad[:4].clone()
        batch["next", "observation"][0, 0] = float("inf")
        with pytest.raises(ValueError, match="1 states hold NaN or inf"):
            DUQTransform(n_clusters=3, seed=0, cache_key=None).fit(td)(batch)

    def test_empty_and_too_small(self):
        with pytest.raises(ValueError, match="empty"):
            DUQTransform(n_clusters=3).fit(torch.zeros(0, 2))
        with pytest.raises(ValueError, match="n_clusters=3 is larger than the number of states \\(2\\)"):
            DUQTransform(n_clusters=3).fit(torch.zeros(2, 2))

    @pytest.mark.parametrize("ndim", [1, 2])
    def test_trajectory_storages_get_the_column(self, ndim):
        from torchrl.data.replay_buffers.samplers import SliceSampler

        # 8 trajectories of 10 steps of the hand-built transitions (80 of them), written 4 at a time;
        # TorchRL's ndim=2 storage holds them as [steps, trajectories], ndim=1 as [trajectories, steps]
        td, _, _ = hand_built()
        traj = td[:80].reshape(8, 10)
        traj["episode"] = torch.arange(8).repeat_interleave(10).view(8, 10)
        # slices of trajectories from the ndim=2 storage; whole [10]-step elements from the other
        sampler = {"sampler": SliceSampler(slice_len=5, traj_key="episode")} if ndim == 2 else {}
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(200 if ndim == 2 else 20, ndim=ndim), batch_size=20 if ndim == 2 else 2, **sampler
        )
        rb.extend(traj[:4])
        stored = rb.storage._storage
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        # the same fit as on the written transitions, read row after row
        written = stored[:10] if ndim == 2 else stored[:4]
        reference = DUQTransform(n_clusters=3, seed=0).fit(written.reshape(-1))
        torch.testing.assert_close(duq.weights_, reference.weights_, rtol=0, atol=0)
        torch.testing.assert_close(duq.cluster_centers_, reference.cluster_centers_, rtol=0, atol=0)
        column = stored["next", "duq_cluster"]
        assert column.shape == stored.shape and int((column != 0).sum()) == 40
        n = len(duq.counts_)
        expected = reference.predict(written)
        assert torch.equal((column[: written.shape[0]] - duq._code_mark()) % n, expected)
        rb.append_transform(duq)
        rb.extend(traj[4:])  # the inverse pass writes the new rows' column
        assert int((column != 0).sum()) == 80
        searched = []
        assign = duq._assign
        duq._assign = lambda x: searched.append(x.shape[0]) or assign(x)
        batch = rb.sample()
        del duq._assign
        assert searched == []  # every sampled row was looked up in the column
        assert batch.shape == ((20,) if ndim == 2 else (2, 10))
        expected_w = reference.weight(batch)
        torch.testing.assert_close(batch["next", "reward"], batch["next", "reward_original"] * expected_w.unsqueeze(-1))

    def test_fit_inputs_it_cannot_read_are_named(self):
        from torchrl.data import ListStorage

        td, _, _ = hand_built()
        duq = DUQTransform(n_clusters=3)
        with pytest.raises(TypeError, match="Cannot read the states of a ListStorage: fit needs a tensor storage"):
            duq.fit(ListStorage(10))
        for empty in (LazyTensorStorage(10), TensorDictReplayBuffer(storage=LazyTensorStorage(10))):
            # (it said "Cannot read the states of a LazyTensorStorage: fit needs a tensor storage
            # (LazyTensorStorage, ...)", naming the storage as both the problem and the fix)
            with pytest.raises(ValueError, match=r"The buffer is empty \(its LazyTensorStorage holds nothing yet\): "
                               r"extend it with the dataset \(rb.extend\(td\)\) before fit"):
                duq.fit(empty)
        plain = LazyTensorStorage(10)
        plain.set(range(4), torch.zeros(4, 2))
        with pytest.raises(TypeError, match="fit needs a storage of TensorDicts, not of plain tensors"):
            duq.fit(plain)
        with pytest.raises(ValueError, match=r"must be \[N, D\] features, got shape \(4,\)"):
            duq.fit(torch.zeros(4))
        with pytest.raises(TypeError, match="fit expects a replay buffer, a storage, a TensorDict or a \\[N, D\\] tensor, got str"):
            duq.fit("hopper-medium")
        with pytest.raises(TypeError, match="States must be real numbers, got dtype torch.complex64"):
            duq.fit(torch.zeros(8, 2, dtype=torch.complex64))
        assert not duq.is_fitted
        fitted = DUQTransform(n_clusters=3, seed=0).fit(td)
        state = fitted.state_dict()
        state["counts_"] = state["counts_"][:2]
        with pytest.raises(ValueError, match=r"state_dict entry counts_ has shape \(2,\), expected \(3,\)"):
            DUQTransform(n_clusters=3).load_state_dict(state)

    @pytest.mark.parametrize("bad", [(25.0, -10.0), (1.0, 1.0)])
    def test_bad_sigmoid_range(self, bad):
        with pytest.raises(ValueError, match="low < high"):
            DUQTransform(sigmoid_range=bad)

    def test_bad_options(self):
        with pytest.raises(ValueError, match="weight_on='current'"):
            DUQTransform(features="state_action", weight_on="next")
        with pytest.raises(ValueError, match="weight_on"):
            DUQTransform(weight_on="previous")
        with pytest.raises(ValueError, match="n_clusters must be a positive int, got 0"):
            DUQTransform(n_clusters=0)
        with pytest.raises(ValueError, match="n_clusters must be a positive int, got True"):
            DUQTransform(n_clusters=True)
        with pytest.raises(ValueError, match="features must be 'state' or 'state_action', got 'pixels'"):
            DUQTransform(features="pixels")
        import numpy as np

        duq = DUQTransform(n_clusters=np.int64(3))  # a value from a numpy grid or a config
        assert duq.n_clusters == 3 and type(duq.n_clusters) is int
        # normalize="yes" was kept as a truthy string (and saved so in the state_dict); numpy's bool is read
        with pytest.raises(ValueError, match=r"normalize must be True or False, got 'yes' \(a str\)"):
            DUQTransform(normalize="yes")
        assert DUQTransform(normalize=np.bool_(False)).normalize is False
        assert [DUQTransform(normalize=v).normalize for v in (torch.tensor([False]), np.array(True), np.array([False]), 1)] == [
            False, True, False, True]
        # (a meta tensor holds no value: torch's own "cannot be called on meta tensors" before)
        for not_one_boolean in (np.array([True, False]), torch.tensor([True, True]), torch.tensor([1]),
                                torch.tensor(True, device="meta")):
            with pytest.raises(ValueError, match="normalize must be True or False"):
                DUQTransform(normalize=not_one_boolean)

    @pytest.mark.parametrize("argument", ["state_key", "action_key", "reward_key", "original_reward_key", "cache_key"])
    def test_a_key_that_is_not_a_tensordict_key_is_named(self, argument):
        # TorchRL's own error named neither the argument nor what a key is ("key should be a Sequence<NestedKey>")
        for bad in (5, ["observation"]):
            with pytest.raises(ValueError, match=rf"{argument} must be a TensorDict key: a string or a tuple of strings, "
                                                 rf"e.g. \('next', 'reward'\); got {re.escape(repr(bad))}"):
                DUQTransform(**{argument: bad})

    def test_kmeans_kwargs_cannot_take_the_transforms_own_arguments(self):
        with pytest.raises(ValueError, match=r"may not set \['device', 'seed'\].*DUQTransform\(device=..., seed=...\)"):
            DUQTransform(n_clusters=3, kmeans_kwargs={"seed": 1, "device": "cpu", "tol": 0.0})
        with pytest.raises(ValueError, match=r"may not set \['random_state'\].*DUQTransform\(seed=...\)"):
            DUQTransform(n_clusters=3, backend="sklearn", kmeans_kwargs={"random_state": 1})

    def test_bad_keys_and_backend_options_are_refused_at_construction(self):
        with pytest.raises(ValueError, match=r"state_key=\('next', 'observation'\) names a next-state entry.*\('observation'\)"):
            DUQTransform(state_key=("next", "observation"))
        with pytest.raises(TypeError, match=r"Unknown k-means arguments \['maxiter'\] for backend 'torch'.*'max_iter'"):
            DUQTransform(kmeans_kwargs={"maxiter": 5})
        with pytest.raises(TypeError, match=r"Unknown k-means arguments \['foo'\] for backend 'sklearn'"):
            DUQTransform(backend="sklearn", kmeans_kwargs={"n_init": 1, "foo": 2})
        with pytest.raises(ValueError, match="Unknown k-means backend 'faiss'"):
            DUQTransform(backend="faiss")
        with pytest.raises(ValueError, match="algorithm must be 'lloyd' or 'minibatch', got 'elkan'"):
            DUQTransform(algorithm="elkan")
        from sklearn.cluster import KMeans as SkKMeans

        with pytest.raises(TypeError, match=r"\['tol'\] were given with an estimator object.*configure the estimator"):
            DUQTransform(backend=SkKMeans(3), kmeans_kwargs={"tol": 0.1})

    def test_fit_refuses_a_buffer_of_integer_rewards(self):
        td, _, next_group = hand_built()
        td["next", "reward"] = torch.arange(100).unsqueeze(1)
        rb = full_buffer(td)
        with pytest.raises(TypeError, match="dtype torch.int64.*reward.float"):
            DUQTransform(n_clusters=3, seed=0).fit(rb)
        assert ("next", "duq_cluster") not in rb.storage._storage.keys(True)
        # the fix the message names: a buffer that casts its rewards is fitted and sampled
        from torchrl.envs import DTypeCastTransform

        rb.append_transform(DTypeCastTransform(torch.int64, torch.float32, in_keys=[("next", "reward")]))
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        rb.append_transform(duq)
        batch = rb.sample()
        idx = batch["index"]
        expected = idx.float() * expected_weight(next_group[idx])
        torch.testing.assert_close(batch["next", "reward"].squeeze(1), expected)

    def test_integer_reward_is_refused_before_anything_is_written(self):
        td, _, _ = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        ints = td.clone()
        ints["next", "reward"] = torch.arange(100).unsqueeze(1)
        with pytest.raises(TypeError, match="dtype torch.int64.*truncated.*reward.float"):
            duq(ints)
        assert torch.equal(ints["next", "reward"], torch.arange(100).unsqueeze(1))
        assert ("next", "reward_original") not in ints.keys(True)

    def test_dimension_mismatch(self):
        td, _, _ = hand_built()
        duq = DUQTransform(n_clusters=3, seed=0).fit(td)
        with pytest.raises(ValueError, match="dimension 2 but got dimension 5"):
            duq.weight(torch.zeros(3, 5))


class TestTorchRLDatasets:
    def test_d4rl_experience_replay(self, tmp_path, monkeypatch):
        """Fit on TorchRL's own D4RL buffer (read here from a file we write in D4RL's format)."""
        import torchrl.data.datasets.d4rl as d4rl_mod

        from torchrl_duq.data import write_d4rl

        td, _, next_group = hand_built()
        path = write_d4rl(
            tmp_path / "tiny.hdf5",
            {
                "observations": td["observation"].numpy(),
                "actions": td["action"].numpy(),
                "rewards": td["next", "reward"].squeeze(1).numpy(),
                "terminals": td["next", "done"].squeeze(1).numpy(),
                "timeouts": td["next", "done"].squeeze(1).numpy(),
                "next_observations": td["next", "observation"].numpy(),
            },
        )
        monkeypatch.setitem(d4rl_mod.D4RL_DATASETS, "tiny-v2", "file://unused")
        monkeypatch.setattr(d4rl_mod, "_download_dataset_from_url", lambda url, p: str(path))
        rb = d4rl_mod.D4RLExperienceReplay("tiny-v2", batch_size=32, direct_download=True, root=tmp_path / "d4rl")
        duq = DUQTransform(n_clusters=3, seed=0).fit(rb)
        assert sorted(duq.counts_.tolist()) == [s - (s == 60) for s in SIZES]  # TorchRL drops the last step
        assert ("next", "duq_cluster") not in rb.storage._storage.keys(True)  # locked memmap: left alone
        rb.append_transform(duq)
        batch = rb.sample()
        # counts 10, 30, 59: x = -10 + (c - 10) / 49 * 35
        shaped = [sigmoid(-10.0), sigmoid(-10.0 + 20 / 49 * 35), sigmoid(25.0)]
        assert sorted(duq.weights_.tolist()) == pytest.approx(shaped, rel=1e-6)
        # each row weighed by its s' (the file's next_observations), told by its original reward
        expected = batch["next", "reward_original"] * torch.tensor(shaped)[next_group[hand_built_rows(batch)]].unsqueeze(1)
        torch.testing.assert_close(batch["next", "reward"], expected)


def test_fit_command_prints_the_fit_and_saves_it(hopper_rollout_file, tmp_path, capsys):
    import json

    from torchrl_duq.cli import main
    from torchrl_duq.data import load_dataset

    out = tmp_path / "duq.pt"
    assert main(["fit", str(hopper_rollout_file), "--n-clusters", "8", "--seed", "3", "--out", str(out)]) == 0
    printed = capsys.readouterr()
    summary = json.loads(printed.out)  # stdout is the JSON alone (| jq), the note goes to stderr
    assert printed.err.strip() == f"saved the fitted state_dict to {out}"
    direct = DUQTransform(n_clusters=8, seed=3).fit(load_dataset(str(hopper_rollout_file)))
    assert summary["transitions"] == 300 and summary["fit_seconds"] >= 0
    assert {k: summary[k] for k in direct.fit_summary()} == direct.fit_summary()
    loaded = DUQTransform(n_clusters=8)
    loaded.load_state_dict(torch.load(out))
    assert torch.equal(loaded.counts_, direct.counts_) and torch.equal(loaded.weights_, direct.weights_)


def test_fit_command_judges_its_settings_before_loading_the_dataset(tmp_path, monkeypatch):
    import torchrl_duq.data as data
    from torchrl_duq.cli import main

    monkeypatch.setattr(data, "load_dataset", lambda *a, **k: pytest.fail("loaded the dataset"))
    with pytest.raises(ValueError, match="features='state_action' weighs the pair"):
        main(["fit", "hopper-medium", "--features", "state_action", "--weight-on", "next"])
    with pytest.raises(ValueError, match="sigmoid_range"):
        main(["fit", "hopper-medium", "--sigmoid-range", "5", "5"])
    # an --out that exists is kept (it was replaced by the fit), and a folder is refused before the fit
    mine = tmp_path / "notes.txt"
    mine.write_text("my notes")
    with pytest.raises(FileExistsError, match=rf"--out {mine} exists: give another file, or --overwrite to replace it"):
        main(["fit", "hopper-medium", "--out", str(mine)])
    assert mine.read_text() == "my notes"
    with pytest.raises(IsADirectoryError, match=rf"--out {tmp_path} is a folder: name the file"):
        main(["fit", "hopper-medium", "--out", str(tmp_path)])
    # a folder it cannot write to (torch.save failed after the fit); /proc refuses even root
    with pytest.raises(PermissionError, match=r"--out /proc/duq.pt: cannot write in its folder /proc \(.*\); give a file in a folder"):
        main(["fit", "hopper-medium", "--out", "/proc/duq.pt"])
    from torchrl_duq.cli import console

    assert console(["fit", "hopper-medium", "--out", "/proc/duq.pt"]) == 2  # one line, no traceback
