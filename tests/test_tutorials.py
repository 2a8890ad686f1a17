"""The sphinx-gallery tutorials run top to bottom in fast mode, write their figures, and compute what they say."""
import math
import re
import runpy
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
TUTORIALS = ROOT / "tutorials"

FIGURES = {
    "duq_in_five_minutes.py": ["duq_counts.png", "duq_weights.png"],
    "train_cql_with_duq.py": ["cql_learning_curves.png"],
    "train_bcq_with_duq.py": ["bcq_learning_curves.png"],
    "duq_in_an_env.py": ["env_weights.png"],
    "choosing_clusters_and_range.py": [
        "clusters_inertia.png",
        "sigmoid_ranges.png",
        "state_vs_state_action.png",
        "weight_on.png",
    ],
}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def run_tutorial(monkeypatch, tmp_path):
    """Runs a tutorial in fast mode with its figures in ``tmp_path``; returns its namespace."""
    import matplotlib.pyplot as plt

    monkeypatch.setenv("TORCHRL_DUQ_TUTORIAL_FAST", "1")
    monkeypatch.setenv("TORCHRL_DUQ_TUTORIAL_OUT", str(tmp_path))
    monkeypatch.delenv("TORCHRL_DUQ_TUTORIAL_FULL", raising=False)
    # On a small shared CPU, torch's intra-op threads fight each other in the
    # k-means (several times slower than one thread); the tutorials' sizes are tiny.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)

    def run(name):
        namespace = runpy.run_path(str(TUTORIALS / name), run_name="__main__")
        for figure in FIGURES[name]:
            path = tmp_path / figure
            assert path.exists(), f"{name} did not write {figure}"
            data = path.read_bytes()
            assert data[:8] == PNG_MAGIC, f"{figure} is not a PNG"
            assert len(data) > 10_000, f"{figure} is only {len(data)} bytes"
            width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
            assert width >= 400 and height >= 250, f"{figure} is {width}x{height}"
        return namespace

    yield run
    plt.close("all")
    torch.set_num_threads(threads)


def test_duq_in_five_minutes(run_tutorial):
    ns = run_tutorial("duq_in_five_minutes.py")
    batch, duq, rb = ns["batch"], ns["duq"], ns["rb"]
    # the sampled reward is the original times the weight of s'
    expected = batch["next", "reward_original"] * duq.weight(batch["next", "observation"]).unsqueeze(-1)
    torch.testing.assert_close(batch["next", "reward"], expected)
    assert not torch.equal(batch["next", "reward"], batch["next", "reward_original"])
    # Figure 2 counts every dataset state once, in the region of its nearest centre; Figure 3's
    # weights are the min-max scaled counts through the sigmoid on (-10, 25)
    counted = torch.bincount(duq.predict(rb[:]["observation"]), minlength=ns["N_CLUSTERS"])
    assert int(counted.sum()) == len(rb) == ns["DATASET_SIZE"]
    assert torch.equal(ns["counts"], counted.sort().values.to(ns["counts"].dtype))
    c = counted.double()
    torch.testing.assert_close(duq.weights_.double(), torch.sigmoid(-10.0 + (c - c.min()) / (c.max() - c.min()) * 35.0),
                               rtol=1e-6, atol=1e-7)
    # "fit only added one integer column; the stored values are never changed"
    stored = rb.storage._storage
    assert stored["next", "duq_cluster"].dtype == torch.int64
    assert [k for k in stored.keys(True, True) if "duq" in str(k)] == [("next", "duq_cluster")]
    torch.testing.assert_close(stored["next", "reward"][batch["index"]], batch["next", "reward_original"], rtol=0, atol=0)


def test_train_cql_with_duq(run_tutorial):
    ns = run_tutorial("train_cql_with_duq.py")
    # the tutorial writes its own loop rather than calling torchrl_duq.train.train
    assert ns["train"].__code__.co_filename == str(TUTORIALS / "train_cql_with_duq.py")
    steps = list(range(0, ns["TOTAL_STEPS"] + 1, ns["EVAL_EVERY"]))
    assert set(ns["histories"]) == {"original reward", "DUQ reward"}
    for history in ns["histories"].values():
        assert history["step"] == steps
        assert all(math.isfinite(score) for score in history["score"])
        assert all(math.isfinite(loss) for loss in history["loss_qvalue"][1:])
    # only the DUQ buffer reshapes rewards
    batch = ns["rb_duq"].sample()
    torch.testing.assert_close(
        batch["next", "reward"], batch["next", "reward_original"] * ns["duq"].weight(batch["next", "observation"]).unsqueeze(-1)
    )
    assert ("next", "reward_original") not in ns["rb_original"].sample().keys(True)
    # the same networks and evaluation episodes at the start, then apart
    original, shaped = ns["histories"]["original reward"], ns["histories"]["DUQ reward"]
    assert original["score"][0] == shaped["score"][0]
    assert original["loss_qvalue"][1:] != shaped["loss_qvalue"][1:]
    # the four optimisers share out the loss's trainable parameters, each one to one optimiser
    fresh, _, optimizers, _ = ns["make_cql"]()
    groups = [[id(p) for group in opt.param_groups for p in group["params"]] for opt in optimizers.values()]
    trainable = {id(p) for p in fresh.parameters() if p.requires_grad}
    assert sum(map(len, groups)) == len(trainable) and set().union(*map(set, groups)) == trainable


def test_train_bcq_with_duq(run_tutorial):
    from torch.nn.utils import parameters_to_vector as vector

    from torchrl_duq import BCQLoss, normalized_score
    from torchrl_duq.train import evaluate

    ns = run_tutorial("train_bcq_with_duq.py")
    assert ns["train"].__code__.co_filename == str(TUTORIALS / "train_bcq_with_duq.py")
    steps = list(range(0, ns["TOTAL_STEPS"] + 1, ns["EVAL_EVERY"]))
    original, shaped = ns["histories"]["original reward"], ns["histories"]["DUQ reward"]
    for history in (original, shaped):
        assert history["step"] == steps and all(math.isfinite(v) for v in history["score"])
    # the three optimisers share out the loss's trainable parameters, each one to one optimiser
    fresh, optimizers, _ = ns["make_bcq"]()
    groups = [[id(p) for group in opt.param_groups for p in group["params"]] for opt in optimizers.values()]
    trainable = {id(p) for p in fresh.parameters() if p.requires_grad}
    assert sum(map(len, groups)) == len(trainable) and set().union(*map(set, groups)) == trainable

    def networks(loss):
        return {"actor": vector(loss.actor_network_params.flatten_keys().values()),
                "critic": vector(loss.qvalue_network_params.flatten_keys().values()),
                "vae": vector(loss.vae_network.parameters())}

    # every network trained, in both runs; the VAE, which sees no reward, to the same bits in both,
    # its losses too; the critics part
    start, (after_original, after_shaped) = networks(fresh), (networks(loss) for _, loss in ns["runs"].values())
    for after in (after_original, after_shaped):
        assert all(not torch.equal(after[name], start[name]) for name in start)
    assert torch.equal(after_original["vae"], after_shaped["vae"])
    assert not torch.equal(after_original["critic"], after_shaped["critic"])
    assert original["vae_recon"][1:] == shaped["vae_recon"][1:] and ns["same_vae"] is True
    assert original["loss_qvalue"][1:] != shaped["loss_qvalue"][1:]
    # the loss the tutorial prints: its VAE loss is its two terms, its TD errors are in the batch
    loss_td, batch = ns["loss_td"], ns["batch"]
    assert isinstance(ns["loss_module"], BCQLoss) and ns["loss_module"].num_samples == ns["NUM_SAMPLES"]
    torch.testing.assert_close(loss_td["loss_vae"], loss_td["vae_recon"] + 0.5 * loss_td["vae_kl"])
    assert batch["td_error"].shape == (ns["BATCH_SIZE"],)
    torch.testing.assert_close(
        batch["next", "reward"], batch["next", "reward_original"] * ns["duq"].weight(batch["next", "observation"]).unsqueeze(-1)
    )
    # the policy acts inside the bounds; an evaluation leaves torch's generator as it found it and
    # starts its episodes alike at every call
    spec = ns["action_spec"]
    assert bool(((ns["acted"]["action"] >= spec.space.low) & (ns["acted"]["action"] <= spec.space.high)).all())
    state = torch.get_rng_state()
    returns = evaluate(ns["policy"], ns["eval_env"], episodes=ns["EVAL_EPISODES"], max_steps=ns["EVAL_MAX_STEPS"], seed=ns["SEED"])
    assert torch.equal(torch.get_rng_state(), state)
    torch.manual_seed(123)  # elsewhere: the second evaluation's draws must be evaluate's own seed's
    assert ns["score"](ns["policy"]) == float(normalized_score("hopper", returns).mean())


def test_choosing_clusters_and_range(run_tutorial):
    ns = run_tutorial("choosing_clusters_and_range.py")
    inertia = ns["inertia"]
    assert len(inertia) == len(ns["CLUSTER_GRID"]) >= 3
    assert all(a > b for a, b in zip(inertia, inertia[1:])), f"inertia does not fall with n_clusters: {inertia}"
    # the prose: no elbow, each doubling keeps about the same share of the distortion
    halving = ns["halving"]
    assert halving == [b / a for a, b in zip(inertia, inertia[1:])]
    assert 0.5 < min(halving) and max(halving) < 0.75 and max(halving) - min(halving) < 0.1, halving
    share = ns["share"]
    for low_mid_high in share.values():
        assert sum(low_mid_high) == pytest.approx(1.0)
    # a more negative low sends more of the data to weight 0; a larger high more to weight 1
    assert share[(-50.0, 10.0)][0] >= share[(-25.0, 10.0)][0] >= share[(-10.0, 25.0)][0]
    assert share[(-10.0, 50.0)][2] >= share[(-10.0, 25.0)][2]
    # state features ignore the action; state-action features do not
    assert torch.equal(ns["w_s_data"], ns["w_s_random"])
    assert float(ns["w_sa_random"].mean()) < float(ns["w_sa_data"].mean())  # random actions weigh less

    def separation(higher, lower):  # P(a draw of `higher` exceeds one of `lower`): the ROC AUC
        return float(torch.searchsorted(lower.sort().values, higher).double().mean()) / len(lower)

    # "the distance separates much better": random actions lie farther from the data's centroids
    # far more often than they weigh less (here ~0.86 against ~0.53)
    by_distance = separation(ns["d_random"], ns["d_data"])
    by_weight = separation(ns["w_sa_data"], ns["w_sa_random"])
    assert by_distance > 0.75 and by_distance > by_weight + 0.2, (by_distance, by_weight)
    assert float(ns["d_random"].mean()) > float(ns["d_data"].mean())
    # weight_on changes which state is looked up, not the clustering
    torch.testing.assert_close(ns["duq_current"].cluster_centers_, ns["duq"].cluster_centers_)
    first = ns["first"]
    assert int(first.sum()) == int(ns["data"]["episode"].unique().numel())
    # "on average they agree" in the middle of the episodes
    middle = ns["middle"]
    assert abs(float(ns["w_next"][middle].mean()) - float(ns["w_current"][middle].mean())) < 0.02


def test_duq_in_an_env(run_tutorial):
    ns = run_tutorial("duq_in_an_env.py")
    duq, rb, env = ns["duq"], ns["rb"], ns["env"]
    # the buffer's DUQ was refused by the env, which holds its cast and a clone of the same fit
    assert "held by the transforms of a replay buffer (one it was appended to" in ns["refused"]
    assert [type(t).__name__ for t in env.transform] == ["DoubleToFloat", "DUQTransform"]
    clone = env.transform[1]
    assert clone is not duq and torch.equal(clone.weights_, duq.weights_) and duq in list(rb.transform)
    # each step's reward is the env's times W of the state it led to (an independent search)
    for td in (ns["behaviour"], ns["random_td"]):
        nearest = torch.cdist(((td["next", "observation"] - duq.loc_) / duq.scale_).double(), duq.cluster_centers_.double()).argmin(1)
        torch.testing.assert_close(td["next", "reward"], td["next", "reward_original"] * duq.weights_[nearest].unsqueeze(-1))
    # what its text reads off the printout: the weight drops in the last steps before a fall, and
    # is near 1 on an episode's first step
    assert int(ns["ends"].sum()) >= 3
    assert max(ns["w_falls"], ns["w_before"]) < ns["w_far"] and ns["w_starts"] > 0.85
    # the shaped rollouts were refused and nothing was written
    assert "nothing was written" in ns["refused_extend"] and len(rb) == ns["DATASET_SIZE"]
    assert ("next", "reward_original") not in rb.storage._storage.keys(True)
    # the fine-tuning buffer stores the original reward and shapes it on sampling
    batch = ns["batch"]
    torch.testing.assert_close(batch["next", "reward_original"], ns["behaviour"]["next", "reward_original"][batch["index"]])
    torch.testing.assert_close(batch["next", "reward"], batch["next", "reward_original"] * duq.weight(batch).unsqueeze(-1))
    # the collector's batches, from the env holding the clone, are stored shaped beside the original
    kept = ns["kept"]
    assert len(ns["collected"]) == ns["STEPS"] and ("next", "reward_original") in kept.keys(True)
    assert float((kept["next", "reward"] - kept["next", "reward_original"]).abs().max()) > 0.01
    torch.testing.assert_close(kept["next", "reward"], kept["next", "reward_original"] * duq.weight(kept).unsqueeze(-1))
    # the buffer's norm gives z-scores, fitted through
    sample = ns["normed"].sample()["observation"]
    assert float(sample.mean(0).abs().max()) < 0.25 and float((sample.std(0) - 1).abs().max()) < 0.25
    ((name, keys, stats),) = ns["duq_normed"].state_dict()["_extra_state"]["fit_through"]
    assert (name, keys, stats["standard_normal"]) == ("ObservationNorm", (("next", "observation"),), True)
    torch.testing.assert_close(stats["loc"], ns["norm"]["loc"].double())  # its statistics, recorded
    torch.testing.assert_close(stats["scale"], ns["norm"]["scale"].double())
    # behind the same normalisation the env weighs as the fit did; in front of it, it says so, once
    assert ns["quiet_after"] == 0 and ns["said_before"] == 1 and len(ns["said"]) == 2
    assert "The fit clustered the states as ObservationNorm (writing" in str(ns["said"][0].message)
    assert "has other statistics (loc and scale)" in str(ns["said"][1].message)  # the norm of twice the scale
    assert ns["agree"] < 1e-6
    # the fit refused on a normalisation of s alone is not fitted
    assert not ns["half_fit"].is_fitted and ("next", "duq_cluster") not in ns["half"].storage._storage.keys(True)


def test_tutorials_are_sphinx_gallery_files():
    readme = (TUTORIALS / "README.rst").read_text()
    assert re.match(r"(.+)\n(=+)\n", readme)
    names = sorted(p.name for p in TUTORIALS.glob("*.py"))
    assert names == sorted(FIGURES)
    for name in names:
        text = (TUTORIALS / name).read_text()
        title = re.match(r'r?"""\n(.+)\n(=+)\n', text)
        assert title, f"{name} does not open with a reST title"
        assert len(title.group(2)) == len(title.group(1)), f"{name}: the title's underline has the wrong length"
        assert text.count("\n" + "#" * 70 + "\n") >= 4, f"{name} has too few text cells"
        assert name[:-3] in readme, f"README.rst does not list {name}"


def test_the_gallery_builds_in_the_readers_order(tmp_path):
    # docs/conf.py turns the tutorials into a sphinx-gallery; converted without running them
    # (plot_gallery=0), with every warning an error: a broken reST cell or :doc: link fails here
    import shutil
    import subprocess
    import sys

    # in a copy: sphinx-gallery writes the converted tutorials beside conf.py
    for folder in ("docs", "tutorials"):
        shutil.copytree(TUTORIALS.parent / folder, tmp_path / folder, ignore=shutil.ignore_patterns("_build", "tutorials"))
    done = subprocess.run([sys.executable, "-m", "sphinx", "-W", "-q", "-b", "html", "-D", "plot_gallery=0",
                           str(tmp_path / "docs"), str(tmp_path / "html")], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    index = (tmp_path / "html" / "tutorials" / "index.html").read_text()
    linked = list(dict.fromkeys(re.findall(r'href="([a-z_]+)\.html"', index)))
    listed = re.findall(r":doc:`([a-z_]+)`", (TUTORIALS / "README.rst").read_text())
    assert linked == listed and sorted(listed) == sorted(name[:-3] for name in FIGURES)

