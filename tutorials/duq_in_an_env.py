r"""
DUQ in an environment, beside other transforms
==============================================

**Author**: the torchrl_duq maintainers

.. grid:: 2

    .. grid-item-card::  :octicon:`mortar-board;1em;` What you will learn

      * how a fitted :class:`~torchrl_duq.DUQTransform` weighs an env's rewards
        (online fine-tuning after offline training), and why the env gets
        ``duq.clone()``;
      * how DUQ composes with :class:`~torchrl.envs.ObservationNorm`, in a
        replay buffer and in an env;
      * what it refuses, and how to do what was meant instead.

    .. grid-item-card::  :octicon:`list-unordered;1em;` Prerequisites

      * :doc:`duq_in_five_minutes`;
      * TorchRL's :class:`~torchrl.envs.TransformedEnv` and
        :class:`~torchrl.envs.Compose`.

A fitted DUQ is a lookup from states to weights. In a replay buffer it rewrites
each sampled reward as :math:`r \, W(s')`; in a :class:`~torchrl.envs.TransformedEnv`
it rewrites each step's reward the same way, so that an agent fine-tuned online
keeps being paid less where the offline dataset was thin.
"""

######################################################################
# Settings
# --------
#
# The tutorial runs in well under a minute on a CPU;
# ``TORCHRL_DUQ_TUTORIAL_FAST=1`` (what the test suite sets) shrinks it
# further. Its figure goes to ``TORCHRL_DUQ_TUTORIAL_OUT`` (default:
# ``tutorial_figures/``).

import os
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

FAST = os.environ.get("TORCHRL_DUQ_TUTORIAL_FAST", "0") == "1"
OUT = Path(os.environ.get("TORCHRL_DUQ_TUTORIAL_OUT", "tutorial_figures"))
OUT.mkdir(parents=True, exist_ok=True)

DATASET_SIZE = 10_000 if FAST else 50_000
N_CLUSTERS = 64 if FAST else 128
STEPS = 300 if FAST else 1000

torch.manual_seed(0)

######################################################################
# The offline fit
# ---------------
#
# As in :doc:`duq_in_five_minutes`: a small hopper-medium dataset, DUQ fitted
# on it and appended to its replay buffer.

from torchrl_duq import DUQTransform
from torchrl_duq.data import load_policy, small_dataset
from torchrl_duq.envs import make_env

rb = small_dataset("hopper-medium", size=DATASET_SIZE, batch_size=256, progress=False)
duq = DUQTransform(n_clusters=N_CLUSTERS, seed=0).fit(rb)
rb.append_transform(duq)

######################################################################
# An env gets a clone
# -------------------
#
# A TorchRL transform has one container: its checks (another DUQ before it, the
# transforms before it) read the transforms around it. The buffer's DUQ stays
# the buffer's, and TorchRL would have handed it to the env without a word, so
# DUQ refuses; :meth:`~torchrl_duq.DUQTransform.clone` is a copy with the same
# fit.

from torchrl.envs import ObservationNorm

env = make_env("hopper", seed=0)  # a TransformedEnv (its DoubleToFloat: below)
try:
    env.append_transform(duq)
except AttributeError as error:
    refused = str(error)
print("refused:", refused)

env.append_transform(duq.clone())
print(env.transform)

######################################################################
# :func:`~torchrl_duq.envs.make_env` casts Gymnasium's float64 observations with
# :class:`~torchrl.envs.DoubleToFloat`, which comes before DUQ: a cast changes
# no units, so DUQ weighs the states its fit saw.
#
# Each step's reward is now the env's reward times :math:`W(s')`, the weight
# of the state the step led to; the original is kept under
# ``("next", "reward_original")``. We roll out the behaviour policy that made
# the dataset and a random one.

from torchrl.envs.utils import ExplorationType, set_exploration_type

actor, _ = load_policy("hopper-medium")
with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
    behaviour = env.rollout(STEPS, actor, break_when_any_done=False)
random = env.rollout(STEPS, break_when_any_done=False)

for name, td in (("behaviour policy", behaviour), ("random actions", random)):
    weights = td["next", "reward"] / td["next", "reward_original"]
    print(f"{name}: mean W(s') {weights.mean():.3f} over {td.numel()} steps")

######################################################################
# The random actions fall within a few steps and reset, over and over. Where
# they fall, the states are among the dataset's thinnest (its episodes seldom
# end so soon); the states near the start, where every episode of the dataset
# begins, are among its densest. The plot shows each step's weight.

w_random = (random["next", "reward"] / random["next", "reward_original"]).squeeze(-1)
ends = random["next", "done"].squeeze(-1)
print(f"random actions: mean W(s') {w_random[ends].mean():.3f} on the {int(ends.sum())} steps that end an "
      f"episode, {w_random[~ends].mean():.3f} on the others")

fig, ax = plt.subplots(figsize=(7, 3))
for name, td in (("behaviour policy", behaviour), ("random actions", random)):
    ax.plot((td["next", "reward"] / td["next", "reward_original"]).squeeze(-1)[:300], label=name, lw=1)
ax.set_xlabel("env step")
ax.set_ylabel(r"$W(s')$")
ax.set_ylim(-0.02, 1.02)
ax.legend(loc="lower right")
fig.tight_layout()
fig.savefig(OUT / "env_weights.png", dpi=120)

######################################################################
# Shaped rollouts and the buffer
# ------------------------------
#
# A buffer whose DUQ shapes rewards on sampling must not store rewards an env
# already shaped: they would be weighed twice. ``extend`` refuses them before
# anything is written, naming the way back to the original reward.

try:
    rb.extend(behaviour)
except ValueError as error:
    print(str(error)[:160], "...")

######################################################################
# The data the buffer holds are a :class:`~torchrl.data.TensorStorage` of the
# dataset, which does not grow: to fine-tune on new rollouts, give them a buffer
# of their own (with ``duq.clone()`` if they should be weighed on sampling),
# storing the *original* reward as the error says.

from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

online = TensorDictReplayBuffer(storage=LazyTensorStorage(10 * STEPS), batch_size=64)
online.append_transform(duq.clone())
td = behaviour.exclude(("next", "reward_original")).set(("next", "reward"), behaviour["next", "reward_original"])
online.extend(td)
batch = online.sample()
print("online batch: shaped", batch["next", "reward"].mean().item(), "original", batch["next", "reward_original"].mean().item())

######################################################################
# Beside ObservationNorm
# ----------------------
#
# DUQ weighs states in the units its fit saw. Fitted on a buffer whose
# transforms normalise the states, it clustered normalised states: ``fit(rb)``
# runs the buffer's transforms before DUQ, on copies of the stored rows. The
# transform must normalise both the state and the next state: the fit clusters
# the states :math:`s` and the weights read :math:`s'`, so a transform of one
# alone is refused at ``fit``.

loc = rb[:]["observation"].mean(0)
scale = rb[:]["observation"].std(0).clamp_min(1e-6)
norm = dict(loc=-loc / scale, scale=1 / scale)  # ObservationNorm writes x * scale + loc: z-scores


def normalised_buffer():
    out = small_dataset("hopper-medium", size=DATASET_SIZE, batch_size=256, progress=False)
    out.append_transform(ObservationNorm(**norm, in_keys=["observation", ("next", "observation")]))
    return out


half = small_dataset("hopper-medium", size=DATASET_SIZE, batch_size=256, progress=False)
half.append_transform(ObservationNorm(**norm, in_keys=["observation"]))
half_fit = DUQTransform(n_clusters=N_CLUSTERS, seed=0)
try:
    half_fit.fit(half)
except ValueError as error:
    print(str(error)[:150], "...")

normed = normalised_buffer()
duq_normed = DUQTransform(n_clusters=N_CLUSTERS, seed=0).fit(normed)
normed.append_transform(duq_normed)

######################################################################
# In an env, that DUQ goes after the same normalisation (of ``"observation"``,
# the env's name for both :math:`s` and :math:`s'`): it then weighs the states
# as its fit saw them. In front of it, it would weigh raw states among
# normalised centroids; DUQ knows which transforms its fit went through and
# says so, once.

after, before = make_env("hopper", seed=0), make_env("hopper", seed=0)
after.append_transform(ObservationNorm(**norm, in_keys=["observation"]))
after.append_transform(duq_normed.clone())
before.append_transform(duq_normed.clone())
before.append_transform(ObservationNorm(**norm, in_keys=["observation"]))
with warnings.catch_warnings(record=True) as said:
    warnings.simplefilter("always")
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        shaped_after = after.rollout(STEPS, actor, break_when_any_done=False)
    quiet_after = len(said)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        shaped_before = before.rollout(STEPS, actor, break_when_any_done=False)
print("warnings behind the norm:", quiet_after, "| in front of it:", [str(w.message)[:90] for w in said[quiet_after:]])

######################################################################
# Behind the norm, each step is weighed by :math:`W` of its normalised
# :math:`s'`, in the units the fit clustered:

w_after = (shaped_after["next", "reward"] / shaped_after["next", "reward_original"]).squeeze(-1)
w_expected = duq_normed.weight((shaped_after["next", "observation"]))
agree = float((w_after - w_expected).abs().max())
print(f"behind the norm, largest difference from W of the normalised s': {agree:.2e}")

######################################################################
# Where to go next
# ----------------
#
# * :doc:`choosing_clusters_and_range` picks ``n_clusters`` and the range.
# * With ``weight_on="current"`` an env weighs each step by :math:`W(s)` of the
#   state it was taken in, which DUQ records under ``"duq_state_weight"`` at
#   reset and in each step's output (where it sees the state).

print("figures written to", OUT.resolve())
