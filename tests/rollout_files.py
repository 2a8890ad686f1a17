"""Test data files written from TorchRL rollouts."""


def write_rollout_d4rl(path, td):
    """Writes a TorchRL rollout as a D4RL HDF5 file (the layout the loaders read)."""
    from torchrl_duq.data import write_d4rl

    return write_d4rl(
        path,
        {
            "observations": td["observation"].numpy(),
            "actions": td["action"].numpy(),
            "rewards": td["next", "reward"].squeeze(-1).numpy(),
            "terminals": td["next", "terminated"].squeeze(-1).numpy(),
            "timeouts": td["next", "truncated"].squeeze(-1).numpy(),
            "next_observations": td["next", "observation"].numpy(),
        },
    )
