"""Networks, losses and optimisers of each algorithm, in the shape of TorchRL's ``sota-implementations``.

Each ``make_<algo>(config, action_spec, obs_dim)`` returns an :class:`Agent`: the
loss module, a deterministic evaluation policy, one optimiser per group of
parameters, the loss entries each optimiser minimises and the target updater.
Defaults follow d3rlpy 1.x (which the paper used; its version is not stated) and the
algorithms' papers; every loss keyword can be overridden through
:attr:`TrainConfig.loss_kwargs`. Where we know we differ from d3rlpy:

* every algorithm takes one step per batch: all losses from one forward pass, one
  backward, each optimiser stepped on the same parameters. d3rlpy updates in turn
  (temperature, multiplier, critic, then the actor through the updated critic; BCQ's
  VAE before its critic), each on the same batch in turn: ours lag one step (BCQ's
  target decodes with the VAE of before the step, CQL's critic weighs by the multiplier
  of before it, every actor learns through the critic of before it);
* SAC's and CQL's temperature loss is TorchRL's, ``-log_alpha * (log_pi + target_entropy)``;
  d3rlpy's is ``-alpha * (log_pi + target_entropy)``: the same sign and target, a gradient
  scaled by alpha, which Adam's step normalisation mostly cancels;
* SAC's actor maps the scale with TorchRL's biased softplus (no upper bound, a floor of
  0.01), where d3rlpy clamps the log-std to [-20, 2] (CQL's actor does): the SAC runs
  were made with it;
* later d3rlpy (2.x) changed CQL's penalty (per Q net, summed, with the threshold inside
  the weight) and steps the multiplier in the critic's loss: we follow 1.x.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import TensorSpec
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, TanhModule, TanhNormal, ValueOperator
from torchrl.objectives import IQLLoss, LossModule, SACLoss, SoftUpdate, TD3BCLoss

from torchrl_duq.objectives import BCQLoss, BCQPerturbation, BCQVAE, ClampedLogStd, MeanTargetCQLLoss, TanhMeanFixedStd
from torchrl_duq.train.config import TrainConfig
from torchrl_duq.train.preprocessing import RETURN_SCALE, STATE_NORM_EPS

__all__ = ["FACTORIES", "Agent", "make_agent", "make_bcq", "make_cql", "make_iql", "make_sac", "make_td3bc", "settings_for"]


@dataclass
class Agent:
    """What the training loop needs of an algorithm.

    Attributes:
        loss: the TorchRL loss module.
        policy: the evaluation policy, sharing the loss's parameters: deterministic under
            ``ExplorationType.DETERMINISTIC`` except BCQ's, which picks the best of
            decoded VAE samples (Fujimoto's select_action) and so draws random latents.
        optimizers: one optimiser per parameter group.
        loss_keys: for each optimiser, the ``loss_*`` entries whose sum it minimises.
        updater: the :class:`~torchrl.objectives.SoftUpdate` of the target networks.
        actor_every: the actor optimiser (and the target update) runs every this
            many steps (TD3+BC's policy delay); 1 elsewhere.
        critic_loss: with ``actor_every > 1``, the loss of the steps between: the
            critics' terms alone, without computing the actor's (which those steps do
            not minimise), and the TD errors under the loss's ``priority`` key, as
            ``loss`` writes them. None: such steps run ``loss`` and drop the actor's terms.
        settings: the algorithm's settings that are not :class:`TrainConfig` fields
            (the loss's keyword arguments, the temperature's learning rate...): run
            files record them, and a run resumes only under the same ones.

    Examples:
        >>> from torchrl_duq.envs import make_env
        >>> from torchrl_duq.train import TrainConfig, make_agent
        >>> agent = make_agent(TrainConfig(algo="cql", hidden=(16,)), make_env("hopper").action_spec, 11)
        >>> type(agent.loss).__name__, sorted(agent.optimizers), agent.actor_every
        ('MeanTargetCQLLoss', ['actor', 'alpha', 'alpha_prime', 'critic'], 1)
    """

    loss: LossModule
    policy: TensorDictModuleBase
    optimizers: dict[str, torch.optim.Optimizer]
    loss_keys: dict[str, tuple[str, ...]]
    updater: SoftUpdate
    actor_every: int = 1
    settings: dict = field(default_factory=dict)
    critic_loss: Callable[[TensorDictBase], TensorDictBase] | None = None


def _params(*groups) -> list[nn.Parameter]:
    out = []
    for group in groups:
        values = group.values(True, True) if hasattr(group, "values") else group
        out.extend(p for p in values if isinstance(p, nn.Parameter) and p.requires_grad)
    return out


def _adam(params, lr: float, cfg: TrainConfig) -> torch.optim.Adam:
    # Fused Adam: one kernel for all tensors, faster than the default per-tensor loop on CPU for
    # these networks (~3x in a probe not kept in a file; bench_train.py times the whole update,
    # of which it is a part); the same update rule.
    return torch.optim.Adam(params, lr=lr, fused=cfg.fast_kernels or None)


def _mlp(in_features: int, out_features: int, cfg: TrainConfig) -> MLP:
    return MLP(
        in_features=in_features,
        out_features=out_features,
        device=cfg.device,
        num_cells=list(cfg.hidden),
        activation_class=nn.ReLU,
        # In place: saves an allocation per layer; Linear's backward needs its input, not its output.
        activation_kwargs={"inplace": cfg.fast_kernels},
    )


def _settings(kwargs: dict, **more) -> dict:
    # what the run files record: the loss's arguments but the speed switch (the same arithmetic)
    return {**{k: v for k, v in kwargs.items() if k != "deactivate_vmap"}, **more}


def _no_vmap(cfg: TrainConfig) -> dict:
    # On CPU, looping over the two Q networks (addmm with a fused bias) beats vmap's
    # bmm + separate bias add: the same arithmetic (~1.2-1.5x on CQL in probes not kept in a
    # file; bench_train.py's "ours" includes it).
    return {"deactivate_vmap": cfg.fast_kernels}


def _qvalue(cfg: TrainConfig, obs_dim: int, act_dim: int) -> ValueOperator:
    return ValueOperator(_mlp(obs_dim + act_dim, 1, cfg), in_keys=["observation", "action"])


def _gaussian_actor(
    cfg: TrainConfig, spec: TensorSpec, obs_dim: int, out_dim: int, head: nn.Module, distribution_class, **distribution_kwargs
) -> ProbabilisticActor:
    # an MLP of out_dim outputs, a head mapping them to (loc, scale), and the distribution
    module = TensorDictModule(nn.Sequential(_mlp(obs_dim, out_dim, cfg), head), in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=distribution_class,
        distribution_kwargs=distribution_kwargs,
        return_log_prob=False,
    )


def _tanh_normal_actor(
    cfg: TrainConfig, spec: TensorSpec, obs_dim: int, log_std_range: tuple[float, float] | None = None
) -> ProbabilisticActor:
    # log_std_range: d3rlpy's head (the log-std clamped, then exponentiated); None: TorchRL's
    # examples' biased softplus, which the SAC runs were made with
    head = ClampedLogStd(*log_std_range) if log_std_range else NormalParamExtractor(scale_mapping="biased_softplus_1.0")
    return _gaussian_actor(
        cfg, spec, obs_dim, 2 * spec.shape[-1], head, TanhNormal, low=spec.space.low, high=spec.space.high, tanh_loc=False
    )


# d3rlpy's BCQ (n_action_samples=100) samples 100 VAE actions per state both for the
# target and for the evaluation action; Fujimoto's reference code uses 10 in the target.
BCQ_SAMPLES = 100
# d3rlpy's CQL: learning rate of the temperature and of the Lagrange multiplier, and its
# conservative weight and Lagrange threshold (halved for TorchRL's CQLLoss, see make_cql).
CQL_ALPHA_LR = 1e-4
D3RLPY_CQL_WEIGHT = 5.0
D3RLPY_CQL_THRESHOLD = 10.0
# d3rlpy's squashed Gaussian policy: log-std clamped to [-20, 2] (create_squashed_normal_policy)
D3RLPY_LOG_STD_RANGE = (-20.0, 2.0)
# d3rlpy's IQL actor (create_non_squashed_normal_policy(min_logstd=-5, max_logstd=2, use_std_parameter=True))
IQL_LOG_STD_RANGE = (-5.0, 2.0)


def make_cql(cfg: TrainConfig, spec: TensorSpec, obs_dim: int) -> Agent:
    """CQL (Kumar et al., 2020) with d3rlpy's defaults (the library the paper used).

    d3rlpy's conservative weight 5 with a Lagrange threshold of 10, 10 sampled actions
    per state, and a target without the entropy term (d3rlpy's ``soft_q_backup=False``,
    as in the CQL authors' MuJoCo runs). d3rlpy takes the target action at the
    policy's mean (:class:`~torchrl_duq.objectives.MeanTargetCQLLoss`), where TorchRL's
    :class:`~torchrl.objectives.CQLLoss` samples it, and d3rlpy's actor head clamps the
    log-std to ``[-20, 2]`` (:class:`~torchrl_duq.objectives.ClampedLogStd`).

    TorchRL's ``CQLLoss`` sums the penalty over the two Q nets, as the CQL authors' code
    does, where d3rlpy averages it: at d3rlpy's weight and threshold it would press each
    Q net twice as hard. ``min_q_weight=2.5`` with ``lagrange_thresh=5`` is d3rlpy's loss
    exactly: the critic's penalty is ``alpha' * (5 * mean_i(logsumexp_i - Q_i) - 10)``, and
    the multiplier's loss is half of d3rlpy's, which Adam steps the same.

    The penalty's logsumexp takes 30 actions per state (10 uniform, 10 from the policy at s,
    10 at s'), as TorchRL's loss and later d3rlpy 1.x do; an earlier d3rlpy took 20 (none at s'),
    about ``5 * log(1.5) ≈ 2`` less penalty against the threshold of 10. The paper does not
    say which d3rlpy it ran, so where α' falls can depend on it.
    """
    actor = _tanh_normal_actor(cfg, spec, obs_dim, D3RLPY_LOG_STD_RANGE)
    kwargs = dict(
        _no_vmap(cfg),
        loss_function="l2",
        min_q_weight=D3RLPY_CQL_WEIGHT / 2,
        with_lagrange=True,
        lagrange_thresh=D3RLPY_CQL_THRESHOLD / 2,
        num_random=10,
        temperature=1.0,
        deterministic_backup=True,
    )
    kwargs = {**kwargs, **cfg.loss_kwargs}
    loss = MeanTargetCQLLoss(actor, _qvalue(cfg, obs_dim, spec.shape[-1]), action_spec=spec, **kwargs)
    loss.make_value_estimator(gamma=cfg.gamma)
    actor_lr, critic_lr = cfg.lr()
    optimizers = {
        "actor": _adam(_params(loss.actor_network_params), actor_lr, cfg),
        "critic": _adam(_params(loss.qvalue_network_params), critic_lr, cfg),
        # d3rlpy's temperature and alpha learning rates.
        "alpha": _adam(_params([loss.log_alpha]), CQL_ALPHA_LR, cfg),
    }
    keys = {"actor": ("loss_actor",), "critic": ("loss_qvalue", "loss_cql"), "alpha": ("loss_alpha",)}
    if loss.with_lagrange:
        optimizers["alpha_prime"] = _adam(_params([loss.log_alpha_prime]), CQL_ALPHA_LR, cfg)
        keys["alpha_prime"] = ("loss_alpha_prime",)
    settings = _settings(
        kwargs, alpha_lr=CQL_ALPHA_LR, alpha_prime_lr=CQL_ALPHA_LR if loss.with_lagrange else None,
        target_action="mean" if loss.deterministic_backup and not loss.max_q_backup else "sample",
        actor_log_std_range=list(D3RLPY_LOG_STD_RANGE),
    )
    return Agent(loss, actor, optimizers, keys, SoftUpdate(loss, tau=cfg.tau), settings=settings)


def make_sac(cfg: TrainConfig, spec: TensorSpec, obs_dim: int) -> Agent:
    """SAC (Haarnoja et al., 2018) trained offline, as in the paper: no behaviour regularisation."""
    actor = _tanh_normal_actor(cfg, spec, obs_dim)
    kwargs = {**_no_vmap(cfg), "loss_function": "l2", "alpha_init": 1.0, **cfg.loss_kwargs}
    loss = SACLoss(actor, _qvalue(cfg, obs_dim, spec.shape[-1]), action_spec=spec, **kwargs)
    loss.make_value_estimator(gamma=cfg.gamma)
    actor_lr, critic_lr = cfg.lr()
    optimizers = {
        "actor": _adam(_params(loss.actor_network_params), actor_lr, cfg),
        "critic": _adam(_params(loss.qvalue_network_params), critic_lr, cfg),
        "alpha": _adam(_params([loss.log_alpha]), actor_lr, cfg),
    }
    keys = {"actor": ("loss_actor",), "critic": ("loss_qvalue",), "alpha": ("loss_alpha",)}
    settings = _settings(kwargs, alpha_lr="actor_lr")
    return Agent(loss, actor, optimizers, keys, SoftUpdate(loss, tau=cfg.tau), settings=settings)


def make_iql(cfg: TrainConfig, spec: TensorSpec, obs_dim: int) -> Agent:
    """IQL (Kostrikov et al., 2021) with the paper's MuJoCo values: expectile 0.7, temperature 3.

    The actor is d3rlpy's: a Gaussian whose mean is ``tanh`` of the network's output, with a
    state-independent log-std mapped into [-5, 2] by a sigmoid, starting at -1.5
    (:class:`~torchrl_duq.objectives.TanhMeanFixedStd`), unsquashed, so that the dataset
    actions' log-probability takes no ``atanh``. The IQL authors' actor clips a raw log-std
    that starts at 0 instead. The paper also scales MuJoCo rewards by
    1000 / (the dataset's episode-return range): the training loop does
    (:attr:`TrainConfig.reward_scale`), on the reward after DUQ's shaping. Its actor's
    learning rate follows a cosine decay over the paper's 1M steps; that is not applied here
    (over the grid's 50k steps it would lower the rate by 0.6% at most; the authors' later code
    decays over the run's own steps, to 0 at its end, which this reading of a truncated 1M-step
    run does not copy). The layers keep PyTorch's default initialisation, as d3rlpy's do, where
    the authors' code initialises them orthogonally with gain sqrt(2).
    """
    act_dim = spec.shape[-1]
    actor = _gaussian_actor(cfg, spec, obs_dim, act_dim, TanhMeanFixedStd(act_dim, *IQL_LOG_STD_RANGE), IndependentNormal)
    value = ValueOperator(_mlp(obs_dim, 1, cfg), in_keys=["observation"])
    kwargs = {**_no_vmap(cfg), "loss_function": "l2", "expectile": 0.7, "temperature": 3.0, **cfg.loss_kwargs}
    loss = IQLLoss(actor, _qvalue(cfg, obs_dim, spec.shape[-1]), value, **kwargs)
    loss.make_value_estimator(gamma=cfg.gamma)
    actor_lr, critic_lr = cfg.lr()
    optimizers = {
        "actor": _adam(_params(loss.actor_network_params), actor_lr, cfg),
        "critic": _adam(_params(loss.qvalue_network_params, loss.value_network_params), critic_lr, cfg),
    }
    keys = {"actor": ("loss_actor",), "critic": ("loss_qvalue", "loss_value")}
    settings = _settings(kwargs, actor="tanh-mean normal, state-independent log-std", actor_log_std_range=list(IQL_LOG_STD_RANGE))
    return Agent(loss, actor, optimizers, keys, SoftUpdate(loss, tau=cfg.tau), settings=settings)


def make_td3bc(cfg: TrainConfig, spec: TensorSpec, obs_dim: int) -> Agent:
    """TD3+BC (Fujimoto and Gu, 2021): alpha 2.5, policy noise 0.2 clipped at 0.5, actor every 2 steps.

    The paper also standardises states with the dataset's mean and standard deviation
    (+ 1e-3): the training loop does (:attr:`TrainConfig.state_norm`), in its batches and
    in the evaluation env, so this agent's networks read standardised states. The actor
    updates on steps 0, 2, 4, ... (TorchRL's own TD3+BC script's phase), the authors' code on
    the 2nd, 4th, ...: as many updates.
    """
    act_dim = spec.shape[-1]
    actor = TensorDictSequential(
        TensorDictModule(_mlp(obs_dim, act_dim, cfg), in_keys=["observation"], out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=["action"], spec=spec),
    )
    kwargs = {**_no_vmap(cfg), "loss_function": "l2", "alpha": 2.5, "policy_noise": 0.2, "noise_clip": 0.5, **cfg.loss_kwargs}
    loss = TD3BCLoss(actor, _qvalue(cfg, obs_dim, act_dim), action_spec=spec, **kwargs)
    loss.make_value_estimator(gamma=cfg.gamma)
    actor_lr, critic_lr = cfg.lr()
    optimizers = {
        "actor": _adam(_params(loss.actor_network_params), actor_lr, cfg),
        "critic": _adam(_params(loss.qvalue_network_params), critic_lr, cfg),
    }
    keys = {"actor": ("loss_actor",), "critic": ("loss_qvalue",)}

    def critic_loss(batch: TensorDictBase) -> TensorDictBase:
        # TorchRL's TD3+BC script on its delayed steps: qvalue_loss alone. The actor's loss
        # draws no random numbers, so leaving it out changes no later draw.
        value, metadata = loss.qvalue_loss(batch)
        batch.set(loss.tensor_keys.priority, metadata["td_error"].detach().max(0)[0])
        return TensorDict({"loss_qvalue": value})

    return Agent(
        loss, actor, optimizers, keys, SoftUpdate(loss, tau=cfg.tau), actor_every=2,
        settings=_settings(kwargs, actor_every=2), critic_loss=critic_loss,
    )


def make_bcq(cfg: TrainConfig, spec: TensorSpec, obs_dim: int) -> Agent:
    """BCQ (Fujimoto et al., 2019) with d3rlpy's defaults (the library the paper used).

    phi 0.05, lambda 0.75, VAE latent 2 x action size (both codes); 100 sampled actions in
    the target and for the evaluation action, and the VAE's hidden sizes from
    :attr:`TrainConfig.vae_hidden` (256x256, d3rlpy's default encoder). Fujimoto's reference
    code samples 10 actions in the target and uses a 750x750 VAE:
    ``loss_kwargs={"num_samples": 10}, vae_hidden=(750, 750)``; its actor and critic (and
    d3rlpy's BCQ reproduction script's) are 400x300, d3rlpy's class default and ours 256x256
    (``hidden``). The VAE clamps its log-std to [-4, 15] (Fujimoto's bounds, which d3rlpy's BCQ
    passes too) and squashes its decoder's output with tanh, as d3rlpy 1.x and Fujimoto's code
    do; d3rlpy 2.x's ``VAEDecoder`` returns it linear (its ``with_squash=True`` default skips the
    tanh), bounded by the perturbation's clip only. The batch is the paper's 256, where d3rlpy's
    and Fujimoto's default is 100.
    """
    act_dim = spec.shape[-1]
    kwargs = {**_no_vmap(cfg), "phi": 0.05, "lmbda": 0.75, "num_samples": BCQ_SAMPLES, **cfg.loss_kwargs}
    settings = _settings(kwargs, eval_samples=BCQ_SAMPLES, vae_lr="critic_lr")
    actor = TensorDictModule(
        BCQPerturbation(
            obs_dim, act_dim, phi=kwargs.pop("phi"), num_cells=cfg.hidden, action_spec=spec, inplace=cfg.fast_kernels
        ).to(cfg.device),
        in_keys=["observation", "action"],
        out_keys=["action"],
    )
    vae = BCQVAE(obs_dim, act_dim, num_cells=cfg.vae_hidden, action_spec=spec, inplace=cfg.fast_kernels).to(cfg.device)
    loss = BCQLoss(actor, _qvalue(cfg, obs_dim, act_dim), vae, action_spec=spec, **kwargs)
    loss.make_value_estimator(gamma=cfg.gamma)
    actor_lr, critic_lr = cfg.lr()
    optimizers = {
        "actor": _adam(_params(loss.actor_network_params), actor_lr, cfg),
        "critic": _adam(_params(loss.qvalue_network_params), critic_lr, cfg),
        "vae": _adam(_params(vae.parameters()), critic_lr, cfg),
    }
    keys = {"actor": ("loss_actor",), "critic": ("loss_qvalue",), "vae": ("loss_vae",)}
    policy = loss.make_policy(num_samples=BCQ_SAMPLES)
    return Agent(loss, policy, optimizers, keys, SoftUpdate(loss, tau=cfg.tau), settings=settings)


FACTORIES: dict[str, Callable[[TrainConfig, TensorSpec, int], Agent]] = {
    "cql": make_cql,
    "bcq": make_bcq,
    "sac": make_sac,
    "iql": make_iql,
    "td3bc": make_td3bc,
}


def settings_for(cfg: TrainConfig) -> dict:
    """The algorithm settings a run of ``cfg`` records (``loss_settings``), as its JSON gives them back.

    They do not depend on the environment's sizes: a tiny agent on the CPU gives them.

    Examples:
        >>> settings_for(TrainConfig(algo="cql"))["target_action"]
        'mean'
    """
    from torchrl.data import Bounded

    tiny = dataclasses.replace(cfg, device="cpu", hidden=(1,), vae_hidden=(1,))
    return json.loads(json.dumps(make_agent(tiny, Bounded(-1.0, 1.0, shape=(1,)), 1).settings))


def make_agent(cfg: TrainConfig, spec: TensorSpec, obs_dim: int) -> Agent:
    """The :class:`Agent` of ``cfg.algo``, its networks built on ``cfg.device``.

    The networks are made on the device before the loss takes their parameters
    (TorchRL's losses put their own tensors, e.g. CQL's temperature, beside them),
    and the optimisers after, so nothing is moved under a loss or an optimiser.

    The data preprocessing of the algorithm's paper (:attr:`TrainConfig.state_norm`,
    :attr:`TrainConfig.reward_scale`) is in ``settings`` but not in the networks:
    :func:`~torchrl_duq.train.train` applies it to the batches and the evaluation env; a
    loop of your own applies it with :mod:`torchrl_duq.train.preprocessing`.

    Examples:
        >>> from torchrl.data import Bounded
        >>> cfg = TrainConfig(algo="td3bc", hidden=(8,))
        >>> agent = make_agent(cfg, Bounded(-1.0, 1.0, shape=(2,)), obs_dim=3)
        >>> sorted(agent.optimizers), agent.actor_every
        (['actor', 'critic'], 2)
    """
    agent = FACTORIES[cfg.algo](cfg, spec.to(cfg.device), obs_dim)
    # the data preprocessing the training loop fits and applies (train/preprocessing.py); an
    # agent trained by other code gets it only where that code applies it
    if cfg.uses("state_norm"):
        agent.settings["state_norm"] = {"eps": STATE_NORM_EPS}
    if cfg.uses("reward_scale"):
        agent.settings["reward_scale"] = {"multiplier": RETURN_SCALE}
    return agent
