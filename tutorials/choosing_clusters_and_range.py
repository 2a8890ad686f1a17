r"""
Choosing the number of clusters and the sigmoid range
=====================================================

**Author**: the torchrl_duq maintainers

.. grid:: 2

    .. grid-item-card::  :octicon:`mortar-board;1em;` What you will learn

      * how to read the k-means distortion (``inertia_``) to pick ``n_clusters``;
      * how the sigmoid's input range moves weight mass towards 0 or 1;
      * what clustering state-action pairs instead of states changes;
      * what ``weight_on="next"`` (Eq. 7) and ``"current"`` (Algorithm 2) weigh.

    .. grid-item-card::  :octicon:`list-unordered;1em;` Prerequisites

      * :doc:`duq_in_five_minutes`.

DUQ has two knobs of its own; the paper tunes the first per task and keeps
the second (its Table 2: 512 to 4096 regions, the range ``(-10, 25)`` throughout):

* ``n_clusters``, the number of Voronoi regions. Too few, and every region
  holds many states, so the counts say little about where the data is thin;
  too many, and the counts become noise (a region of 3 states is "rare" by
  chance).
* ``sigmoid_range``, the ``(low, high)`` interval the counts are mapped onto
  before the sigmoid. It decides how many regions end near 0 (penalised) and
  how many near 1 (reward kept).

This tutorial looks at both on a small ``hopper-medium`` dataset, then at two
modelling choices: which features are clustered (``features``) and which
state of a transition is weighed (``weight_on``).
"""

######################################################################
# Settings
# --------
#
# ``TORCHRL_DUQ_TUTORIAL_FAST=1`` (what the test suite sets) shrinks the
# dataset and the cluster counts; figures go to ``TORCHRL_DUQ_TUTORIAL_OUT``
# (default: ``tutorial_figures/``).

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

FAST = os.environ.get("TORCHRL_DUQ_TUTORIAL_FAST", "0") == "1"
OUT = Path(os.environ.get("TORCHRL_DUQ_TUTORIAL_OUT", "tutorial_figures"))
OUT.mkdir(parents=True, exist_ok=True)

DATASET_SIZE = 10_000 if FAST else 100_000
CLUSTER_GRID = [8, 16, 32, 64, 128, 256, 512] if FAST else [32, 64, 128, 256, 512, 1024, 2048]
N_CLUSTERS = 64 if FAST else 256  # used in the rest of the tutorial
SEED = 0

from torchrl_duq import DUQTransform
from torchrl_duq.data import small_dataset

rb = small_dataset("hopper-medium", size=DATASET_SIZE, batch_size=256, progress=False)
# the whole dataset as one TensorDict: TorchRL 0.15 hands back the storage's own TensorDict
# here, not a copy, so do not change it in place (``duq.label(rb)`` below adds its column to it)
data = rb[:]
print(data)

# The episodes are stored one after the other: a new episode id marks a
# first step, and the distance to the last first step is the time in the episode.
episode = data["episode"]
first = torch.ones(len(data), dtype=torch.bool)
first[1:] = episode[1:] != episode[:-1]
index = torch.arange(len(data))
time_in_episode = index - torch.cummax(torch.where(first, index, 0), 0).values

######################################################################
# Distortion against the number of clusters
# -----------------------------------------
#
# The paper picks ``n_clusters`` "based on the distortion observed in the
# discretization process": the k-means objective, the sum of squared
# distances of the (standardised) states to their centroid, which the fitted
# transform exposes as ``inertia_``. It always falls as ``n_clusters`` grows,
# and on data with a few separate modes it stops falling fast once each mode
# has its regions (an "elbow"): past it, more regions mostly split
# well-covered areas further. Hopper's states have no such modes: each
# doubling of ``n_clusters`` cuts the distortion by about the same factor
# (printed below), so there is no elbow to read. We choose by the other two
# checks instead: enough states per region that the sparse tail is not noise
# (the paper's 512 to 4096 regions for 1M transitions hold 244 to 1,953
# states each), and no single region dwarfing the others. The rest of the
# tutorial uses ``N_CLUSTERS`` = 256: about 390 states per region here.
#
# The shape of the counts matters as much. We plot each fit's sorted counts
# divided by their mean: a flat curve means every region is equally visited
# and DUQ has nothing to say; the left tail is the part of the state space
# DUQ will penalise. And, since the weights come from the counts *min-max*
# scaled onto the sigmoid's range, the right end matters too: the single
# largest region sets the scale for all the others. The third panel shows
# the mean weight per dataset state at the paper's range ``(-10, 25)``
# (``fit_summary()["state_weight_mean"]``, which a DUQ training run records in
# its ``result.json``).

fits, mean_weight, early_share = {}, [], []
for k in CLUSTER_GRID:
    fit = fits[k] = DUQTransform(n_clusters=k, seed=SEED).fit(data)
    counts = fit.counts_
    mean_weight.append(fit.fit_summary()["state_weight_mean"])
    labels = fit.predict(data["observation"])  # the region of each state s
    largest = labels == counts.argmax()
    early_share.append(float((time_in_episode[largest] < 3).float().mean()))
    print(f"n_clusters={k:5d}  inertia={float(fit.inertia_):10.1f}  "
          f"states per region: min {int(counts.min()):5d}, median {int(counts.median()):5d}, "
          f"max {int(counts.max()):5d}  mean weight per state {mean_weight[-1]:.2f}  "
          f"(largest region: {early_share[-1]:.0%} of its states in an episode's first 3 steps)")

inertia = [float(fits[k].inertia_) for k in CLUSTER_GRID]
# the distortion kept by each doubling: near-equal factors mean a smooth fall, no elbow
halving = [after / before for before, after in zip(inertia, inertia[1:])]
print("inertia(2k) / inertia(k):", ", ".join(f"{r:.2f}" for r in halving))

######################################################################
# Read the printout with the figure below. With few regions, the largest
# region is just a busy part of the gait. With many, it can be made of the
# episodes' *first states*: Hopper starts every episode within a few
# thousandths of the same pose, and its first steps from there hardly
# differ, so as soon as the regions get small, k-means gives them regions of
# their own, each holding one state per episode. When episodes are short,
# that is many times the mean count, and
# min-max scaling then pushes every other region towards the low end of the
# range: the mean weight collapses. Two ways out: fewer regions, or a larger
# ``high`` (next section), which moves the sigmoid's crossing down. Which
# region is largest depends on the data, so check it for your own dataset
# before trusting a range taken from elsewhere.

fig, (ax_elbow, ax_counts, ax_mean) = plt.subplots(1, 3, figsize=(15, 4))
ax_elbow.plot(CLUSTER_GRID, inertia, marker="o")
ax_elbow.set_xscale("log", base=2)
ax_elbow.set_xticks(CLUSTER_GRID, [str(k) for k in CLUSTER_GRID])
ax_elbow.set_xlabel("n_clusters")
ax_elbow.set_ylabel("inertia (sum of squared distances)")
ax_elbow.set_title("k-means distortion")
ax_elbow.grid(alpha=0.3)
cmap = plt.get_cmap("viridis")
for i, k in enumerate(CLUSTER_GRID):
    c = torch.sort(fits[k].counts_).values.double()
    ax_counts.plot(torch.linspace(0, 1, k), c / c.mean(), color=cmap(i / max(len(CLUSTER_GRID) - 1, 1)),
                   label=f"{k}")
ax_counts.set_xlabel("region (sorted by count, as a fraction of n_clusters)")
ax_counts.set_ylabel("count / mean count")
ax_counts.set_title("shape of the DUQ metric")
ax_counts.legend(title="n_clusters", fontsize="small")
ax_counts.grid(alpha=0.3)
ax_mean.plot(CLUSTER_GRID, mean_weight, marker="o", color="tab:green")
ax_mean.set_xscale("log", base=2)
ax_mean.set_xticks(CLUSTER_GRID, [str(k) for k in CLUSTER_GRID])
ax_mean.set_ylim(0, 1.05)
ax_mean.set_xlabel("n_clusters")
ax_mean.set_ylabel("mean weight per state")
ax_mean.set_title("weight kept at sigmoid range (-10, 25)")
ax_mean.grid(alpha=0.3)
fig.tight_layout()
fig.savefig(OUT / "clusters_inertia.png", dpi=120)

######################################################################
# The sigmoid range
# -----------------
#
# The counts :math:`c_i` are mapped linearly onto ``(low, high)`` and
# squashed, :math:`W_i = \sigma(x_i)`. The sigmoid crosses 0.5 where
# :math:`x_i = 0`, that is at the fraction :math:`-\text{low} / (\text{high} - \text{low})`
# of the way from the smallest count to the largest, and it is saturated a few
# units either side. So:
#
# * a more negative ``low`` moves the crossing up: more regions scored 0;
# * a larger ``high`` moves it down: more regions kept at 1;
# * a narrower range (``(-5, 5)``) makes the step softer.
#
# :meth:`~torchrl_duq.DUQTransform.set_sigmoid_range` re-shapes the fitted
# counts without clustering again, so trying ranges is free. Below, for each
# range, the weight of every region and the share of the *dataset's states*
# whose weight is near 0, in between, or near 1.

duq = fits[N_CLUSTERS]
counts_sorted, order = torch.sort(duq.counts_)
ranges = [(-50.0, 10.0), (-25.0, 10.0), (-10.0, 25.0), (-10.0, 50.0), (-5.0, 5.0)]
share = {}

fig, (ax_w, ax_share) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [3, 2]})
for sigmoid_range in ranges:
    duq.set_sigmoid_range(sigmoid_range)
    w = duq.weights_[order]
    per_state = duq.counts_.double() / duq.counts_.sum()
    low_w = float(per_state[duq.weights_ < 0.05].sum())
    high_w = float(per_state[duq.weights_ > 0.95].sum())
    share[sigmoid_range] = (low_w, 1.0 - low_w - high_w, high_w)
    ax_w.plot(range(N_CLUSTERS), w, label=str(sigmoid_range), drawstyle="steps-mid")
    print(f"range {str(sigmoid_range):14s} crossing at {-sigmoid_range[0] / (sigmoid_range[1] - sigmoid_range[0]):.0%} "
          f"of the count span; states with W<0.05: {low_w:.0%}, W>0.95: {high_w:.0%}, "
          f"mean W per state: {duq.fit_summary()['state_weight_mean']:.2f}")
ax_w.set_xlabel("region (sorted by count)")
ax_w.set_ylabel(r"weight $W_i$")
ax_w.set_title(f"weights per region ({N_CLUSTERS} regions)")
ax_w.legend(title="sigmoid range", fontsize="small")
ax_w.grid(alpha=0.3)
labels = [str(r) for r in ranges]
bottom = [0.0] * len(ranges)
for j, (name, color) in enumerate(
    [("W < 0.05", "tab:red"), ("in between", "tab:gray"), ("W > 0.95", "tab:green")]
):
    values = [share[r][j] for r in ranges]
    ax_share.barh(labels, values, left=bottom, color=color, label=name)
    bottom = [b + v for b, v in zip(bottom, values)]
ax_share.set_xlabel("share of the dataset's states")
ax_share.set_xlim(0, 1)
ax_share.set_title("where the weight mass goes")
ax_share.legend(loc="lower right", fontsize="small")
fig.tight_layout()
fig.savefig(OUT / "sigmoid_ranges.png", dpi=120)

######################################################################
# The transform reads ``weights_`` on every sample, so a new range takes
# effect on a buffer at once. With the transform on the buffer (fitted on a
# TensorDict, it wrote no cluster column into the buffer: ``label(rb)``
# writes it, so that sampling looks each transition's region up instead of
# searching it; the weights are the same either way):

rb.append_transform(duq.label(rb))
for sigmoid_range in [(-10.0, 25.0), (-25.0, 10.0)]:
    duq.set_sigmoid_range(sigmoid_range)
    torch.manual_seed(SEED)
    batch = rb.sample()
    print(f"range {sigmoid_range}: mean sampled reward {batch['next', 'reward'].mean():.3f} "
          f"(original {batch['next', 'reward_original'].mean():.3f})")
duq.set_sigmoid_range((-10.0, 25.0))

######################################################################
# States or state-action pairs
# ----------------------------
#
# The paper clusters states: :math:`W(s')` says how well the dataset knows
# where a transition *lands*, whatever action got it there. With
# ``features="state_action"`` the transform clusters the concatenated
# :math:`(s, a)` instead (standardised together), and weighs each
# transition by its own pair: the weight then also says whether this *action*
# is a usual one in this state, which is the kind of out-of-distribution
# action that offline methods such as CQL worry about.
#
# To see what this changes, we weigh each dataset transition twice: with its
# own action, and with a uniformly random action in the same state. State
# clustering cannot tell the two apart. State-action clustering gives the
# random actions lower weights, but by less than one might hope: a Voronoi
# region reaches as far as its centroid is the nearest one, so a pair far
# from all the data still gets the weight of the region it falls in. DUQ
# measures how much data a region holds, not how far a point is from the
# data; the squared distance to the nearest centroid (right) separates the
# two sets of actions much better. The paper leaves state-action clustering
# as future work, and this is one reason to treat it with care.

from torchrl_duq.functional import augment_centers, nearest_center, standardize

duq_sa = DUQTransform(n_clusters=N_CLUSTERS, features="state_action", seed=SEED).fit(data)
print(duq_sa)

generator = torch.Generator().manual_seed(SEED)
random_actions = data.clone(False)
random_actions["action"] = torch.rand(data["action"].shape, generator=generator) * 2 - 1  # Hopper's bounds
w_sa_data = duq_sa.weight(data)
w_sa_random = duq_sa.weight(random_actions)
w_s_data = duq.weight(data)
w_s_random = duq.weight(random_actions)
assert torch.equal(w_s_data, w_s_random)  # state features ignore the action


def distance_to_data(transform, td):
    """Squared distance of each (s, a) to its nearest centroid, in standardised units."""
    features = torch.cat([td["observation"], td["action"]], -1)
    z = standardize(features, transform.loc_, transform.scale_)
    _, distance = nearest_center(z, augment_centers(transform.cluster_centers_), return_distances=True)
    return distance


d_data, d_random = distance_to_data(duq_sa, data), distance_to_data(duq_sa, random_actions)
print(f"state-action features, dataset actions: mean W {w_sa_data.mean():.3f}, "
      f"mean squared distance to the nearest centroid {d_data.mean():.2f}")
print(f"state-action features, random actions:  mean W {w_sa_random.mean():.3f}, "
      f"mean squared distance to the nearest centroid {d_random.mean():.2f}")

fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
bins = torch.linspace(0, 1, 21).tolist()
for ax, (title, w_data, w_random) in zip(
    axes,
    [("features='state' (weighs s'; the two coincide)", w_s_data, w_s_random),
     ("features='state_action' (weighs (s, a))", w_sa_data, w_sa_random)],
):
    ax.hist(w_data.numpy(), bins=bins, alpha=0.6, label="dataset action", color="tab:blue")
    ax.hist(w_random.numpy(), bins=bins, alpha=0.6, label="random action", color="tab:orange")
    ax.set_title(title)
    ax.set_xlabel("DUQ weight of the transition")
    ax.set_ylabel("transitions")
    ax.legend()
top = float(torch.quantile(torch.cat([d_data, d_random]), 0.99))
dist_bins = torch.linspace(0, top, 41).tolist()
axes[2].hist(d_data.clamp(max=top).numpy(), bins=dist_bins, alpha=0.6, label="dataset action", color="tab:blue")
axes[2].hist(d_random.clamp(max=top).numpy(), bins=dist_bins, alpha=0.6, label="random action", color="tab:orange")
axes[2].set_title("state-action: distance to the nearest centroid")
axes[2].set_xlabel("squared distance, standardised units\n(last bin: above the 99th percentile)")
axes[2].set_ylabel("transitions")
axes[2].legend()
fig.tight_layout()
fig.savefig(OUT / "state_vs_state_action.png", dpi=120)

######################################################################
# Which state is weighed: ``weight_on``
# -------------------------------------
#
# Both variants cluster the dataset's states :math:`s` (Algorithm 1); they
# differ in which state of :math:`(s, a, r, s')` is looked up:
#
# * ``weight_on="next"`` (the default, Eq. 7): :math:`r \cdot W(s')`. The
#   reward of the step *into* a sparsely visited region is cut, which is what
#   teaches the agent to avoid going there.
# * ``weight_on="current"`` (Algorithm 2): :math:`r \cdot W(s)`. The reward
#   earned *from* a sparse region is cut.
#
# Along a trajectory :math:`s'` of one transition is :math:`s` of the next, so
# in the middle of episodes the two variants weigh the same states, one step
# apart: a single transition can differ (the points off the diagonal below
# are steps from a sparse region into a dense one, or back), but on average
# they agree. Where they can part is at the ends of episodes:
#
# * the first transition of an episode: ``"current"`` weighs the initial
#   state :math:`s_0`, which is never anyone's :math:`s'`. Every episode
#   starts near the same pose but contributes a single state there, so
#   depending on how the k-means cuts that area its region can be small and
#   the first reward of *every* episode cut, although the start is the one
#   place evaluation is sure to visit;
# * the last transition of an episode that ends in a fall: :math:`s'` is a
#   fallen state, which the dataset holds few of (it is in no transition's
#   :math:`s`, so it is placed in the nearest region of the clustering), and
#   :math:`s`, the hopper tipping over, is rare too; both variants cut the
#   reward there, each for its own reason.
#
# Whether they do depends on ``n_clusters``, on the data and on where the
# k-means happens to cut the start area: small changes to either can make or
# remove a sharp split of the first steps (a mean W(s) near 0 against a mean
# W(s') near 1). So look at the numbers printed below for your own fit.

duq_current = DUQTransform(n_clusters=N_CLUSTERS, weight_on="current", seed=SEED).fit(data)
torch.testing.assert_close(duq_current.cluster_centers_, duq.cluster_centers_)  # the same clustering
w_next = duq.weight(data)
w_current = duq_current.weight(data)
terminal = data["next", "terminated"].squeeze(-1)
middle = ~first & ~terminal
kinds = {"first step": first, "middle": middle, "terminal (fall)": terminal}
for name, mask in kinds.items():
    print(f"{name:16s} {int(mask.sum()):6d} transitions: mean W(s) {w_current[mask].mean():.3f} "
          f"(weight_on='current'), mean W(s') {w_next[mask].mean():.3f} (weight_on='next')")

fig, (ax_scatter, ax_bar) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [3, 2]})
jitter = (torch.rand(2, len(data), generator=generator) - 0.5) * 0.03
for (name, mask), color, size in zip(kinds.items(), ["tab:purple", "tab:blue", "tab:red"], [14, 3, 14]):
    background = name == "middle"
    ax_scatter.scatter((w_current + jitter[0])[mask], (w_next + jitter[1])[mask], s=size,
                       alpha=0.25 if background else 0.8, color=color, label=name, zorder=1 if background else 3)
ax_scatter.plot([0, 1], [0, 1], color="grey", linestyle="--", linewidth=1)
ax_scatter.set_xlabel(r"$W(s)$, weight_on='current'")
ax_scatter.set_ylabel(r"$W(s')$, weight_on='next'")
ax_scatter.set_title("per-transition weights (jittered)")
ax_scatter.legend(loc="lower right", fontsize="small")
for offset, (name, w) in zip((-0.2, 0.2), [("weight_on='current'", w_current), ("weight_on='next'", w_next)]):
    means = [float(w[mask].mean()) for mask in kinds.values()]
    ax_bar.bar([i + offset for i in range(len(kinds))], means, width=0.4, label=name)
ax_bar.set_xticks(range(len(kinds)), list(kinds))
ax_bar.set_ylabel("mean weight")
ax_bar.set_ylim(0, 1.1)
ax_bar.set_title("mean weight by transition kind")
ax_bar.legend(fontsize="small")
fig.tight_layout()
fig.savefig(OUT / "weight_on.png", dpi=120)

######################################################################
# Summary
# -------
#
# * Pick ``n_clusters`` with enough states per region that the sparse tail is
#   not noise (the paper's 512 to 4096 regions for 1M transitions hold 244 to
#   1,953 states on average), at the elbow of the distortion curve where the
#   data has one (Hopper's has none), and check that no single region (such
#   as the initial states) dwarfs the others: the weights are scaled by the
#   largest count.
# * The range's ``low`` sets how much of the data is penalised, its ``high``
#   how much keeps its reward; try ranges with ``set_sigmoid_range``, which
#   costs no refit.
# * ``features="state_action"`` also penalises unusual actions, as far as
#   they land in sparse regions;
#   ``weight_on`` chooses whether arriving in (``"next"``) or leaving from
#   (``"current"``) a sparse region costs reward.
