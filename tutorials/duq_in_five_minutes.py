r"""
DUQ in five minutes
===================

**Author**: the torchrl_duq maintainers

.. grid:: 2

    .. grid-item-card::  :octicon:`mortar-board;1em;` What you will learn

      * how to fit a :class:`~torchrl_duq.DUQTransform` on an offline dataset;
      * how appending it to a replay buffer rewrites every sampled reward;
      * how to read the fitted counts and weights (the paper's Figures 2 and 3).

    .. grid-item-card::  :octicon:`list-unordered;1em;` Prerequisites

      * TorchRL's replay buffers (:class:`~torchrl.data.TensorDictReplayBuffer`)
        and transforms.

Offline RL learns from a fixed dataset. Wherever the dataset rarely goes,
the critic has seen few targets and its value estimates are unreliable; an
agent that follows those estimates walks into regions it knows nothing about.
DUQ (Discrete Uncertainty Quantification) is a cheap way to tell the agent
where the data is thin: cluster the dataset's states with k-means, count the
states in each Voronoi region, squash the counts into a weight in
:math:`(0, 1)` with a sigmoid, and multiply each transition's reward by the
weight of the region its next state lands in (Eq. 7 of the paper):

.. math::

    r_\text{DUQ}(s, a, s') = r(s, a, s') \, W(s').

Any offline algorithm then trains on the reshaped reward. In TorchRL terms
this is a :class:`~torchrl.envs.Transform` that is *fitted once* (like
:class:`~torchrl.envs.ObservationNorm` with ``init_stats``) and then sits on
the replay buffer, rewriting ``("next", "reward")`` of every sampled batch.
"""

######################################################################
# Settings
# --------
#
# The tutorial runs top to bottom in under a minute on a CPU (44 s on one
# of our 2-core machines beside two training jobs, making its 100k-transition
# dataset included; later runs load that dataset from the cache).
# ``TORCHRL_DUQ_TUTORIAL_FAST=1`` (what the test suite sets) shrinks it
# further; figures are written to ``TORCHRL_DUQ_TUTORIAL_OUT``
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
# The paper uses 512 to 4096 regions on D4RL's 1M-transition datasets
# (1024 in its Figure 2); on a smaller dataset we use fewer, keeping a few
# hundred states per region (:doc:`choosing_clusters_and_range` shows why
# too many regions hurt).
N_CLUSTERS = 64 if FAST else 256

torch.manual_seed(0)

######################################################################
# A small "medium" dataset
# ------------------------
#
# :func:`torchrl_duq.data.small_dataset` rolls the committed behaviour policy
# of ``hopper-medium`` out for ``size`` steps (once; the file is cached) and
# returns a :class:`~torchrl.data.TensorDictReplayBuffer` in TorchRL's offline
# layout, the same layout as :class:`~torchrl.data.datasets.D4RLExperienceReplay`.
# With the real D4RL file at hand, :func:`torchrl_duq.data.load_dataset`
# reads it into the same kind of buffer, and everything below is unchanged.

from torchrl_duq.data import small_dataset

rb = small_dataset("hopper-medium", size=DATASET_SIZE, batch_size=256, progress=False)
print(rb)

######################################################################
# A sample is a batch of transitions: the state ``"observation"``, the action,
# and under ``"next"`` what followed: the next state, the reward and the
# done flags.

batch = rb.sample()
print(batch)
print("rewards of the first 5 transitions:", batch["next", "reward"][:5].squeeze(-1))

######################################################################
# Fitting DUQ
# -----------
#
# :class:`~torchrl_duq.DUQTransform` follows scikit-learn's estimator
# conventions: the constructor only stores its arguments, :meth:`fit` does
# the work and returns the transform, and what was fitted ends in an
# underscore (``counts_``, ``weights_``, ``cluster_centers_``, ``inertia_``...).
#
# ``fit`` accepts the replay buffer itself. It z-scores the states (so that
# a joint angle and a velocity weigh alike), runs k-means, counts each
# region's states :math:`|R_i|` (the DUQ metric, Eq. 6) and maps the counts
# onto the sigmoid's input range ``(low, high)``:
#
# .. math::
#
#     x_i = \text{low} + \frac{c_i - c_{\min}}{c_{\max} - c_{\min}}(\text{high} - \text{low}),
#     \qquad W_i = \frac{1}{1 + e^{-x_i}}.
#
# ``(-10, 25)`` is the range of the paper's experiments: the rarest region
# gets :math:`\sigma(-10) \approx 0`, the most visited :math:`\sigma(25) \approx 1`.

from torchrl_duq import DUQTransform

duq = DUQTransform(n_clusters=N_CLUSTERS, sigmoid_range=(-10.0, 25.0), seed=0)
duq.fit(rb)
print(duq)
print("states per region: min", int(duq.counts_.min()), "median", int(duq.counts_.median()),
      "max", int(duq.counts_.max()))
print("weights of the first 8 regions:", duq.weights_[:8])

######################################################################
# Asking for a fitted attribute before ``fit`` raises a
# :class:`~torchrl_duq.NotFittedError` that says what to do:

from torchrl_duq import NotFittedError

try:
    DUQTransform(n_clusters=8).counts_
except NotFittedError as err:
    print(err)

######################################################################
# Reshaped rewards on every sample
# --------------------------------
#
# The fitted transform is appended to the buffer like any other TorchRL
# transform. From now on each ``rb.sample()`` goes through it: the reward is
# multiplied by the weight of the next state's region, and the untouched
# reward is kept under ``("next", "reward_original")``, so nothing is lost.
# The stored transitions' values are never changed; ``fit`` only added one integer column,
# ``("next", "duq_cluster")``, with a code per transition (its region and a
# fingerprint of its state, checked on sampling), so that sampling costs a
# table look-up rather than a nearest-centroid search. (A memory-mapped or
# locked buffer, such as TorchRL's ``D4RLExperienceReplay``, gets no column:
# every sample is searched, with the same weights.)

rb.append_transform(duq)
batch = rb.sample()
print(batch)

######################################################################
# Side by side, for a few transitions: the original reward, the weight of
# :math:`s'` and the reward the learner will see.

weight = duq.weight(batch)  # W(s') of each transition, recomputed from the states
for r0, w, r in zip(
    batch["next", "reward_original"][:6].squeeze(-1).tolist(),
    weight[:6].tolist(),
    batch["next", "reward"][:6].squeeze(-1).tolist(),
):
    print(f"original {r0:7.3f}   x  W(s') {w:.3f}   =  DUQ reward {r:7.3f}")

torch.testing.assert_close(batch["next", "reward"], batch["next", "reward_original"] * weight.unsqueeze(-1))

######################################################################
# On average the learner sees a smaller reward; how much smaller depends on
# how many transitions end in sparsely visited regions.

print(f"mean reward: original {batch['next', 'reward_original'].mean():.3f}, "
      f"DUQ {batch['next', 'reward'].mean():.3f}")

######################################################################
# DUQ and your reward
# ~~~~~~~~~~~~~~~~~~~
#
# A weight multiplies the reward, so its effect depends on the reward's sign:
# this dataset's rewards are positive, and a rare region pays less; a
# *negative* reward there would become milder, a rare region penalised *less*
# (``torchrl-duq dataset info`` prints a dataset's ``negative_reward_share``;
# our medium datasets hold under 1%). Mind the order of an affine reward
# transform such as ``RewardScaling`` in the buffer too: scaling then weighing
# is not weighing then scaling. And report returns in the original reward:
# the training tutorials evaluate in an env without DUQ.

######################################################################
# Figure 2: the DUQ metric
# ------------------------
#
# The paper's Figure 2 shows the raw metric, the number of dataset states in
# each region; we sort the regions from the emptiest to the fullest, as its
# Figure 3 orders them. Its scale depends on the dataset size and on ``n_clusters`` (the paper's
# reaches about 3000 with 1024 regions on 1M states); that is why it is
# rescaled onto a fixed sigmoid range before use.

counts, order = torch.sort(duq.counts_)

fig, ax = plt.subplots(figsize=(7, 3.5))
ax.bar(range(N_CLUSTERS), counts.numpy(), width=1.0, color="tab:blue")
ax.set_xlabel("region (sorted by count)")
ax.set_ylabel(r"states in region, $|R_i|$")
ax.set_title(f"DUQ metric, hopper-medium ({len(rb):,} transitions, {N_CLUSTERS} regions)")
ax.set_xlim(-0.5, N_CLUSTERS - 0.5)
fig.tight_layout()
fig.savefig(OUT / "duq_counts.png", dpi=120)

######################################################################
# Figure 3: weights for two sigmoid ranges
# ----------------------------------------
#
# The same counts, through two input ranges. The weights come from
# :func:`torchrl_duq.functional.counts_to_weights`, the one definition of the
# formula that the transform itself uses. With ``(-10, 25)`` the sigmoid
# crosses 0.5 at :math:`10/35 \approx 29\%` of the way from the smallest to
# the largest count; with ``(-25, 10)`` the crossing moves to 71%. How many
# regions fall below the crossing depends on how the counts spread between
# the smallest and the largest: with a few very large regions, most regions
# sit low on the scale and are cut even at ``(-10, 25)``. The script prints the shares for the fit you made; the
# negative end sets how many regions go to 0, the positive end how many stay
# at 1.

from torchrl_duq.functional import counts_to_weights

ranges = [(-10.0, 25.0), (-25.0, 10.0)]
torch.testing.assert_close(counts_to_weights(duq.counts_, ranges[0]), duq.weights_)

fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), sharey=True)
for ax, sigmoid_range in zip(axes, ranges):
    w = counts_to_weights(counts, sigmoid_range)
    ax.bar(range(N_CLUSTERS), w.numpy(), width=1.0, color="tab:green")
    kept = float((w * counts).sum() / counts.sum())  # mean weight over the dataset's states
    print(f"range {sigmoid_range}: {int((w < 0.5).sum())} of {N_CLUSTERS} regions below 0.5, "
          f"{int((w > 0.95).sum())} above 0.95; mean weight per state {kept:.2f}")
    ax.set_title(f"sigmoid range {sigmoid_range}\nmean weight per state: {kept:.2f}")
    ax.set_xlabel("region (sorted by count)")
    ax.set_xlim(-0.5, N_CLUSTERS - 0.5)
axes[0].set_ylabel(r"weight $W_i$")
axes[0].set_ylim(0, 1.05)
fig.suptitle("DUQ weights per region, ready for training")
fig.tight_layout()
fig.savefig(OUT / "duq_weights.png", dpi=120)

######################################################################
# Where to go next
# ----------------
#
# * :doc:`train_cql_with_duq` trains CQL on this buffer with and without DUQ,
#   and :doc:`train_bcq_with_duq` BCQ.
# * :doc:`choosing_clusters_and_range` picks ``n_clusters`` and the range,
#   and compares state and state-action clustering.
# * The fit lives in registered buffers: ``duq.state_dict()`` saves it,
#   ``duq.to("cuda")`` moves it, and the transform also works inside a
#   :class:`~torchrl.envs.TransformedEnv` for online fine-tuning
#   (:doc:`duq_in_an_env`).

print("figures written to", OUT.resolve())
