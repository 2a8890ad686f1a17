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
      * how a :class:`~torchrl.collectors.Collector`'s batches reach a buffer
        with the weighing done once;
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
# A TorchRL transform belongs to one container, and DUQ's checks read the
# transforms around it. TorchRL would move the buffer's DUQ into the env
# without a word, so DUQ refuses. Give the env
# :meth:`~torchrl_duq.DUQTransform.clone`: a copy with the same fit.

from torchrl.envs import ObservationNorm

env = make_env("hopper", seed=0)  # a TransformedEnv that casts the observations to float32
try:
    env.append_transform(duq)
except AttributeError as error:
    refused = str(error)
print("refused:", refused)

env.append_transform(duq.clone())
print(env.transform)

######################################################################
# The cast, :class:`~torchrl.envs.DoubleToFloat`, comes before DUQ. A cast
# changes no units, so DUQ weighs the states its fit saw.
#
# Each step's reward is now the env's reward times :math:`W(s')`, the weight
# of the state the step led to. The original is kept under
# ``("next", "reward_original")``: sum that one for the task's own return (an
# evaluation in this env would otherwise report shaped returns). We roll out
# the behaviour policy that made the dataset, and random actions, and read
# each step's weight with ``duq.weight`` (the same fit as the env's clone).

from torchrl.envs.utils import ExplorationType, set_exploration_type

actor, _ = load_policy("hopper-medium")
with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
    behaviour = env.rollout(STEPS, actor, break_when_any_done=False)
random_td = env.rollout(STEPS, break_when_any_done=False)

for name, td in (("behaviour policy", behaviour), ("random actions", random_td)):
    weights = duq.weight(td)  # W(s') of each step, from ("next", "observation")
    torch.testing.assert_close(td["next", "reward"], td["next", "reward_original"] * weights.unsqueeze(-1))
    print(f"{name}: mean W(s') {weights.mean():.3f} over {td.numel()} steps")

######################################################################
# Random actions make hopper fall within a few dozen steps, and the env resets.
# The weight drops in the last steps before a fall, where the dataset's
# episodes seldom go. Just after a reset it is near 1: every episode of the
# dataset starts there.

w_random = duq.weight(random_td)
ends = random_td["next", "done"].squeeze(-1)
to_end = torch.full_like(ends, -1, dtype=torch.long)  # steps to the end of each step's episode
next_end = None
for i in reversed(range(len(ends))):
    next_end = i if ends[i] else next_end
    to_end[i] = -1 if next_end is None else next_end - i
starts = torch.cat([torch.tensor([True]), ends[:-1]])  # the first step of each episode
w_falls, w_before, w_far, w_starts = (float(w_random[m].mean()) for m in
                                       (to_end == 0, (to_end >= 1) & (to_end <= 5), to_end >= 10, starts))
print(f"random actions, {int(ends.sum())} falls: mean W(s') {w_falls:.3f} at the falls, {w_before:.3f} 1-5 steps "
      f"before them, {w_far:.3f} 10 or more steps before; {w_starts:.3f} on each episode's first step")

fig, ax = plt.subplots(figsize=(7, 3))
for name, td in (("behaviour policy", behaviour), ("random actions", random_td)):
    ax.plot(duq.weight(td)[:300], label=name, lw=1)
for i in torch.nonzero(ends[:300]).flatten().tolist():
    ax.axvline(i, color="tab:orange", alpha=0.3, lw=0.8)  # the random actions' falls
ax.set_xlabel("env step (shaded: the random actions' falls)")
ax.set_ylabel(r"$W(s')$")
ax.set_ylim(-0.02, 1.02)
ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0))
fig.tight_layout()
fig.savefig(OUT / "env_weights.png", dpi=120)

######################################################################
# Shaped rollouts and the buffer
# ------------------------------
#
# A buffer whose DUQ shapes rewards on sampling must not store rewards an env
# already shaped: they would be weighed twice. ``extend`` refuses them before
# anything is written, and says how to get the original reward back.

try:
    rb.extend(behaviour)
except ValueError as error:
    refused_extend = str(error)
print(refused_extend)

######################################################################
# This buffer's storage is the dataset, and it is full: ``extend`` would
# overwrite its oldest transitions. Give new rollouts a buffer of their own,
# with ``duq.clone()`` if they should be weighed on sampling, and store the
# *original* reward, as the error says.

from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

online = TensorDictReplayBuffer(storage=LazyTensorStorage(10 * STEPS), batch_size=64)
online.append_transform(duq.clone())
td = behaviour.exclude("reward_original", ("next", "reward_original"))
td["next", "reward"] = behaviour["next", "reward_original"]
online.extend(td)
batch = online.sample()
print(f"online batch: shaped reward {batch['next', 'reward'].mean():.3f}, original {batch['next', 'reward_original'].mean():.3f}")

######################################################################
# So online fine-tuning has two coherent set-ups, and one weighing each:
#
# * the env holds DUQ and its rollouts go to a buffer *without* one: they are
#   stored shaped, with the original reward beside them;
# * the env holds none and the buffer holds ``duq.clone()``: rollouts are
#   stored as the env gave them and shaped on sampling, as above.
#
# A TorchRL :class:`~torchrl.collectors.Collector` feeds either. Here, the
# first: the env holding the clone collects with the behaviour policy, and a
# buffer without DUQ stores its batches shaped, the original reward beside
# them. (For the second, collect in an env without DUQ into ``online``.)

from torchrl.collectors import Collector

# (the policy is an MLP and needs no InitTracker: TorchRL 0.15 warns of one missing from any env
# unless told whether to add it)
collector = Collector(env, actor, frames_per_batch=STEPS // 2, total_frames=STEPS,
                      auto_register_policy_transforms=False)
collected = TensorDictReplayBuffer(storage=LazyTensorStorage(STEPS), batch_size=64)
for data in collector:
    collected.extend(data.reshape(-1))
collector.shutdown()
kept = collected.storage[:]
print(f"collected {len(collected)} steps: stored reward {kept['next', 'reward'].mean():.3f}, "
      f"original {kept['next', 'reward_original'].mean():.3f}")

######################################################################
# Beside ObservationNorm
# ----------------------
#
# DUQ weighs states in the units its fit saw. ``fit(rb)`` runs the buffer's
# transforms before DUQ, on copies of the stored rows, so behind an
# :class:`~torchrl.envs.ObservationNorm` it clusters normalised states.
# Normalise both ``"observation"`` and ``("next", "observation")``: the fit
# clusters :math:`s` and the weights read :math:`s'`. A norm of one alone is
# refused at ``fit``.

stored = rb.storage[:]["observation"]  # the stored rows, without the buffer's transforms
norm = dict(loc=stored.mean(0), scale=stored.std(0).clamp_min(1e-6), standard_normal=True)  # z-scores


def dataset_with(*keys):
    out = small_dataset("hopper-medium", size=DATASET_SIZE, batch_size=256, progress=False)
    out.append_transform(ObservationNorm(**norm, in_keys=list(keys)))
    return out


half = dataset_with("observation")
half_fit = DUQTransform(n_clusters=N_CLUSTERS, seed=0)
try:
    half_fit.fit(half)
except ValueError as error:
    print(error)

normed = dataset_with("observation", ("next", "observation"))
duq_normed = DUQTransform(n_clusters=N_CLUSTERS, seed=0).fit(normed)
normed.append_transform(duq_normed)

######################################################################
# In an env, that DUQ goes after the same normalisation, of ``"observation"``
# (the env's name for both :math:`s` and :math:`s'`). It then weighs the
# states as its fit saw them. Put in front of it, it would weigh raw states
# among normalised centroids. DUQ records which transforms its fit went
# through, with an ObservationNorm's loc and scale, and warns once: of a
# norm missing in front of it, and of a norm of other statistics (an env's own
# ``init_stats`` on its rollouts, say). Give the env the loc and scale of the
# buffer's norm.
#
# These rollouts take random actions: the behaviour policy was trained on raw
# observations, and the normalised ones would mislead it.

after, before, other = (make_env("hopper", seed=0) for _ in range(3))
after.append_transform(ObservationNorm(**norm, in_keys=["observation"]))
after.append_transform(duq_normed.clone())
before.append_transform(duq_normed.clone())
before.append_transform(ObservationNorm(**norm, in_keys=["observation"]))
other.append_transform(ObservationNorm(**{**norm, "scale": 2 * norm["scale"]}, in_keys=["observation"]))
other.append_transform(duq_normed.clone())
with warnings.catch_warnings(record=True) as said:
    warnings.simplefilter("always")
    shaped_after = after.rollout(STEPS, break_when_any_done=False)
    quiet_after = len(said)
    shaped_before = before.rollout(STEPS, break_when_any_done=False)
    said_before = len(said) - quiet_after
    other.rollout(STEPS, break_when_any_done=False)
print("warnings behind the norm:", quiet_after)
for w in said[quiet_after:quiet_after + said_before]:
    print("in front of it:", w.message)
for w in said[quiet_after + said_before:]:
    print("behind a norm of twice the scale:", w.message)

######################################################################
# Behind the norm, each step is weighed by :math:`W` of its normalised
# :math:`s'`, in the units the fit clustered:

w_after = (shaped_after["next", "reward"] / shaped_after["next", "reward_original"]).squeeze(-1)
agree = float((w_after - duq_normed.weight(shaped_after["next", "observation"])).abs().max())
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
