import pytest

from rollout_files import write_rollout_d4rl


@pytest.fixture(scope="session")
def hopper_rollout_file(tmp_path_factory):
    """A 300-step random-policy hopper rollout as a D4RL file."""
    from torchrl_duq.envs import make_env

    td = make_env("hopper", seed=0).rollout(300, break_when_any_done=False)
    return write_rollout_d4rl(tmp_path_factory.mktemp("data") / "hopper-tiny.hdf5", td)
