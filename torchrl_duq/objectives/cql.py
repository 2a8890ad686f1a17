"""CQL as d3rlpy computes it: TorchRL's :class:`~torchrl.objectives.CQLLoss` with the target at the policy's mean."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.objectives import CQLLoss

__all__ = ["MeanTargetCQLLoss"]


class MeanTargetCQLLoss(CQLLoss):
    r"""TorchRL's CQLLoss whose critic target takes the policy's deterministic action.

    d3rlpy's CQL (``soft_q_backup=False``, the library the paper used) bootstraps from
    :math:`\min_j Q'_j(s', \tanh(\mu(s')))`, the action at the policy's mean, where
    TorchRL's :class:`~torchrl.objectives.CQLLoss` samples :math:`a' \sim \pi(\cdot|s')`
    (as the CQL authors' code does). With ``deterministic_backup=True`` and no
    ``max_q_backup`` this loss takes the mean, so the target is the same for any
    seed; otherwise (a soft backup needs a sample's log-probability) it is
    TorchRL's. Everything else, the conservative penalty included, is TorchRL's.

    Examples:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
        >>> from torchrl.objectives import SoftUpdate
        >>> spec = Bounded(-1.0, 1.0, shape=(2,))
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(nn.Sequential(MLP(in_features=3, out_features=4, num_cells=[8]),
        ...                                    NormalParamExtractor()), ["observation"], ["loc", "scale"]),
        ...     in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal)
        >>> qvalue = ValueOperator(MLP(in_features=5, out_features=1, num_cells=[8]), ["observation", "action"])
        >>> loss = MeanTargetCQLLoss(actor, qvalue, action_spec=spec, deterministic_backup=True)
        >>> updater = SoftUpdate(loss, tau=0.005)  # the target Q nets' Polyak average
        >>> data = TensorDict({"observation": torch.randn(4, 3), "action": torch.rand(4, 2) * 2 - 1,
        ...     "next": {"observation": torch.randn(4, 3), "reward": torch.randn(4, 1),
        ...              "done": torch.zeros(4, 1, dtype=torch.bool),
        ...              "terminated": torch.zeros(4, 1, dtype=torch.bool)}}, [4])
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> first = loss(data.clone())["loss_qvalue"]
        >>> torch.manual_seed(1)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> bool(loss(data.clone())["loss_qvalue"] == first)  # the target does not depend on the seed
        True
    """

    def _get_value_v(self, tensordict: TensorDictBase, _alpha, actor_params, qval_params) -> torch.Tensor:
        if not self.deterministic_backup or self.max_q_backup:
            return super()._get_value_v(tensordict, _alpha, actor_params, qval_params)
        tensordict = tensordict.clone(False)
        next_tensordict = tensordict.get("next").clone(False)
        actor_data = actor_params.data.to_module(self.actor_network, preserve_module_state=False)
        try:
            with torch.no_grad():
                action = self.actor_network.get_dist(next_tensordict).deterministic_sample
        finally:
            actor_data.to_module(self.actor_network, return_swap=False, preserve_module_state=False)
        next_tensordict.set(self.tensor_keys.action, action)
        values = self._vmap_qvalue_networkN0(next_tensordict, qval_params.data)
        next_value = values.get(self.tensor_keys.state_action_value).min(0)[0]
        tensordict.set(("next", self.value_estimator.tensor_keys.value), next_value)
        return self.value_estimator.value_estimate(tensordict).squeeze(-1)
