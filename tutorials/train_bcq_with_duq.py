r"""
Train BCQ with DUQ
==================

**Author**: the torchrl_duq maintainers

.. grid:: 2

    .. grid-item-card::  :octicon:`mortar-board;1em;` What you will learn

      * how BCQ's three networks (a generative model of the behaviour policy, a
        perturbation actor and two Q networks) make one TorchRL loss,
        :class:`~torchrl_duq.BCQLoss`, with its own optimiser per network;
      * how BCQ acts: the best, by :math:`Q_1`, of a few perturbed actions drawn
        from the behaviour model (:meth:`~torchrl_duq.BCQLoss.make_policy`);
      * what DUQ changes in BCQ, and what it cannot change.

    .. grid-item-card::  :octicon:`list-unordered;1em;` Prerequisites

      * :doc:`train_cql_with_duq` (an offline loop written out with TorchRL parts).

BCQ (Fujimoto, Meger and Precup, 2019) is one of the paper's three algorithms.
It keeps the learnt policy near the data by acting only with actions that a
conditional VAE of the dataset's actions proposes, each nudged by a small
perturbation network; the critic's target takes the best of such actions at
the next state. ``torchrl_duq`` provides it as a TorchRL
:class:`~torchrl.objectives.LossModule`: a TensorDict in, ``loss_*`` entries
out, target networks through :class:`~torchrl.objectives.SoftUpdate`, so it
goes into the same loop as TorchRL's own losses, and DUQ into it as one
transform on the buffer.
"""

######################################################################
# Settings
# --------
#
# By default each agent trains for 2,000 gradient steps on a 50k-transition
# ``hopper-medium`` dataset, with Fujimoto's 10 sampled actions in the
# critic's target and 100 when acting: about 9 minutes per agent on our 2-core
# machine beside two other trainers, enough to see the loop work, not to
# compare scores.
# ``TORCHRL_DUQ_TUTORIAL_FULL=1`` (or ``FULL_RUN = True``) switches to the
# paper's budget (1M transitions, 400 epochs) with d3rlpy's 100 sampled
# actions in the target, as the package's trainer has them; days of CPU time.
# ``TORCHRL_DUQ_TUTORIAL_FAST=1`` (what the test suite sets) shrinks
# everything to a smoke test.

import math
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
    DATASET_SIZE, N_CLUSTERS, HIDDEN, NUM_SAMPLES = 1_000_000, 1024, (256, 256), 100
    TOTAL_STEPS, EVAL_EVERY, EVAL_EPISODES, EVAL_MAX_STEPS = 400 * 1_000_000 // 256, 10_000, 10, 1000
elif FAST:
    DATASET_SIZE, N_CLUSTERS, HIDDEN, NUM_SAMPLES = 10_000, 64, (64, 64), 5
    TOTAL_STEPS, EVAL_EVERY, EVAL_EPISODES, EVAL_MAX_STEPS = 60, 30, 1, 100
else:
    DATASET_SIZE, N_CLUSTERS, HIDDEN, NUM_SAMPLES = 50_000, 256, (256, 256), 10
    TOTAL_STEPS, EVAL_EVERY, EVAL_EPISODES, EVAL_MAX_STEPS = 2_000, 500, 2, 1000

EVAL_SAMPLES = 100  # candidate actions per state when acting (Fujimoto's and d3rlpy's)
BATCH_SIZE = 256  # the paper's
# the paper's 1e-3 for BCQ's actor and critic (Section 5.2); the VAE's too, as in Fujimoto's code and d3rlpy
GAMMA, TAU, LR = 0.99, 0.005, 1e-3
SEED = 0
device = torch.device("cuda" if torch.cuda.is_available() else "cpu")

######################################################################
# The data
# --------
#
# The same two buffers over one dataset as in the CQL tutorial (the dataset is
# made once and cached): ``rb_duq`` carries a fitted
# :class:`~torchrl_duq.DUQTransform`, ``rb_original`` does not.

from torchrl_duq import DUQTransform
from torchrl_duq.data import small_dataset


def make_buffer():
    return small_dataset("hopper-medium", size=DATASET_SIZE, batch_size=BATCH_SIZE, progress=False)


rb_original = make_buffer()
rb_duq = make_buffer()
duq = DUQTransform(n_clusters=N_CLUSTERS, sigmoid_range=(-10.0, 25.0), seed=SEED).fit(rb_duq)
rb_duq.append_transform(duq)
print(f"mean DUQ weight per dataset state: {duq.fit_summary()['state_weight_mean']:.2f}")

######################################################################
# The three networks and the loss
# -------------------------------
#
# - :class:`~torchrl_duq.objectives.BCQVAE`, the conditional VAE
#   :math:`G_\omega(s)`: it encodes a state-action pair to a latent and decodes
#   a state and a latent to an action inside the action bounds, so that
#   decoding a latent drawn near 0 proposes an action the dataset might hold
#   at that state;
# - :class:`~torchrl_duq.objectives.BCQPerturbation`, the actor
#   :math:`\xi_\phi(s, a)`: it moves a proposed action by at most
#   :math:`\Phi = 0.05` of the action range's half-width, wrapped in a
#   :class:`~tensordict.nn.TensorDictModule` that reads and writes
#   ``"action"``;
# - a Q network, a :class:`~torchrl.modules.ValueOperator` over
#   ``(observation, action)``, which the loss copies into two.
#
# The loss regresses both Q networks on
#
# .. math::
#     y = r + \gamma (1 - d) \max_{a_i}\big[\lambda \min_j Q'_j(s', a_i) + (1 - \lambda) \max_j Q'_j(s', a_i)\big],
#     \quad a_i = \xi'_\phi(s', G_\omega(s')),
#
# with ``num_samples`` actions :math:`a_i` per next state, :math:`\lambda = 0.75`
# and :math:`d` the ``("next", "terminated")`` flag (an episode cut by the time
# limit bootstraps), the primes marking the target networks. The actor
# maximises :math:`Q_1(s, \xi_\phi(s, G_\omega(s)))`; the VAE minimises its
# squared reconstruction error plus 0.5 times its KL divergence to
# :math:`\mathcal{N}(0, 1)`, each averaged over its dimensions (as in
# Fujimoto's code). The networks are built with the env's action spec,
# whose bounds they clip to.

from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import SoftUpdate

from torchrl_duq import BCQLoss, make_env, normalized_score
from torchrl_duq.objectives import BCQPerturbation, BCQVAE

eval_env = make_env("hopper", seed=SEED, device=device)
action_spec = eval_env.action_spec
obs_dim = eval_env.observation_spec["observation"].shape[-1]
act_dim = action_spec.shape[-1]


def make_bcq():
    torch.manual_seed(SEED)  # both runs start from the same networks
    actor = TensorDictModule(
        BCQPerturbation(obs_dim, act_dim, phi=0.05, num_cells=HIDDEN, action_spec=action_spec),
        in_keys=["observation", "action"],
        out_keys=["action"],
    )
    qvalue = ValueOperator(
        MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=list(HIDDEN), activation_class=nn.ReLU),
        in_keys=["observation", "action"],
    )
    vae = BCQVAE(obs_dim, act_dim, num_cells=HIDDEN, action_spec=action_spec)
    # deactivate_vmap: the two Q networks one after the other, which at these sizes on a CPU is faster than vmap
    loss = BCQLoss(actor, qvalue, vae, action_spec=action_spec, lmbda=0.75, num_samples=NUM_SAMPLES,
                   deactivate_vmap=True)
    loss.make_value_estimator(gamma=GAMMA)
    loss.to(device)
    # the actor's parameters include its action bounds, buffers that are not trained: left out
    actor_params = [p for p in loss.actor_network_params.flatten_keys().values() if p.requires_grad]
    optimizers = {
        "actor": torch.optim.Adam(actor_params, lr=LR),
        "critic": torch.optim.Adam(loss.qvalue_network_params.flatten_keys().values(), lr=LR),
        "vae": torch.optim.Adam(loss.vae_network.parameters(), lr=LR),
    }
    return loss, optimizers, SoftUpdate(loss, tau=TAU)


loss_module, _, _ = make_bcq()
print(loss_module)

######################################################################
# What the loss returns
# ---------------------
#
# Three losses, one per optimiser, and diagnostics: the VAE's two terms, the
# mean prediction and target of the Q networks. The losses touch disjoint
# parameters (the actor's loss sees frozen Q networks and detached VAE
# actions), so their sum is back-propagated once. All three gradients are then
# taken at the step's starting parameters, where Fujimoto's code and d3rlpy
# update the VAE, then the critic, then the actor, each after the one before:
# a lag of one step at a learning rate of 1e-3 (the package's trainer does as
# this loop does). The loss also writes each transition's TD error into the
# batch (``"td_error"``), where a prioritised buffer reads its priorities.

batch = rb_duq.sample().to(device)
loss_td = loss_module(batch)
print(loss_td)
print({key: round(value.item(), 4) for key, value in loss_td.items()})
print("VAE loss = reconstruction + 0.5 * KL:",
      math.isclose(loss_td["loss_vae"].item(), (loss_td["vae_recon"] + 0.5 * loss_td["vae_kl"]).item(), rel_tol=1e-5))
print("TD errors in the batch:", batch["td_error"].shape)

######################################################################
# How BCQ acts
# ------------
#
# :meth:`~torchrl_duq.BCQLoss.make_policy` returns a TensorDict module that
# decodes ``EVAL_SAMPLES`` VAE actions per state, perturbs them with the actor
# and takes the one of the highest :math:`Q_1`. It reads the loss's live
# parameters at every call, so one policy serves the whole run. Its candidates
# are random draws: :func:`torchrl_duq.train.evaluate` seeds them (and the
# env) on a fork of torch's generator, so that every evaluation starts its
# episodes from the same seeds and the training's own draws go on as if there
# had been none.

from torchrl_duq.train import evaluate

policy = loss_module.make_policy(num_samples=EVAL_SAMPLES)
acted = policy(eval_env.reset())
print("action:", acted["action"], "inside the bounds:",
      bool(((acted["action"] >= action_spec.space.low) & (acted["action"] <= action_spec.space.high)).all()))


def score(policy):
    returns = evaluate(policy, eval_env, episodes=EVAL_EPISODES, max_steps=EVAL_MAX_STEPS, seed=SEED)
    return float(normalized_score("hopper", returns).mean())


######################################################################
# The loop
# --------
#
# Sample, one backward pass through the sum of the three losses, three
# optimiser steps, the target update; evaluate every ``EVAL_EVERY`` steps. As
# for CQL, the two runs differ only in the buffer they sample.

import tqdm

LOSS_KEYS = ("loss_actor", "loss_qvalue", "loss_vae")


def train(rb, label):
    """The run's evaluation history, and its trained loss (its networks)."""
    loss_module, optimizers, target_updater = make_bcq()
    policy = loss_module.make_policy(num_samples=EVAL_SAMPLES)
    history = {"step": [0], "score": [score(policy)], "loss_qvalue": [float("nan")], "vae_recon": [float("nan")]}
    sums = {"loss_qvalue": 0.0, "vae_recon": 0.0}
    pbar = tqdm.tqdm(range(1, TOTAL_STEPS + 1), desc=label, disable=FAST)
    for step in pbar:
        loss_td = loss_module(rb.sample().to(device))
        for optim in optimizers.values():
            optim.zero_grad()
        sum(loss_td[key] for key in LOSS_KEYS).backward()
        for optim in optimizers.values():
            optim.step()
        target_updater.step()
        for key in sums:
            sums[key] += loss_td[key].item()

        if step % EVAL_EVERY == 0:
            history["step"].append(step)
            history["score"].append(score(policy))
            for key in sums:
                history[key].append(sums[key] / EVAL_EVERY)
                sums[key] = 0.0
            pbar.write(f"[{label}] step {step:>7}: normalised score {history['score'][-1]:6.1f}, "
                       f"mean Q loss {history['loss_qvalue'][-1]:.3f}")
    return history, loss_module


runs = {"original reward": train(rb_original, "BCQ"), "DUQ reward": train(rb_duq, "BCQ + DUQ")}
histories = {label: history for label, (history, _) in runs.items()}

######################################################################
# What DUQ changed
# ----------------
#
# DUQ rewrites the reward, and in BCQ only the critic's target reads it: the
# actor follows the critic, so both change. The VAE models the dataset's
# actions and never sees a reward. Both runs start from the same networks and
# draw the same batches and the same random latents (torch's generator is
# seeded alike and the evaluations do not touch it), so the VAE trains exactly
# alike in both: its reconstruction error is the same number, step for step,
# while the critics, regressed on other targets, part.

same_vae = histories["original reward"]["vae_recon"][1:] == histories["DUQ reward"]["vae_recon"][1:]
print("the VAE trained alike in both runs:", same_vae)

fig, (ax_score, ax_loss, ax_vae) = plt.subplots(1, 3, figsize=(14, 3.8))
for label, history in histories.items():
    ax_score.plot(history["step"], history["score"], marker="o", label=label)
    ax_loss.plot(history["step"], history["loss_qvalue"], marker="o", label=label)
    ax_vae.plot(history["step"], history["vae_recon"], marker="o", label=label,
                linestyle="--" if label == "DUQ reward" else "-")
behaviour = rb_original.metadata["normalized_score"]
ax_score.axhline(behaviour, color="grey", linestyle="--", label=f"behaviour policy ({behaviour:.1f})")
ax_score.set_ylabel("D4RL normalised score")
ax_score.set_title(f"BCQ on hopper-medium ({DATASET_SIZE:,} transitions)")
ax_loss.set_ylabel(f"Q loss (mean over {EVAL_EVERY} steps)")
ax_loss.set_title("critic loss")
ax_vae.set_ylabel(f"VAE reconstruction error (mean over {EVAL_EVERY} steps)")
ax_vae.set_title("behaviour model: the same in both runs")
for ax in (ax_score, ax_loss, ax_vae):
    ax.set_xlabel("gradient step")
    ax.legend()
    ax.grid(alpha=0.3)
fig.tight_layout()
fig.savefig(OUT / "bcq_learning_curves.png", dpi=120)

final = {label: history["score"][-1] for label, history in histories.items()}
print("final normalised scores:", {k: round(v, 1) for k, v in final.items()})

######################################################################
# Where to go next
# ----------------
#
# * ``torchrl-duq train --algo bcq --dataset hopper-medium --duq --steps 1562500``
#   trains this BCQ for the paper's 400 epochs, with checkpoints, resumption and
#   a results file, on the 1M-transition ``hopper-medium`` (make it first with
#   ``torchrl-duq dataset make hopper-medium``), with d3rlpy's 100 sampled actions
#   in the target (``--loss-kwargs '{"num_samples": 10}'`` gives Fujimoto's 10).
#   ``torchrl_duq.train.make_agent`` builds its networks, loss and optimisers for
#   a loop of your own.
# * The results page (``results/README.md``) has BCQ's row of the paper's
#   Table 1 on our datasets.
