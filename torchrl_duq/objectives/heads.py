"""Gaussian policy heads as d3rlpy builds them, for TorchRL's :class:`~torchrl.modules.ProbabilisticActor`.

Each maps a network's output to ``(loc, scale)``, as TensorDict's
:class:`~tensordict.nn.NormalParamExtractor` does, with d3rlpy's bounds on the scale.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["ClampedLogStd", "TanhMeanFixedStd"]


class ClampedLogStd(nn.Module):
    """d3rlpy's Gaussian head: splits the last dimension into a mean and a log-std, clamps the
    log-std to ``[min_log_std, max_log_std]`` and returns ``(loc, exp(log_std))``.

    TensorDict's :class:`~tensordict.nn.NormalParamExtractor` maps the scale with a biased
    softplus instead: no upper bound, a floor of 0.01.

    Examples:
        >>> loc, scale = ClampedLogStd()(torch.tensor([0.5, -0.5, 0.0, -50.0, 0.0, 50.0]))
        >>> loc
        tensor([ 0.5000, -0.5000,  0.0000])
        >>> scale  # exp(-20) at the floor, 1 at 0, exp(2) at the cap
        tensor([2.0612e-09, 1.0000e+00, 7.3891e+00])
    """

    def __init__(self, min_log_std: float = -20.0, max_log_std: float = 2.0) -> None:
        super().__init__()
        if not min_log_std < max_log_std:
            raise ValueError(f"min_log_std ({min_log_std}) must be below max_log_std ({max_log_std}).")
        self.min_log_std = float(min_log_std)
        self.max_log_std = float(max_log_std)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, log_std = x.chunk(2, -1)
        return loc, log_std.clamp(self.min_log_std, self.max_log_std).exp()

    def extra_repr(self) -> str:
        return f"min_log_std={self.min_log_std}, max_log_std={self.max_log_std}"


class TanhMeanFixedStd(nn.Module):
    """d3rlpy's non-squashed Gaussian head (its IQL actor): the mean is ``tanh`` of the network's
    output and the log-std a learned parameter of each action dimension, independent of the
    state, mapped into ``[min_log_std, max_log_std]`` by a sigmoid. (The IQL authors' code clips
    a raw log-std parameter that starts at 0, a std of 1, instead.)

    Used with an unsquashed :class:`~torchrl.modules.IndependentNormal`, the log-probability of
    a dataset action is the Gaussian's, with no ``atanh`` (which a ``TanhNormal`` takes, and which
    is unbounded for actions at the bounds). The parameter starts at 0, a log-std halfway
    between the bounds (d3rlpy's start).

    Examples:
        >>> head = TanhMeanFixedStd(2)
        >>> loc, scale = head(torch.tensor([[0.0, 10.0], [1.0, -10.0]]))
        >>> loc
        tensor([[ 0.0000,  1.0000],
                [ 0.7616, -1.0000]])
        >>> scale  # exp(-1.5) for every state: halfway between -5 and 2
        tensor([[0.2231, 0.2231],
                [0.2231, 0.2231]], grad_fn=<ExpandBackward0>)
    """

    def __init__(self, action_dim: int, min_log_std: float = -5.0, max_log_std: float = 2.0) -> None:
        super().__init__()
        if not min_log_std < max_log_std:
            raise ValueError(f"min_log_std ({min_log_std}) must be below max_log_std ({max_log_std}).")
        self.min_log_std = float(min_log_std)
        self.max_log_std = float(max_log_std)
        self.log_std = nn.Parameter(torch.zeros(action_dim))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        log_std = self.min_log_std + torch.sigmoid(self.log_std) * (self.max_log_std - self.min_log_std)
        return torch.tanh(x), log_std.exp().expand_as(x)

    def extra_repr(self) -> str:
        return f"action_dim={self.log_std.shape[0]}, min_log_std={self.min_log_std}, max_log_std={self.max_log_std}"
