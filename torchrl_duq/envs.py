"""Environment makers (Gymnasium v5 MuJoCo tasks) and D4RL score normalisation.

The four domains of the paper are addressed by their short D4RL names
(``"hopper"``, ``"halfcheetah"``, ``"walker2d"``, ``"ant"``); a dataset name
such as ``"hopper-medium"`` resolves to its domain.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

if TYPE_CHECKING:  # imported where used: the table of domains (env_info) needs no torch
    import torch

__all__ = [
    "ENVS",
    "EnvInfo",
    "env_info",
    "make_env",
    "normalized_score",
]


@dataclass(frozen=True)
class EnvInfo:
    """What we know about one domain.

    Attributes:
        name: the D4RL short name (``"hopper"``).
        gym_id: the Gymnasium id (``"Hopper-v5"``).
        random_score: D4RL's reference return of a random policy.
        expert_score: D4RL's reference return of an expert policy.
        obs_dim: the observation size of ``gym_id`` with ``gym_kwargs``.
        action_dim: the action size.
        gym_kwargs: extra keyword arguments for ``gymnasium.make``.
        max_episode_steps: the time limit of ``gym_id`` (Gymnasium's and D4RL's: 1000).

    Examples:
        >>> info = env_info("hopper")
        >>> info.gym_id, info.obs_dim, info.action_dim
        ('Hopper-v5', 11, 3)
    """

    name: str
    gym_id: str
    random_score: float
    expert_score: float
    obs_dim: int
    action_dim: int
    gym_kwargs: dict = field(default_factory=dict)
    max_episode_steps: int = 1000


# Reference returns from d4rl/infos.py (REF_MIN_SCORE / REF_MAX_SCORE).
ENVS: dict[str, EnvInfo] = {
    "hopper": EnvInfo("hopper", "Hopper-v5", -20.272305, 3234.3, 11, 3),
    "halfcheetah": EnvInfo("halfcheetah", "HalfCheetah-v5", -280.178953, 12135.0, 17, 6),
    "walker2d": EnvInfo("walker2d", "Walker2d-v5", 1.629008, 4592.3, 17, 6),
    # The paper's 27-dim Ant state: contact forces are left out. D4RL's Ant files keep them (111
    # dims, all 0 under MuJoCo 2); the loaders cut those files to the same 27.
    "ant": EnvInfo(
        "ant", "Ant-v5", -325.6, 3879.7, 27, 8, {"include_cfrc_ext_in_observation": False}
    ),
}


def env_info(name: str) -> EnvInfo:
    """Returns the :class:`EnvInfo` of a domain or dataset name.

    Args:
        name (str): ``"hopper"``, ``"hopper-medium"``, ``"Hopper-v5"`` and the
            like, D4RL's file names too (``"hopper_medium-v2.hdf5"``); case-insensitive.

    Examples:
        >>> env_info("walker2d-medium").gym_id
        'Walker2d-v5'
        >>> env_info("halfcheetah_medium-v2.hdf5").name
        'halfcheetah'
    """
    import re

    key = name.lower()
    for info in ENVS.values():
        if key == info.gym_id.lower():
            return info
    key = re.split(r"[-_.]", key)[0]
    if key not in ENVS:
        raise ValueError(
            f"Unknown environment {name!r}. Known domains: {sorted(ENVS)} "
            f"(dataset names such as 'hopper-medium' are accepted too)."
        )
    return ENVS[key]


def normalized_score(name: str, returns: float | Sequence[float] | torch.Tensor):
    r"""D4RL normalised score of undiscounted episode returns.

    .. math::
        \mathrm{score} = 100 \cdot \frac{R - R_\text{random}}{R_\text{expert} - R_\text{random}}

    Args:
        name (str): domain or dataset name.
        returns (float, sequence or Tensor): episode returns.

    Returns:
        a float for a float input, else a float tensor of the same shape.

    Examples:
        >>> normalized_score("hopper", 3234.3)
        100.0
        >>> normalized_score("hopper", [-20.272305, 1607.0138475])
        tensor([ 0., 50.])
    """
    info = env_info(name)
    scale = info.expert_score - info.random_score
    if isinstance(returns, (int, float)):
        return 100.0 * (float(returns) - info.random_score) / scale
    import torch

    returns = torch.as_tensor(returns, dtype=torch.float64)
    return (100.0 * (returns - info.random_score) / scale).float()


def make_env(
    name: str,
    *,
    seed: int | None = None,
    num_envs: int = 1,
    device: str | torch.device = "cpu",
    float32: bool = True,
    **gym_kwargs,
):
    """Makes a TorchRL env of one of the paper's domains.

    Args:
        name (str): domain or dataset name (``"hopper"``, ``"ant-medium"``).

    Keyword Args:
        seed (int, optional): seeds the env. Default: ``None``.
        num_envs (int, optional): a Gymnasium vector env of this many copies
            when larger than 1. Default: ``1``.
        device (str or torch.device, optional): the env's device. Default: ``"cpu"``.
        float32 (bool, optional): casts float64 observations to float32 with a
            :class:`~torchrl.envs.DoubleToFloat` transform, as losses expect.
            Default: ``True``.
        **gym_kwargs: forwarded to ``gymnasium.make`` over the domain's own.

    Examples:
        >>> env = make_env("hopper", seed=0)
        >>> td = env.rollout(3)
        >>> td["observation"].shape, td["observation"].dtype
        (torch.Size([3, 11]), torch.float32)
    """
    from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv

    info = env_info(name)
    kwargs = {**info.gym_kwargs, **gym_kwargs}
    env = GymEnv(info.gym_id, num_envs=num_envs, device=device, **kwargs) if num_envs > 1 else GymEnv(
        info.gym_id, device=device, **kwargs
    )
    if float32:
        env = TransformedEnv(env, DoubleToFloat())
    if seed is not None:
        env.set_seed(seed)
    return env
