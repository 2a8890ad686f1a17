"""The D4RL reference returns that every normalised score rests on."""
import pytest

from torchrl_duq.envs import ENVS, normalized_score


def test_reference_returns_are_d4rls():
    # d4rl/infos.py: REF_MIN_SCORE and REF_MAX_SCORE of {hopper,halfcheetah,walker2d,ant}-medium-v2
    assert {name: (info.random_score, info.expert_score) for name, info in ENVS.items()} == {
        "hopper": (-20.272305, 3234.3),
        "halfcheetah": (-280.178953, 12135.0),
        "walker2d": (1.629008, 4592.3),
        "ant": (-325.6, 3879.7),
    }


@pytest.mark.parametrize("name", ["hopper", "halfcheetah-medium", "Walker2d-v5", "ant"])
def test_normalized_score_is_d4rls_formula(name):
    # 100 * (return - random) / (expert - random): the random policy scores 0, the expert 100
    info = next(info for key, info in ENVS.items() if key in name.lower())
    assert normalized_score(name, info.random_score) == pytest.approx(0.0, abs=1e-9)
    assert normalized_score(name, info.expert_score) == pytest.approx(100.0)
    middle = (info.random_score + info.expert_score) / 2
    assert normalized_score(name, middle) == pytest.approx(50.0)
