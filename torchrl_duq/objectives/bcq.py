"""Batch-Constrained deep Q-learning (BCQ) for continuous actions, as a TorchRL loss."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey, unravel_key
from torch import nn

from torchrl.data.tensor_specs import Bounded, Composite, TensorSpec
from torchrl.modules import MLP
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import (
    ValueEstimators,
    _cache_values,
    _vmap_func,
    dispatch_value_estimator,
    distance_loss,
)
from torchrl.objectives.value import ValueEstimatorBase

__all__ = ["BCQLoss", "BCQPerturbation", "BCQPolicy", "BCQVAE"]


def _bounds(action_spec: TensorSpec | None, bounds, action_key: NestedKey = "action", fix: str = ""):
    """Low and high action bounds from a spec or a ``(low, high)`` pair."""
    if (action_spec is None) == (bounds is None):
        raise ValueError(
            f"BCQ needs exactly one of 'action_spec' and 'bounds'; got action_spec={action_spec} "
            f"and bounds={bounds}."
        )
    if action_spec is not None:
        if isinstance(action_spec, Composite):
            if unravel_key(action_key) not in action_spec.keys(True, True):
                raise KeyError(
                    f"BCQ reads the bounds of {action_key!r} in the Composite action_spec, which holds "
                    f"{', '.join(sorted(map(str, action_spec.keys(True, True))))}: pass the action's own Bounded spec "
                    f"(action_spec=spec[key]){fix}."
                )
            action_spec = action_spec[action_key]
        if not isinstance(action_spec, Bounded):
            raise ValueError(f"BCQ needs a Bounded action spec, got {type(action_spec).__name__}.")
        if len(action_spec.shape) > 1:
            raise ValueError(
                f"BCQ got an action spec of shape {tuple(action_spec.shape)}, a batched env's: pass the bounds "
                "of one action, the env's action_spec_unbatched."
            )
        low, high = action_spec.space.low, action_spec.space.high
    else:
        low, high = bounds
    low = torch.as_tensor(low, dtype=torch.float32)
    high = torch.as_tensor(high, dtype=torch.float32)
    if (low > high).any():
        raise ValueError(f"BCQ got a low action bound above the high one: low={low}, high={high}.")
    return low, high


_NAME_THE_ACTION = ", or name the action's key in it with loss.set_keys(action=key)"


def _module_bounds(modules) -> list[tuple[nn.Module, tuple[torch.Tensor, torch.Tensor]]]:
    """Each BCQ module (perturbation, VAE) among ``modules`` with the ``(low, high)`` it clips to."""
    found = []
    for module in modules:
        for sub in module.modules():
            if isinstance(sub, BCQPerturbation):
                found.append((sub, (sub.action_low, sub.action_high)))
            elif isinstance(sub, BCQVAE):
                found.append((sub, (sub.action_center - sub.action_scale, sub.action_center + sub.action_scale)))
    return found


def _module_bounds_or_default(action_spec, bounds, action_dim: int):
    """A BCQ module's ``(low, high)``: from ``action_spec`` or ``bounds`` (one of them), else ``(-1, 1)``."""
    if action_spec is None and bounds is None:
        bounds = (-1.0, 1.0)
    low, high = _bounds(action_spec, bounds)
    if low.numel() not in (1, action_dim) or high.numel() not in (1, action_dim):
        raise ValueError(
            f"The action bounds have {low.numel()} and {high.numel()} values for an action of {action_dim}: "
            "give one bound for all dimensions or one per dimension (the env's action spec)."
        )
    return low.reshape(-1).expand(action_dim), high.reshape(-1).expand(action_dim)


def _check_module_bounds(found, low: torch.Tensor, high: torch.Tensor) -> None:
    """The loss's bounds must be the ones its BCQ modules (:func:`_module_bounds`) clip to (they do the clipping)."""
    for sub, mine in found:
        if any(b.numel() not in (1, m.numel()) for m, b in zip(mine, (low, high))):
            raise ValueError(
                f"BCQLoss has action bounds of {low.numel()} values but its {type(sub).__name__} acts in "
                f"{mine[0].numel()} dimensions: give the loss the spec (or bounds) of the modules' action."
            )
        if not all(torch.allclose(m, b.reshape(-1).expand_as(m)) for m, b in zip(mine, (low, high))):
            raise ValueError(
                f"BCQLoss has action bounds ({low.tolist()}, {high.tolist()}) but its "
                f"{type(sub).__name__} was built with ({mine[0].tolist()}, {mine[1].tolist()}), and it is the "
                f"modules that clip actions; build {type(sub).__name__} with the action spec (action_spec=) "
                "or its bounds=(low, high)."
            )


class BCQVAE(nn.Module):
    r"""The conditional VAE of BCQ, a generative model of the behaviour policy.

    The encoder maps a state-action pair to a diagonal Gaussian over a latent
    :math:`z`; the decoder maps a state and a latent to an action squashed into
    the action bounds. At action selection the latent is drawn from
    :math:`\mathcal{N}(0, 1)` clipped to :math:`[-0.5, 0.5]`, as in Fujimoto et al. (2019).

    Args:
        observation_dim (int): state size.
        action_dim (int): action size.

    Keyword Args:
        latent_dim (int, optional): latent size. Default: ``2 * action_dim``.
        num_cells (sequence of int, optional): hidden sizes of both the encoder
            and the decoder. Default: ``(750, 750)`` (Fujimoto et al.; d3rlpy uses
            ``(256, 256)``).
        bounds (tuple of float or Tensor, optional): action bounds ``(low, high)``.
            Exclusive with ``action_spec``. Default: ``(-1.0, 1.0)``.
        action_spec (TensorSpec, optional): a bounded action spec (an env's
            ``action_spec``), whose bounds are taken. Exclusive with ``bounds``.
        inplace (bool, optional): ReLUs in place (one allocation less per layer; the same
            arithmetic, as Linear's backward needs its input, not its output). Default: ``True``.

    Examples:
        >>> vae = BCQVAE(3, 2, num_cells=(8,))
        >>> recon, mean, std = vae(torch.zeros(5, 3), torch.zeros(5, 2))
        >>> recon.shape, mean.shape
        (torch.Size([5, 2]), torch.Size([5, 4]))
        >>> bool(vae.decode(torch.zeros(5, 3)).abs().max() <= 1)
        True
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        *,
        latent_dim: int | None = None,
        num_cells: Sequence[int] = (750, 750),
        bounds=None,
        action_spec: TensorSpec | None = None,
        inplace: bool = True,
    ) -> None:
        super().__init__()
        self.latent_dim = int(latent_dim or 2 * action_dim)
        self.encoder = MLP(
            in_features=observation_dim + action_dim,
            out_features=2 * self.latent_dim,
            num_cells=list(num_cells),
            activation_class=nn.ReLU,
            activation_kwargs={"inplace": inplace},
        )
        self.decoder = MLP(
            in_features=observation_dim + self.latent_dim,
            out_features=action_dim,
            num_cells=list(num_cells),
            activation_class=nn.ReLU,
            activation_kwargs={"inplace": inplace},
        )
        low, high = _module_bounds_or_default(action_spec, bounds, action_dim)
        self.register_buffer("action_center", (high + low) / 2)
        self.register_buffer("action_scale", (high - low) / 2)

    def forward(self, observation: torch.Tensor, action: torch.Tensor):
        """Encodes then decodes; returns ``(reconstruction, mean, std)``."""
        mean, log_std = self.encoder(torch.cat([observation, action], -1)).chunk(2, -1)
        # The bounds of Fujimoto's reference code, which keep the KL term finite.
        std = log_std.clamp(-4, 15).exp()
        z = mean + std * torch.randn_like(std)
        return self.decode(observation, z), mean, std

    def decode(self, observation: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        """Decodes an action; draws a clipped standard-normal latent when ``z`` is None."""
        if z is None:
            z = torch.randn(
                *observation.shape[:-1], self.latent_dim, device=observation.device, dtype=observation.dtype
            ).clamp(-0.5, 0.5)
        out = self.decoder(torch.cat([observation, z], -1))
        return self.action_center + self.action_scale * torch.tanh(out)


class BCQPerturbation(nn.Module):
    r"""The perturbation actor of BCQ.

    .. math::
        \xi_\phi(s, a) = \mathrm{clip}\big(a + \Phi \cdot \mathrm{scale} \cdot \tanh f(s, a),\ \mathrm{low},\ \mathrm{high}\big)

    so that the output is within :math:`\Phi` (times the half-width of the action
    range) of the input action and inside the action bounds.

    Args:
        observation_dim (int): state size.
        action_dim (int): action size.

    Keyword Args:
        phi (float, optional): the largest perturbation, relative to the half-width
            of the action range. Default: ``0.05``.
        num_cells (sequence of int, optional): hidden sizes. Default: ``(256, 256)``.
        bounds (tuple of float or Tensor, optional): action bounds ``(low, high)``.
            Exclusive with ``action_spec``. Default: ``(-1.0, 1.0)``.
        action_spec (TensorSpec, optional): a bounded action spec (an env's
            ``action_spec``), whose bounds are taken. Exclusive with ``bounds``.
        inplace (bool, optional): ReLUs in place (one allocation less per layer; the same
            arithmetic, as Linear's backward needs its input, not its output). Default: ``True``.

    Examples:
        >>> actor = BCQPerturbation(3, 2, phi=0.05, num_cells=(8,))
        >>> a = torch.zeros(4, 2)
        >>> bool(((actor(torch.randn(4, 3), a) - a).abs() <= 0.05).all())
        True
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        *,
        phi: float = 0.05,
        num_cells: Sequence[int] = (256, 256),
        bounds=None,
        action_spec: TensorSpec | None = None,
        inplace: bool = True,
    ) -> None:
        super().__init__()
        self.phi = float(phi)
        self.net = MLP(
            in_features=observation_dim + action_dim,
            out_features=action_dim,
            num_cells=list(num_cells),
            activation_class=nn.ReLU,
            activation_kwargs={"inplace": inplace},
        )
        low, high = _module_bounds_or_default(action_spec, bounds, action_dim)
        self.register_buffer("action_low", low.clone())
        self.register_buffer("action_high", high.clone())

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        scale = (self.action_high - self.action_low) / 2
        delta = self.phi * scale * torch.tanh(self.net(torch.cat([observation, action], -1)))
        return torch.maximum(torch.minimum(action + delta, self.action_high), self.action_low)


class BCQLoss(LossModule):
    r"""The BCQ loss for continuous actions (Fujimoto, Meger and Precup, 2019).

    `"Off-Policy Deep Reinforcement Learning without Exploration" <https://arxiv.org/abs/1812.02900>`_.
    Three losses are computed from one batch:

    - ``loss_vae``: the squared reconstruction error of the conditional VAE plus
      ``kl_weight`` (0.5) times its KL divergence to :math:`\mathcal{N}(0, 1)`, each
      averaged over its dimensions (as in Fujimoto's code);
    - ``loss_qvalue``: the regression of both Q networks on the soft clipped
      double-Q target, maximised over ``num_samples`` perturbed VAE actions of
      the next state,

      .. math::
          y = r + \gamma (1 - d) \max_{a_i}\big[\lambda \min_j Q'_j(s', a_i) + (1 - \lambda) \max_j Q'_j(s', a_i)\big],
          \quad a_i = \xi'_\phi(s', G_\omega(s'));

    - ``loss_actor``: :math:`-Q_1(s, \xi_\phi(s, a))` for VAE actions :math:`a`
      (detached, so that the actor loss does not train the VAE).

    The three losses touch disjoint parameters, so their sum can be back-propagated
    at once. Target actor and Q parameters are updated with
    :class:`~torchrl.objectives.SoftUpdate` (Fujimoto's :math:`\tau = 0.005`).

    Args:
        actor_network (TensorDictModule): the perturbation actor, e.g. a
            :class:`BCQPerturbation` reading ``[observation, action]`` and
            writing ``action``.
        qvalue_network (TensorDictModule): a Q network reading
            ``[observation, action]`` and writing ``"state_action_value"``;
            copied ``num_qvalue_nets`` times. Both networks read the loss's
            ``tensor_keys.observation`` and ``.action`` (rename them with
            :meth:`set_keys`); the first call names a module keyed otherwise.
        vae_network (BCQVAE): the behaviour model; any module with
            ``forward(observation, action) -> (reconstruction, mean, std)`` and
            ``decode(observation) -> action`` fits.

    Keyword Args:
        action_spec (TensorSpec, optional): a bounded action spec, or a
            ``Composite`` holding one (an env's ``full_action_spec``), read at
            ``tensor_keys.action`` as :meth:`set_keys` leaves it: a Composite
            without that key, or whose bounds there are not the modules', is
            refused at the first forward. Exclusive with ``bounds``.
        bounds (tuple, optional): ``(low, high)`` action bounds. Exclusive with
            ``action_spec``. Default (neither): the bounds the actor's and VAE's BCQ modules
            were built with, which must agree; they do the clipping.
        num_qvalue_nets (int, optional): number of Q networks. Default: ``2``.
        lmbda (float, optional): weight of the minimum in the soft clipped
            double-Q target (Fujimoto's :math:`\lambda`, not TD(:math:`\lambda`)'s, which BCQ's
            TD(0) target does not use). Default: ``0.75``.
        num_samples (int, optional): VAE actions sampled per next state for the
            target (and per state by :meth:`make_policy`). Default: ``10``
            (Fujimoto et al.; d3rlpy uses 100).
        kl_weight (float, optional): weight of the KL term of ``loss_vae``.
            Default: ``0.5``.
        loss_function (str, optional): distance of the Q regression,
            ``"l2"``, ``"l1"`` or ``"smooth_l1"``. Default: ``"l2"``.
        gamma: refused, as TorchRL's losses refuse it: set the discount with
            :meth:`make_value_estimator` (``loss.make_value_estimator(gamma=0.99)``).
        delay_actor (bool, optional): keep target actor parameters. Default: ``True``.
        delay_qvalue (bool, optional): keep target Q parameters. Default: ``True``.
        deactivate_vmap (bool, optional): loop over the Q networks instead of
            ``vmap``-ing them (faster on CPU). Default: ``False``.
        reduction (str, optional): ``"mean"``, ``"sum"`` or ``"none"`` (per-sample
            losses, and diagnostics, in an output of the batch's shape), as in TorchRL's
            losses. Default: ``"mean"``.
        use_prioritized_weights (str or bool, optional): weigh the per-sample losses by a
            batch's ``"priority_weight"`` (``True`` or ``"auto"``: when it holds one) or never
            (``False``), as in TorchRL's losses. Default: ``"auto"``.

    As TorchRL's losses do, the per-sample losses are weighted by a prioritised
    replay buffer's ``"priority_weight"`` entry when the batch holds one (see
    ``use_prioritized_weights``), the
    target discounts by :math:`\gamma^n` when it holds ``"steps_to_next_obs"``
    (n-step data from :class:`~torchrl.data.postprocs.MultiStep`), and
    ``"td_error"`` (:math:`|Q_j - y|`, the largest over the Q networks) is written
    back for the buffer's priorities.

    Examples:
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import MLP, ValueOperator
        >>> from torchrl.objectives import SoftUpdate
        >>> n_obs, n_act = 3, 2
        >>> actor = TensorDictModule(
        ...     BCQPerturbation(n_obs, n_act, num_cells=(16,)),
        ...     in_keys=["observation", "action"], out_keys=["action"])
        >>> qvalue = ValueOperator(MLP(n_obs + n_act, 1, num_cells=(16,)),
        ...     in_keys=["observation", "action"])
        >>> vae = BCQVAE(n_obs, n_act, num_cells=(16,))
        >>> loss = BCQLoss(actor, qvalue, vae, bounds=(-1.0, 1.0))
        >>> loss.make_value_estimator(gamma=0.99)
        >>> updater = SoftUpdate(loss, tau=0.005)
        >>> data = TensorDict({
        ...     "observation": torch.randn(8, n_obs),
        ...     "action": torch.rand(8, n_act) * 2 - 1,
        ...     ("next", "observation"): torch.randn(8, n_obs),
        ...     ("next", "reward"): torch.randn(8, 1),
        ...     ("next", "done"): torch.zeros(8, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(8, 1, dtype=torch.bool),
        ... }, [8])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_qvalue', 'loss_vae']
        >>> policy = loss.make_policy()
        >>> policy(TensorDict({"observation": torch.randn(4, n_obs)}, [4]))["action"].shape
        torch.Size([4, 2])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys, set with ``set_keys(key_name=key_value)``.

        Attributes:
            observation (NestedKey): the state read by the VAE. Default: ``"observation"``.
            action (NestedKey): the dataset action. Default: ``"action"``.
            state_action_value (NestedKey): written by the Q network.
                Default: ``"state_action_value"``.
            priority (NestedKey): where the TD error is written. Default: ``"td_error"``.
            priority_weight (NestedKey): a prioritised buffer's importance weights.
                Default: ``"priority_weight"``.
            reward (NestedKey): the reward, under ``"next"``. Default: ``"reward"``.
            done (NestedKey): the done flag, under ``"next"``. Default: ``"done"``.
            terminated (NestedKey): the terminated flag, under ``"next"``.
                Default: ``"terminated"``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        state_action_value: NestedKey = "state_action_value"
        priority: NestedKey = "td_error"
        priority_weight: NestedKey = "priority_weight"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0,)
    out_keys = [
        "loss_actor",
        "loss_qvalue",
        "loss_vae",
        "vae_recon",
        "vae_kl",
        "pred_value",
        "target_value",
    ]

    actor_network: TensorDictModule
    qvalue_network: TensorDictModule
    actor_network_params: TensorDictParams
    qvalue_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule,
        vae_network: nn.Module,
        *,
        action_spec: TensorSpec | None = None,
        bounds=None,
        num_qvalue_nets: int = 2,
        lmbda: float = 0.75,
        num_samples: int = 10,
        kl_weight: float = 0.5,
        loss_function: str = "l2",
        gamma: float | None = None,
        delay_actor: bool = True,
        delay_qvalue: bool = True,
        deactivate_vmap: bool = False,
        reduction: str | None = None,
        use_prioritized_weights: str | bool = "auto",
    ) -> None:
        if gamma is not None:  # before anything is built, as TorchRL's CQLLoss refuses it
            raise TypeError(
                "BCQLoss takes no gamma: the discount belongs to the value estimator, as in TorchRL's "
                "losses. Call loss.make_value_estimator(gamma=...) after building the loss."
            )
        super().__init__()
        self.use_prioritized_weights = use_prioritized_weights
        reduction = "mean" if reduction is None else reduction
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}.")
        self.reduction = reduction
        self._in_keys = None
        self._keys_checked = False
        found = _module_bounds((actor_network, vae_network))
        if action_spec is None and bounds is None and found:
            bounds = found[0][1]  # the modules' own: they do the clipping (checked to agree below)
        # A Composite spec (an env's full_action_spec) is read at the action's key as it is now and
        # again when set_keys names another, as SACLoss reads its spec late: where the key is not
        # in it yet, or its bounds are not the modules', the first forward refuses it
        self._action_spec = action_spec if isinstance(action_spec, Composite) else None
        low = high = None
        if self._action_spec is None or bounds is not None:  # (a spec and bounds both are refused)
            low, high = _bounds(action_spec, bounds, self.tensor_keys.action)
            _check_module_bounds(found, low, high)
        self.convert_to_functional(actor_network, "actor_network", create_target_params=delay_actor)
        self.convert_to_functional(
            qvalue_network, "qvalue_network", num_qvalue_nets, create_target_params=delay_qvalue
        )
        self.vae_network = vae_network
        self.register_buffer("min_action", low)
        self.register_buffer("max_action", high)
        if self._action_spec is not None:
            self._read_spec_bounds(strict=False)
        self.num_qvalue_nets = num_qvalue_nets
        self.lmbda = float(lmbda)
        self.num_samples = int(num_samples)
        self.kl_weight = float(kl_weight)
        self.loss_function = loss_function
        self.deactivate_vmap = deactivate_vmap
        self._make_vmap()

    def _make_vmap(self) -> None:
        # (again on set_vmap_randomness, as TorchRL's losses rebuild theirs)
        self._vmap_qvalue = _vmap_func(
            self.qvalue_network, randomness=self.vmap_randomness, pseudo_vmap=self.deactivate_vmap
        )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(
                value=self.tensor_keys.state_action_value,
                reward=self.tensor_keys.reward,
                done=self.tensor_keys.done,
                terminated=self.tensor_keys.terminated,
            )
        self._in_keys = None
        self._keys_checked = False
        if self.__dict__.get("_action_spec") is not None and "min_action" in self._buffers:
            self._read_spec_bounds(strict=False)

    def _read_spec_bounds(self, strict: bool) -> None:
        # A Composite spec's bounds of the action under the loss's key, checked against those its
        # modules clip to; what does not fit is refused (strict) or left to the first forward (None)
        try:
            low, high = _bounds(self._action_spec, None, self.tensor_keys.action, _NAME_THE_ACTION)
            _check_module_bounds(_module_bounds((self.actor_network, self.vae_network)), low, high)
        except (KeyError, ValueError):
            if strict:
                raise
            self.min_action = self.max_action = None
            return
        device = next(iter(self.parameters()), low).device
        self.min_action, self.max_action = low.to(device), high.to(device)

    def load_state_dict(self, state_dict, *args, **kwargs):
        # a state_dict saved after set_keys(action=...) read a Composite spec's bounds, loaded into a
        # loss that has not read them yet: PyTorch's "unexpected keys" alone does not say why (a
        # strict=False load leaves them out, as it leaves any unexpected key: a load_state_dict
        # pre-hook is told strict=True whatever the caller gave, and refused that load too)
        strict = kwargs.get("strict", args[0] if args else True)
        if strict and self.min_action is None and "min_action" in state_dict:
            raise RuntimeError(
                f"Error(s) in loading state_dict for {type(self).__name__}: its action bounds (min_action, "
                "max_action) are in the state_dict, but this loss has not read them from its Composite "
                f"action_spec at its action key {self.tensor_keys.action!r}: call set_keys(action=...) as "
                "the saved loss had it before load_state_dict"
            )
        return super().load_state_dict(state_dict, *args, **kwargs)

    def _check_network_keys(self) -> None:
        """The loss feeds its actor and Q networks ``(observation, action)`` under its
        ``tensor_keys`` and reads ``action`` / ``state_action_value`` back: a module keyed
        otherwise is named here, with the fix, rather than failing on a missing key deep in
        the target."""
        if self._keys_checked:
            return
        keys = self.tensor_keys
        if self.min_action is None:  # a Composite spec that did not fit the action's key
            self._read_spec_bounds(strict=True)
        fed = [unravel_key(keys.observation), unravel_key(keys.action)]
        networks = (
            ("actor_network", self.actor_network, keys.action, "action"),
            ("qvalue_network", self.qvalue_network, keys.state_action_value, "state_action_value"),
        )
        for name, module, out_key, out_name in networks:
            unread = [k for k in map(unravel_key, module.in_keys) if k not in fed]
            if unread:
                raise KeyError(
                    f"BCQLoss feeds {name} {fed[0]!r} and {fed[1]!r} only (its tensor_keys.observation and "
                    f".action), but it reads {unread}: name the keys it reads with loss.set_keys(observation=..., "
                    "action=...), or build the module on those keys."
                )
            if unravel_key(out_key) not in map(unravel_key, module.out_keys):
                # the actor perturbs the action it is fed: it reads and writes tensor_keys.action
                fix = (f"have the actor write the action it reads, {out_key!r}" if name == "actor_network" else
                       f"call loss.set_keys({out_name}=...) with its output key, or have the module write {out_key!r}")
                raise KeyError(
                    f"BCQLoss reads {name}'s output at {out_key!r} (tensor_keys.{out_name}), but it writes "
                    f"{list(module.out_keys)}: {fix}."
                )
        self._keys_checked = True

    @property
    def in_keys(self):
        if self._in_keys is None:
            keys = {
                self.tensor_keys.observation,
                self.tensor_keys.action,
                ("next", self.tensor_keys.observation),
                ("next", self.tensor_keys.reward),
                ("next", self.tensor_keys.done),
                ("next", self.tensor_keys.terminated),
                *self.actor_network.in_keys,
                *self.qvalue_network.in_keys,
            }
            self._in_keys = sorted(keys, key=str)
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    @property
    @_cache_values
    def _cached_detached_qvalue_params(self):
        return self.qvalue_network_params.detach()

    def _perturb(self, observation, action, params):
        """Runs the actor (with ``params``) on ``observation`` and proposed ``action``."""
        td = TensorDict(
            {self.tensor_keys.observation: observation, self.tensor_keys.action: action},
            batch_size=observation.shape[:-1],
        )
        with params.to_module(self.actor_network, preserve_module_state=False):
            return self.actor_network(td).get(self.tensor_keys.action)

    def _qvalues(self, observation, action, params):
        """All Q networks' values ``[num_qvalue_nets, *batch]``."""
        td = TensorDict(
            {self.tensor_keys.observation: observation, self.tensor_keys.action: action},
            batch_size=observation.shape[:-1],
        ).expand(self.num_qvalue_nets, *observation.shape[:-1])
        return self._vmap_qvalue(td, params).get(self.tensor_keys.state_action_value).squeeze(-1)

    def _first_qvalue(self, observation, action, params):
        """``Q_1`` alone ``[*batch]``: what the actor and action selection need of the Q networks."""
        td = TensorDict(
            {self.tensor_keys.observation: observation, self.tensor_keys.action: action},
            batch_size=observation.shape[:-1],
        )
        with params[0].to_module(self.qvalue_network, preserve_module_state=False):
            return self.qvalue_network(td).get(self.tensor_keys.state_action_value).squeeze(-1)

    #: rows (states x sampled actions) per forward pass of the target. 256 states x 100
    #: actions in one pass make [25600, 256] activations, 26 MB each, mapped afresh and
    #: page-faulted at every update: blocks of ~4k rows stay in the allocator's cache
    #: (benchmarks/README.md). Each state's value is the same either way.
    target_rows: int = 4096

    def _next_value(self, next_obs: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        # [n, D] next states (and [n, num_samples, latent] latents) -> [n]: the soft
        # clipped double-Q maximised over the sampled actions
        rep = next_obs.unsqueeze(-2).expand(next_obs.shape[0], self.num_samples, next_obs.shape[-1])
        sampled = self.vae_network.decode(rep) if z is None else self.vae_network.decode(rep, z)
        next_action = self._perturb(rep, sampled, self.target_actor_network_params)
        next_q = self._qvalues(rep, next_action, self.target_qvalue_network_params)
        next_q = self.lmbda * next_q.min(0).values + (1 - self.lmbda) * next_q.max(0).values
        return next_q.max(-1).values

    def reset_parameters_recursive(self) -> None:
        """Re-initialises the networks as a new loss would have them: the perturbation actor, each
        Q network of the ensemble on its own (TorchRL's reset of the stacked ``[n, out, in]``
        weights read ``out * in`` as the fan-in, so they started sqrt(out) times too small: 16x
        for 256 units), the VAE, and the target networks as copies of the new ones."""
        with torch.no_grad():
            for name in ("actor_network", "qvalue_network"):
                module, params = getattr(self, name), getattr(self, f"{name}_params")
                for copy in ([params[i] for i in range(params.shape[0])] if params.batch_dims else [params]):
                    with copy.to_module(module, preserve_module_state=False):
                        module.reset_parameters_recursive()
                target = self._modules.get(f"target_{name}_params")
                if target is not None:
                    target.data.copy_(params.data)
        for module in self.vae_network.modules():
            if module is not self.vae_network and hasattr(module, "reset_parameters"):
                module.reset_parameters()

    def vae_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """The VAE's reconstruction + ``kl_weight`` * KL loss and its two parts."""
        obs = self._read(tensordict, self.tensor_keys.observation, "observation")
        action = self._read(tensordict, self.tensor_keys.action, "action")
        recon, mean, std = self.vae_network(obs, action)
        # per sample: the mean over the action (and latent) dimensions
        recon_loss = (recon - action).pow(2).mean(-1)
        kl = (-0.5 * (1 + (std.pow(2)).log() - mean.pow(2) - std.pow(2))).mean(-1)
        weights = self._maybe_get_priority_weight(tensordict)
        loss = self._reduce_loss(recon_loss + self.kl_weight * kl, tensordict=tensordict, weights=weights)
        return loss, {"vae_recon": self._diagnostic(recon_loss), "vae_kl": self._diagnostic(kl)}

    def qvalue_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """The Q regression on the soft clipped double-Q target."""
        obs_key = self.tensor_keys.observation
        batch = tensordict.batch_size
        with torch.no_grad():
            next_obs = self._read(tensordict, ("next", obs_key), "observation")
            flat = next_obs.reshape(-1, next_obs.shape[-1])
            latent_dim = getattr(self.vae_network, "latent_dim", None)
            z = None
            if latent_dim is not None:
                # drawn for the whole batch: the same draws as one pass, whatever the blocks
                z = torch.randn(
                    flat.shape[0], self.num_samples, latent_dim, device=flat.device, dtype=flat.dtype
                ).clamp(-0.5, 0.5)
            step = max(1, self.target_rows // self.num_samples)
            next_value = torch.cat([
                self._next_value(flat[i : i + step], None if z is None else z[i : i + step])
                for i in range(0, flat.shape[0], step)
            ])
            next_value = next_value.reshape(*batch, 1)
            # steps_to_next_obs (n-step data): the estimator discounts by gamma ** n
            steps_key = self.value_estimator.tensor_keys.steps_to_next_obs
            target_td = tensordict.select("next", steps_key, strict=False).clone(False)
            # where the estimator reads it (its own key when it was given built: make_value_estimator(TD0Estimator(...)))
            target_td.set(("next", self.value_estimator.tensor_keys.value), next_value)
            target_value = self.value_estimator.value_estimate(target_td).squeeze(-1)
        pred = self._qvalues(
            self._read(tensordict, obs_key, "observation"), self._read(tensordict, self.tensor_keys.action, "action"),
            self.qvalue_network_params,
        )
        loss = distance_loss(pred, target_value.expand_as(pred), loss_function=self.loss_function).sum(0)
        loss = self._reduce_loss(loss, tensordict=tensordict, weights=self._maybe_get_priority_weight(tensordict))
        td_error = (pred - target_value).abs().detach().max(0).values
        return loss, {"td_error": td_error, "pred_value": self._diagnostic(pred.mean(0)),
                      "target_value": self._diagnostic(target_value)}

    @staticmethod
    def _read(tensordict: TensorDictBase, key: NestedKey, name: str) -> torch.Tensor:
        # a missing entry named, as TorchRL's losses name theirs (tensordict 0.15's get gives None)
        value = tensordict.get(key, None)
        if value is None:
            where = f"tensor_keys.{name}" + (" under 'next'" if isinstance(key, tuple) and key[0] == "next" else "")
            held = ", ".join(sorted(map(str, tensordict.keys(True, True))))
            raise KeyError(
                f"BCQLoss reads {key!r} ({where}), which the batch lacks; it holds {held}. Name the "
                f"entry with loss.set_keys({name}=...)."
            )
        return value

    def _diagnostic(self, per_sample: torch.Tensor) -> torch.Tensor:
        # the batch's mean, or per sample with the per-sample losses (reduction="none")
        per_sample = per_sample.detach()
        return per_sample if self.reduction == "none" else per_sample.mean()

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``-Q_1(s, xi(s, a))`` for detached VAE actions ``a``."""
        obs = self._read(tensordict, self.tensor_keys.observation, "observation")
        with torch.no_grad():
            sampled = self.vae_network.decode(obs)
        action = self._perturb(obs, sampled, self.actor_network_params)
        q = self._first_qvalue(obs, action, self._cached_detached_qvalue_params)
        return self._reduce_loss(-q, tensordict=tensordict, weights=self._maybe_get_priority_weight(tensordict)), {}

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes :meth:`vae_loss`, :meth:`qvalue_loss` and :meth:`actor_loss`."""
        self._check_network_keys()
        loss_vae, meta_vae = self.vae_loss(tensordict)
        loss_qvalue, meta_q = self.qvalue_loss(tensordict)
        loss_actor, _ = self.actor_loss(tensordict)
        tensordict.set(self.tensor_keys.priority, meta_q.pop("td_error"))
        # per sample (reduction="none"), a TensorDict of the batch's shape, as TorchRL's losses give
        return TensorDict(
            {"loss_actor": loss_actor, "loss_qvalue": loss_qvalue, "loss_vae": loss_vae, **meta_vae, **meta_q},
            batch_size=tensordict.batch_size if self.reduction == "none" else [],
        )

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """Builds the TD(0) value estimator (the only one BCQ's target supports)."""
        if value_type is None:
            value_type = self.default_value_estimator
        if isinstance(value_type, ValueEstimatorBase) or (
            isinstance(value_type, type) and issubclass(value_type, ValueEstimatorBase)
        ):
            return LossModule.make_value_estimator(self, value_type, **hyperparams)
        dispatch_value_estimator(
            self,
            value_type,
            supported=self.SUPPORTED_VALUE_ESTIMATORS,
            tensor_keys={
                "value": self.tensor_keys.state_action_value,
                "reward": self.tensor_keys.reward,
                "done": self.tensor_keys.done,
                "terminated": self.tensor_keys.terminated,
            },
            value_network=None,
            **hyperparams,
        )

    def make_policy(self, num_samples: int | None = None) -> BCQPolicy:
        """The evaluation policy that shares this loss's (current, not target) parameters."""
        self._check_network_keys()
        return BCQPolicy(self, num_samples=num_samples)


class BCQPolicy(TensorDictModuleBase):
    """BCQ's action selection: the best of ``num_samples`` perturbed VAE actions by :math:`Q_1`.

    It reads the loss's current parameters at every call, so one policy serves
    a whole training run. Build it with :meth:`BCQLoss.make_policy`.

    Args:
        loss (BCQLoss): the loss whose networks act.

    Keyword Args:
        num_samples (int, optional): candidates per state; Fujimoto's reference
            code uses 100 here and 10 in the target, d3rlpy 100 in both. Default: the
            loss's ``num_samples``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import MLP, ValueOperator
        >>> actor = TensorDictModule(BCQPerturbation(3, 2, num_cells=(16,)),
        ...     in_keys=["observation", "action"], out_keys=["action"])
        >>> qvalue = ValueOperator(MLP(5, 1, num_cells=(16,)), in_keys=["observation", "action"])
        >>> loss = BCQLoss(actor, qvalue, BCQVAE(3, 2, num_cells=(16,)), bounds=(-1.0, 1.0))
        >>> policy = loss.make_policy()
        >>> out = policy(TensorDict({"observation": torch.randn(4, 3)}, [4]))
        >>> out["action"].shape, bool(out["action"].abs().max() <= 1.0)
        (torch.Size([4, 2]), True)
    """

    def __init__(self, loss: BCQLoss, *, num_samples: int | None = None) -> None:
        super().__init__()
        # Not a submodule: the policy must not own (and re-register) the loss's parameters.
        self.__dict__["loss"] = loss
        self.num_samples = int(num_samples or loss.num_samples)

    # the loss's keys as they are now (a later loss.set_keys moves them), as forward reads them
    @property
    def in_keys(self) -> list:
        return [self.loss.tensor_keys.observation]

    @property
    def out_keys(self) -> list:
        return [self.loss.tensor_keys.action]


    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loss = self.loss
        obs = tensordict.get(loss.tensor_keys.observation)
        flat = obs.reshape(-1, obs.shape[-1])
        rep = flat.unsqueeze(-2).expand(flat.shape[0], self.num_samples, flat.shape[-1])
        action = loss._perturb(rep, loss.vae_network.decode(rep), loss.actor_network_params)
        q = loss._first_qvalue(rep, action, loss.qvalue_network_params)
        best = q.argmax(-1)
        chosen = action[torch.arange(flat.shape[0], device=best.device), best]
        tensordict.set(loss.tensor_keys.action, chosen.reshape(*obs.shape[:-1], chosen.shape[-1]))
        return tensordict
