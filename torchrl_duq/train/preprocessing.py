"""The data preprocessing some algorithms' papers prescribe, fitted on the dataset as sampling gives it.

* TD3+BC (Fujimoto and Gu, 2021) standardises states with the dataset's mean and standard
  deviation (plus 1e-3), in training and in evaluation: :func:`state_stats`.
* IQL (Kostrikov et al., 2021) scales MuJoCo rewards by 1000 over the range of the dataset's
  episode returns: :func:`episode_returns`, :func:`return_scale`. IQL's own code does so on
  the three tasks of its paper (hopper, halfcheetah, walker2d); d3rlpy's IQL reproduction on
  every non-AntMaze dataset, and so does the training loop, ant included.

Both read the dataset through the replay buffer's own transforms, so a DUQ run's statistics
are those of the reward it trains on (the shaped one), as the papers' code would compute them
on a dataset DUQ had rewritten. The training loop applies them to each sampled batch with
TorchRL's :class:`~torchrl.envs.ObservationNorm` and :class:`~torchrl.envs.RewardScaling`
(:func:`batch_transform`), and standardises the evaluation env's observations the same way,
leaving the buffer and its storage untouched.
"""
from __future__ import annotations

from typing import Iterator

import torch
from tensordict import TensorDictBase
from torchrl.data.replay_buffers.storages import TensorStorage

from torchrl_duq.transform import _stored_copies, _written_rows

__all__ = ["batch_transform", "env_transform", "episode_returns", "return_scale", "sampled_dataset", "state_stats"]

#: TD3+BC's epsilon, added to the standard deviation
STATE_NORM_EPS = 1e-3
#: IQL's multiplier of MuJoCo rewards over the return range
RETURN_SCALE = 1000.0
#: IQL's tolerance for "the next row starts where this one ended" when splitting episodes
_CONTINUITY_TOL = 1e-6
_CHUNK = 65_536


def _chunks(replay_buffer) -> Iterator[TensorDictBase]:
    storage = replay_buffer.storage
    transform = replay_buffer.transform
    if isinstance(storage, TensorStorage) and isinstance(getattr(storage, "_storage", None), TensorDictBase):
        # a trajectory storage keeps [steps, trajectories]: read whole, then one trajectory after
        # another, so that each episode's rows follow each other
        trajectories = getattr(storage, "ndim", 1) > 1
        # copies of the stored rows through the buffer's transforms, as sampling hands them out
        for chunk in _stored_copies(storage, _written_rows(storage) if trajectories else _CHUNK):
            if transform is not None and len(transform):
                chunk = transform(chunk)
            yield (chunk.transpose(0, 1).contiguous() if trajectories else chunk).reshape(-1)
    else:
        yield replay_buffer[:].reshape(-1)


def sampled_dataset(replay_buffer, keys) -> TensorDictBase:
    """The whole dataset's ``keys`` as the buffer's sampling gives them (its transforms applied to
    copies: the storage is not changed), one row per transition in storage order (a trajectory
    storage's, ``ndim=2``, trajectory after trajectory)."""
    import tensordict

    return tensordict.cat([chunk.select(*keys) for chunk in _chunks(replay_buffer)])


def state_stats(states: torch.Tensor, eps: float = STATE_NORM_EPS) -> tuple[torch.Tensor, torch.Tensor]:
    """TD3+BC's standardisation: ``(mean, std + eps)`` of ``[N, D]`` states (population std).

    Computed in float64 and returned in the states' dtype.

    Examples:
        >>> loc, scale = state_stats(torch.tensor([[0.0, 1.0], [2.0, 1.0]]))
        >>> loc.tolist(), [round(v, 6) for v in scale.tolist()]
        ([1.0, 1.0], [1.001, 0.001])
    """
    if states.ndim != 2 or states.shape[0] == 0:
        raise ValueError(f"state_stats needs [N, D] states with N > 0, got shape {tuple(states.shape)}.")
    x = states.double()
    return x.mean(0).to(states.dtype), (x.std(0, unbiased=False) + eps).to(states.dtype)


def episode_returns(data: TensorDictBase, reward_key=("next", "reward")) -> torch.Tensor:
    """The return (undiscounted sum of rewards) of each episode of a dataset in storage order.

    An episode ends where a transition is ``done`` (terminated or truncated) or where the next
    row does not start from this row's next state, as IQL's ``split_into_trajectories``
    decides (a gap of more than 1e-6), and at the end of the data. Sums in float64.

    Every episode counts, cut ones too, as in IQL's code (whose D4RL files cut only their last):
    in a file whose rollout envs each cut their last episode (this project's generator v2, about
    32 a file), the smallest return is often a cut fragment's, which widens the range that
    :func:`return_scale` divides by (``torchrl-duq dataset info`` gives the complete episodes'
    range beside it).

    Examples:
        >>> from tensordict import TensorDict
        >>> obs = torch.tensor([[0.0], [1.0], [5.0], [6.0]])
        >>> data = TensorDict({"observation": obs, "next": {"observation": obs + 1,
        ...     "reward": torch.tensor([[1.0], [2.0], [3.0], [4.0]]),
        ...     "done": torch.zeros(4, 1, dtype=torch.bool)}}, [4])
        >>> episode_returns(data)  # rows 0-1 chain (1 -> 1), row 2 starts elsewhere (2 != 5)
        tensor([3., 7.], dtype=torch.float64)
    """
    obs, next_obs = data["observation"], data["next", "observation"]
    reward = data.get(reward_key).reshape(-1).double()
    done = data["next", "done"].reshape(-1).bool()
    ends = done.clone()
    gap = (obs[1:].double() - next_obs[:-1].double()).norm(dim=-1) > _CONTINUITY_TOL
    ends[:-1] |= gap
    ends[-1] = True
    episode = torch.cat([ends.new_zeros(1, dtype=torch.long), ends[:-1].long().cumsum(0)])
    return torch.zeros(int(ends.sum()), dtype=torch.float64).index_add_(0, episode, reward)


def return_scale(returns: torch.Tensor, multiplier: float = RETURN_SCALE) -> float:
    """IQL's MuJoCo reward scale: ``multiplier / (max(returns) - min(returns))``.

    Examples:
        >>> return_scale(torch.tensor([100.0, 600.0, 350.0]))
        2.0
    """
    spread = float(returns.max() - returns.min()) if returns.numel() else 0.0
    if not spread > 0:
        raise ValueError(
            f"IQL's reward scale divides by the range of the dataset's episode returns, but its "
            f"{returns.numel()} episode(s) span {spread}: the dataset needs episodes of different "
            "returns, or turn the scaling off (TrainConfig(reward_scale=False), --no-reward-scale)."
        )
    return multiplier / spread


def batch_transform(loc=None, scale=None, reward_scale: float | None = None):
    """TorchRL transforms applying the preprocessing to a sampled batch, or ``None`` for none.

    States (``observation`` and ``("next", "observation")``) become ``(s - loc) / scale``
    and ``("next", "reward")`` is multiplied by ``reward_scale``.
    """
    from torchrl.envs import Compose, ObservationNorm, RewardScaling

    parts = []
    if loc is not None:
        parts.append(ObservationNorm(loc, scale, in_keys=["observation", ("next", "observation")], standard_normal=True))
    if reward_scale is not None:
        parts.append(RewardScaling(0.0, reward_scale, in_keys=[("next", "reward")]))
    return Compose(*parts) if parts else None


def env_transform(loc, scale):
    """The evaluation env's half of the state standardisation (its observations, as the batches')."""
    from torchrl.envs import ObservationNorm

    return ObservationNorm(loc, scale, in_keys=["observation"], standard_normal=True)
