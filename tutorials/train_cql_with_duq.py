r"""
Train CQL with and without DUQ
==============================

**Author**: the torchrl_duq maintainers

.. grid:: 2

    .. grid-item-card::  :octicon:`mortar-board;1em;` What you will learn

      * how to write an offline training loop from TorchRL parts:
        a :class:`~torchrl.data.TensorDictReplayBuffer`, :class:`~torchrl.objectives.CQLLoss`,
        :class:`~torchrl.objectives.SoftUpdate` and an evaluation env;
      * how DUQ enters that loop: as one transform on the buffer, nothing else;
      * how to report D4RL normalised scores.

    .. grid-item-card::  :octicon:`list-unordered;1em;` Prerequisites

      * :doc:`duq_in_five_minutes`.

DUQ changes nothing in the learner. It rewrites the reward of each sampled
transition, :math:`r_\text{DUQ} = r \cdot W(s')`, and the offline algorithm
trains on what it is given. So the comparison of the paper's Table 1, "CQL on
the original reward" against "CQL on the DUQ reward", is two runs of the
*same* loop over two replay buffers, one of which carries a fitted
:class:`~torchrl_duq.DUQTransform`.

The package has a ready-made trainer (:func:`torchrl_duq.train.train`, or
``torchrl-duq train --algo cql --duq``) with logging, checkpoints and
resumption. Here we write the loop out, the way TorchRL's
``sota-implementations`` do, so that every step is in view.
"""

######################################################################
# Settings: short by default, one knob for the full run
# -----------------------------------------------------
#
# By default the tutorial trains each agent for 2,000 gradient steps on a
# 50k-transition dataset: several minutes per agent on one CPU thread (the
# package's trainer's CQL speed per CPU, from its run files, is in
# results/README.md's budget table; no GPU timing has been made yet); far
# too short for a meaningful score, but
# enough to see the loop work.
# ``TORCHRL_DUQ_TUTORIAL_FULL=1`` (or ``FULL_RUN = True`` below) switches to
# the paper's budget: a 1M-transition dataset, 400 epochs of it (its
# Table 2), that is 1,562,500 gradient steps of 256 transitions, with the
# paper's 10 evaluation episodes every 10k steps (the interval is ours):
# days of CPU time per agent.
# ``TORCHRL_DUQ_TUTORIAL_FAST=1`` (what the test suite sets) shrinks
# everything to a smoke test.

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

FAST = os.environ.get("TORCHRL_DUQ_TUTORIAL_FAST", "0") == "1"
FULL_RUN = os.environ.get("TORCHRL_DUQ_TUTORIAL_FULL", "0") == "1"
OUT = Path(os.environ.get("TORCHRL_DUQ_TUTORIAL_OUT", "tutorial_figures"))
OUT.mkdir(parents=True, exist_ok=True)

if FULL_RUN:
    # the paper's 1024 regions; check the mean weight printed below (see
    # the clusters tutorial: with short episodes, many regions starve the reward)
    DATASET_SIZE, N_CLUSTERS, HIDDEN = 1_000_000, 1024, (256, 256)
    # 400 epochs (the paper's Table 2) of 1M transitions in batches of 256
    TOTAL_STEPS, EVAL_EVERY, EVAL_EPISODES, EVAL_MAX_STEPS = 400 * 1_000_000 // 256, 10_000, 10, 1000
elif FAST:
    DATASET_SIZE, N_CLUSTERS, HIDDEN = 10_000, 64, (64, 64)
    TOTAL_STEPS, EVAL_EVERY, EVAL_EPISODES, EVAL_MAX_STEPS = 100, 50, 1, 100
else:
    DATASET_SIZE, N_CLUSTERS, HIDDEN = 50_000, 256, (256, 256)
    TOTAL_STEPS, EVAL_EVERY, EVAL_EPISODES, EVAL_MAX_STEPS = 2_000, 500, 2, 1000

BATCH_SIZE = 256  # all of the paper's runs
GAMMA, TAU = 0.99, 0.005
ACTOR_LR, CRITIC_LR = 1e-4, 3e-4  # the paper's CQL learning rates (Section 5.2)
SEED = 0
device = torch.device("cuda" if torch.cuda.is_available() else "cpu")

######################################################################
# The data: two buffers over the same dataset
# -------------------------------------------
#
# :func:`~torchrl_duq.data.small_dataset` makes (once, then caches) a
# ``hopper-medium`` dataset by rolling out the committed behaviour policy and
# returns it as a :class:`~torchrl.data.TensorDictReplayBuffer` over the whole
# dataset. We load it twice: ``rb_original`` samples the rewards as they are,
# ``rb_duq`` gets a fitted :class:`~torchrl_duq.DUQTransform` appended.
# The paper's setting for CQL is a sigmoid range of ``(-10, 25)``.

from torchrl_duq import DUQTransform
from torchrl_duq.data import small_dataset


def make_buffer():
    return small_dataset("hopper-medium", size=DATASET_SIZE, batch_size=BATCH_SIZE, progress=False)


rb_original = make_buffer()
rb_duq = make_buffer()
duq = DUQTransform(n_clusters=N_CLUSTERS, sigmoid_range=(-10.0, 25.0), seed=SEED).fit(rb_duq)
rb_duq.append_transform(duq)
print(rb_duq.sample())

######################################################################
# Before training, check how much reward DUQ leaves: the mean weight over the
# dataset's states (``fit_summary()["state_weight_mean"]``). Near 1, DUQ
# changes little; near 0, it wipes out the reward almost everywhere, and the
# range or ``n_clusters`` needs another look (see :doc:`choosing_clusters_and_range`).

mean_weight = duq.fit_summary()["state_weight_mean"]
print(f"mean DUQ weight per dataset state: {mean_weight:.2f}")

######################################################################
# The evaluation env
# ------------------
#
# :func:`torchrl_duq.make_env` builds the Gymnasium ``Hopper-v5`` task as a
# TorchRL env with float32 observations. Its specs tell us the sizes of the
# networks and the action bounds. It holds no DUQ: the scores are returns of
# the original reward, the only ones comparable across the two runs.

from torchrl_duq import make_env, normalized_score

eval_env = make_env("hopper", seed=SEED, device=device)
action_spec = eval_env.action_spec
obs_dim = eval_env.observation_spec["observation"].shape[-1]
act_dim = action_spec.shape[-1]
print(eval_env)

######################################################################
# The agent: actor, critic, loss, target updates, optimisers
# ----------------------------------------------------------
#
# CQL is SAC with a conservative penalty on the critic. The actor is a
# tanh-squashed Gaussian (:class:`~torchrl.modules.ProbabilisticActor` with
# :class:`~torchrl.modules.TanhNormal`), the critic a
# :class:`~torchrl.modules.ValueOperator` over ``(observation, action)`` that
# :class:`~torchrl.objectives.CQLLoss` duplicates into the two Q networks of
# clipped double Q-learning. The loss keywords are d3rlpy's CQL defaults
# (the library the paper used): a conservative weight of 5 with a Lagrange
# threshold of 10, and a target without SAC's entropy term
# (``deterministic_backup=True``, d3rlpy's ``soft_q_backup=False``).
# TorchRL sums the penalty over the two Q networks where d3rlpy averages it,
# so d3rlpy's weight and threshold are halved here: ``min_q_weight=2.5`` and
# ``lagrange_thresh=5`` give each Q network d3rlpy's penalty. Two more pieces
# make it d3rlpy's CQL: :class:`~torchrl_duq.objectives.MeanTargetCQLLoss`
# (TorchRL's loss with the critic's target at the policy's mean action, where
# TorchRL samples it) and :class:`~torchrl_duq.objectives.ClampedLogStd`
# (d3rlpy's actor head: the log-std clamped to ``[-20, 2]``).
# :class:`~torchrl.objectives.SoftUpdate` keeps the target
# Q networks as a Polyak average of the live ones. ``deactivate_vmap=True``
# runs the two Q networks one after the other rather than through
# ``torch.vmap``: the same arithmetic, and on a CPU at these sizes faster
# (the package's trainer does the same).

from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SoftUpdate

from torchrl_duq.objectives import ClampedLogStd, MeanTargetCQLLoss


def make_cql():
    torch.manual_seed(SEED)  # both runs start from the same networks
    actor_net = nn.Sequential(
        MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=list(HIDDEN), activation_class=nn.ReLU),
        ClampedLogStd(-20.0, 2.0),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high, "tanh_loc": False},
    )
    qvalue = ValueOperator(
        MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=list(HIDDEN), activation_class=nn.ReLU),
        in_keys=["observation", "action"],
    )
    loss = MeanTargetCQLLoss(
        actor,
        qvalue,
        action_spec=action_spec,
        loss_function="l2",
        min_q_weight=2.5,
        with_lagrange=True,
        lagrange_thresh=5.0,
        num_random=10,
        temperature=1.0,
        deterministic_backup=True,
        deactivate_vmap=True,
    )
    loss.make_value_estimator(gamma=GAMMA)
    loss.to(device)
    optimizers = {
        "actor": torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=ACTOR_LR),
        "critic": torch.optim.Adam(loss.qvalue_network_params.flatten_keys().values(), lr=CRITIC_LR),
        "alpha": torch.optim.Adam([loss.log_alpha], lr=1e-4),
        "alpha_prime": torch.optim.Adam([loss.log_alpha_prime], lr=1e-4),
    }
    return loss, actor, optimizers, SoftUpdate(loss, tau=TAU)


loss_module, _, _, _ = make_cql()
print(loss_module)

######################################################################
# What the loss returns
# ---------------------
#
# A TorchRL loss takes a batch and returns a TensorDict of ``loss_*``
# entries (plus a few diagnostics such as ``alpha`` and ``entropy``). Each
# optimiser minimises its own entries, and one is left out:
# ``loss_actor_bc``, the behaviour-cloning loss that TorchRL's own offline
# CQL script trains the actor on for its first steps (``policy_eval_start``).
# d3rlpy, whose settings we follow, has no such warm-up, so the loop below
# sums the others (``LOSS_KEYS``), not every ``loss_*`` entry. The losses detach what each optimiser
# must not move (the actor's loss sees frozen Q networks, the Lagrange
# multiplier's loss a frozen CQL penalty), so their sum can be
# back-propagated once, as TorchRL's own offline CQL script does.

batch = rb_duq.sample().to(device)
loss_td = loss_module(batch)
print(loss_td)
print({key: round(value.item(), 3) for key, value in loss_td.items()})

######################################################################
# Evaluation in normalised score
# ------------------------------
#
# The paper reports the D4RL normalised score: 0 is a random policy's
# return, 100 an expert's. We roll the policy's mean action
# (``ExplorationType.DETERMINISTIC``) out for a few episodes.

from torchrl.envs.utils import ExplorationType, set_exploration_type


@torch.no_grad()
def evaluate(actor):
    returns = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(EVAL_EPISODES):
            rollout = eval_env.rollout(EVAL_MAX_STEPS, actor, break_when_any_done=True)
            returns.append(rollout["next", "reward"].sum().item())
    return float(normalized_score("hopper", returns).mean())


######################################################################
# The loop
# --------
#
# Sample, compute the loss, back-propagate, step every optimiser, update the
# target networks; evaluate every ``EVAL_EVERY`` steps. This is all there is
# to offline CQL, and the only difference between the two runs is which
# buffer ``rb.sample()`` is called on.

import tqdm

LOSS_KEYS = ("loss_actor", "loss_qvalue", "loss_cql", "loss_alpha", "loss_alpha_prime")


def train(rb, label):
    loss_module, actor, optimizers, target_updater = make_cql()
    # the same evaluation episodes for both runs (within a run, each evaluation goes on from the
    # env's last seed; torchrl_duq.train.evaluate, which the BCQ tutorial uses, starts every
    # evaluation from the same episodes instead)
    eval_env.set_seed(SEED)
    history = {"step": [0], "score": [evaluate(actor)], "loss_qvalue": [float("nan")]}
    q_losses = []
    pbar = tqdm.tqdm(range(1, TOTAL_STEPS + 1), desc=label, disable=FAST)
    for step in pbar:
        batch = rb.sample().to(device)
        loss_td = loss_module(batch)
        loss = sum(loss_td[key] for key in LOSS_KEYS)
        for optim in optimizers.values():
            optim.zero_grad()
        loss.backward()
        for optim in optimizers.values():
            optim.step()
        target_updater.step()
        q_losses.append(loss_td["loss_qvalue"].detach())

        if step % EVAL_EVERY == 0:
            score = evaluate(actor)
            history["step"].append(step)
            history["score"].append(score)
            history["loss_qvalue"].append(torch.stack(q_losses).mean().item())
            q_losses.clear()
            pbar.set_postfix(score=f"{score:.1f}")
            pbar.write(f"[{label}] step {step:>7}: normalised score {score:6.1f}, "
                       f"mean Q loss {history['loss_qvalue'][-1]:.3f}")
    return history


histories = {"original reward": train(rb_original, "CQL"), "DUQ reward": train(rb_duq, "CQL + DUQ")}

######################################################################
# Results
# -------
#
# The learning curves of both runs, with the score of the policy that
# collected the dataset for reference. At the default length the scores say
# little (the paper trains for 400 epochs, 1.56M steps, and averages two seeds); set
# ``FULL_RUN = True`` for the real comparison. Note that DUQ shrinks the
# rewards (a mean weight below 1), so the Q values, and with them the
# critic's loss, live on a smaller scale: compare the runs by score, not by
# loss. CQL's Lagrange threshold (``lagrange_thresh``) is in those Q units,
# so the same threshold is a looser constraint on the smaller DUQ values.

fig, (ax_score, ax_loss) = plt.subplots(1, 2, figsize=(10, 3.8))
for label, history in histories.items():
    ax_score.plot(history["step"], history["score"], marker="o", label=label)
    ax_loss.plot(history["step"], history["loss_qvalue"], marker="o", label=label)
behaviour = rb_original.metadata["normalized_score"]
ax_score.axhline(behaviour, color="grey", linestyle="--", label=f"behaviour policy ({behaviour:.1f})")
ax_score.set_xlabel("gradient step")
ax_score.set_ylabel("D4RL normalised score")
ax_score.set_title(f"CQL on hopper-medium ({DATASET_SIZE:,} transitions)")
ax_loss.set_xlabel("gradient step")
ax_loss.set_ylabel(f"Q loss (mean over {EVAL_EVERY} steps)")
ax_loss.set_title("critic loss")
for ax in (ax_score, ax_loss):
    ax.legend()
    ax.grid(alpha=0.3)
fig.tight_layout()
fig.savefig(OUT / "cql_learning_curves.png", dpi=120)

final = {label: history["score"][-1] for label, history in histories.items()}
print("final normalised scores:", {k: round(v, 1) for k, v in final.items()})

######################################################################
# Where to go next
# ----------------
#
# * ``torchrl-duq train --algo cql --dataset hopper-medium --duq`` runs the
#   full-size version of this loop with checkpoints, resumption and a results
#   file: on the 1M-transition ``hopper-medium`` (make it first with
#   ``torchrl-duq dataset make hopper-medium``), with 1024 clusters, 1M
#   gradient steps (256 epochs; the paper's CQL ran 400, ``--steps 1562500``)
#   and an evaluation every 10k unless ``--n-clusters``, ``--steps`` and
#   ``--eval-interval`` say otherwise. ``torchrl-duq report``
#   turns a folder of such runs into the paper's Table 1.
# * :doc:`choosing_clusters_and_range` explains how to pick ``n_clusters``
#   (which the paper tunes per task) and the sigmoid range.
