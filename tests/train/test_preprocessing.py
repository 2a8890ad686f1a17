"""TD3+BC's state standardisation and IQL's reward scale: the statistics on hand-built data, and
what a training run's losses and evaluation env then see."""
import argparse
import dataclasses

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

import torchrl_duq.train.loop as loop
from torchrl_duq import DUQTransform
from torchrl_duq.envs import make_env
from torchrl_duq.train import RunFiles, TrainConfig, train
from torchrl_duq.train.cli import add_arguments, config_from_args
from torchrl_duq.train.factories import settings_for
from torchrl_duq.train.preprocessing import episode_returns, return_scale, sampled_dataset, state_stats

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

N = 400


@pytest.fixture(scope="module")
def hopper_rollout():
    return make_env("hopper", seed=0).rollout(N, break_when_any_done=False)


def buffer(data):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)))
    rb.extend(data.clone())
    return rb


def tiny(tmp_path, algo, **kwargs):
    defaults = dict(
        algo=algo, dataset="hopper-random", steps=30, batch_size=32, hidden=(16,), eval_interval=15,
        eval_episodes=1, eval_max_steps=20, out_dir=str(tmp_path), progress=False,
    )
    return TrainConfig(**{**defaults, **kwargs})


def transitions(obs, next_obs, reward, done):
    n = len(obs)
    return TensorDict(
        {
            "observation": torch.tensor(obs, dtype=torch.float32),
            "next": {
                "observation": torch.tensor(next_obs, dtype=torch.float32),
                "reward": torch.tensor(reward, dtype=torch.float32).reshape(n, 1),
                "done": torch.tensor(done).reshape(n, 1),
            },
        },
        [n],
    )


def test_state_stats_are_td3bc_mean_and_std_plus_eps():
    states = torch.tensor([[1.0, -2.0], [3.0, -2.0], [5.0, -2.0], [7.0, -2.0]])
    loc, scale = state_stats(states)
    # mean 4; population std sqrt((9 + 1 + 1 + 9) / 4) = sqrt(5); a constant column: 0 + 1e-3
    torch.testing.assert_close(loc, torch.tensor([4.0, -2.0]))
    torch.testing.assert_close(scale, torch.tensor([5.0**0.5 + 1e-3, 1e-3]))
    assert loc.dtype == scale.dtype == torch.float32
    with pytest.raises(ValueError, match=r"\[N, D\] states"):
        state_stats(torch.zeros(3))


def test_episode_returns_split_at_done_at_gaps_and_at_the_end():
    # rows 0-1: one episode ending in done; row 2 starts a new one; row 3 does not start from
    # row 2's next state (a gap: a new episode without a done, as a truncated D4RL episode);
    # rows 3-4 chain and the data ends without a done
    data = transitions(
        obs=[[0.0], [1.0], [10.0], [20.0], [21.0]],
        next_obs=[[1.0], [2.0], [11.0], [21.0], [22.0]],
        reward=[1.0, 2.0, 4.0, 8.0, 16.0],
        done=[False, True, False, False, False],
    )
    assert episode_returns(data).tolist() == [3.0, 4.0, 24.0]
    assert return_scale(episode_returns(data)) == 1000.0 / (24.0 - 3.0)


@pytest.mark.parametrize("gap,returns", [(5e-7, [7.0]), (5e-6, [3.0, 4.0])])
def test_episode_returns_split_at_gaps_beyond_iqls_tolerance(gap, returns):
    # the second row starts gap away from the first row's next state: within IQL's 1e-6 the same
    # episode, beyond it a new one
    data = transitions(obs=[[1.0], [gap]], next_obs=[[0.0], [1.0]], reward=[3.0, 4.0], done=[False, False])
    assert episode_returns(data).tolist() == returns


def test_trajectory_storages_give_their_episodes_one_after_another():
    # TorchRL keeps a trajectory storage as [steps, trajectories]: two trajectories of 3 steps,
    # each one episode, with returns 1 + 2 + 3 and 10 + 20 + 30
    obs = torch.tensor([[0.0, 1.0, 2.0], [10.0, 11.0, 12.0]]).unsqueeze(-1)
    data = TensorDict(
        {
            "observation": obs,
            "next": {
                "observation": obs + 1,
                "reward": torch.tensor([[1.0, 2.0, 3.0], [10.0, 20.0, 30.0]]).unsqueeze(-1),
                "done": torch.tensor([[False, False, True], [False, False, True]]).unsqueeze(-1),
            },
        },
        [2, 3],
    )
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(6, ndim=2))
    rb.extend(data)
    assert rb.storage._storage.shape == torch.Size([3, 2])
    seen = sampled_dataset(rb, ["observation", ("next", "observation"), ("next", "reward"), ("next", "done")])
    assert seen["observation"].reshape(-1).tolist() == [0.0, 1.0, 2.0, 10.0, 11.0, 12.0]
    assert episode_returns(seen).tolist() == [6.0, 60.0]


def test_return_scale_needs_a_spread_of_returns():
    assert return_scale(torch.tensor([-5.0, 15.0])) == 50.0
    with pytest.raises(ValueError, match="span 0.0.*reward_scale=False"):
        return_scale(torch.tensor([7.0, 7.0]))


def test_sampled_dataset_is_what_sampling_gives_and_leaves_the_storage(hopper_rollout):
    rb = buffer(hopper_rollout)
    duq = DUQTransform(n_clusters=4, seed=0).fit(rb)
    rb.append_transform(duq)
    stored = rb.storage._storage.clone()
    data = sampled_dataset(rb, ["observation", ("next", "reward")])
    assert data.batch_size == torch.Size([N])
    # DUQ's shaped reward, in storage order
    torch.testing.assert_close(data["next", "reward"], hopper_rollout["next", "reward"] * duq.weight(hopper_rollout["next", "observation"]).unsqueeze(-1))
    torch.testing.assert_close(data["observation"], hopper_rollout["observation"])
    assert (rb.storage._storage == stored).all()


def hand_returns(data, weights):
    # each episode's sum of shaped rewards (float32, as DUQ shapes them), walking the rollout and
    # cutting after each done
    returns, total = [], 0.0
    shaped = (data["next", "reward"].reshape(-1) * weights).tolist()
    for r, d in zip(shaped, data["next", "done"].reshape(-1).tolist()):
        total += r
        if d:
            returns.append(total)
            total = 0.0
    return returns + [total] if total else returns


def capture_batches(monkeypatch, seen):
    make_update = loop.make_update

    def wrapped(agent, **kwargs):
        inner = make_update(agent, **kwargs)

        def update(batch, update_actor):
            seen.append(batch.clone())
            return inner(batch, update_actor)

        return update

    monkeypatch.setattr(loop, "make_update", wrapped)


def test_td3bc_trains_and_evaluates_on_standardised_states(tmp_path, hopper_rollout, monkeypatch):
    seen, envs = [], []
    capture_batches(monkeypatch, seen)
    evaluate = loop.evaluate
    monkeypatch.setattr(loop, "evaluate", lambda policy, env, **kw: envs.append(env) or evaluate(policy, env, **kw))
    result = train(tiny(tmp_path, "td3bc"), buffer(hopper_rollout))

    states = hopper_rollout["observation"]
    loc = states.double().mean(0)
    scale = states.double().std(0, unbiased=False) + 1e-3
    saved = torch.load(RunFiles(tiny(tmp_path, "td3bc").run_dir()).checkpoint, weights_only=False)["preprocess"]
    assert saved["state_loc"].device.type == "cpu" and saved["state_loc"].dtype == torch.float32
    assert result["preprocess"]["state_loc"] == pytest.approx(loc.tolist(), rel=1e-6)
    assert result["preprocess"]["state_scale"] == pytest.approx(scale.tolist(), rel=1e-6)
    assert "reward_scale" not in result["preprocess"]
    # every batch the losses saw: standardised states, the dataset's own rewards
    index = {tuple(row.tolist()): i for i, row in enumerate(hopper_rollout["action"])}
    for batch in seen[:3]:
        rows = torch.tensor([index[tuple(a.tolist())] for a in batch["action"]])
        for key in ("observation", ("next", "observation")):
            want = ((hopper_rollout[key][rows].double() - loc) / scale).float()
            torch.testing.assert_close(batch[key], want)
        torch.testing.assert_close(batch["next", "reward"], hopper_rollout["next", "reward"][rows])
    # and the evaluation env hands the policy states standardised the same way
    raw = make_env("hopper", seed=3).reset()["observation"]
    envs[0].set_seed(3)
    torch.testing.assert_close(envs[0].reset()["observation"], ((raw.double() - loc) / scale).float())
    assert RunFiles(tiny(tmp_path, "td3bc").run_dir()).read_config()["loss_settings"]["state_norm"] == {"eps": 1e-3}


def test_iql_scales_the_shaped_reward_by_its_return_range(tmp_path, hopper_rollout, monkeypatch):
    seen = []
    capture_batches(monkeypatch, seen)
    rb = buffer(hopper_rollout)
    result = train(tiny(tmp_path, "iql", duq=True, n_clusters=8), rb)
    (duq,) = [t for t in rb.transform if isinstance(t, DUQTransform)]
    returns = hand_returns(hopper_rollout, duq.weight(hopper_rollout["next", "observation"]))
    assert len(returns) > 2
    factor = 1000.0 / (max(returns) - min(returns))
    prep = result["preprocess"]
    assert prep["reward_scale"] == pytest.approx(factor, rel=1e-9)
    assert prep["episodes"] == len(returns) and prep["return_max"] == pytest.approx(max(returns), rel=1e-9)
    assert "state_loc" not in prep
    for batch in seen[:3]:
        # the reward the losses saw: the original one, times its next state's weight, times the scale
        want = batch["next", "reward_original"] * duq.weight(batch["next", "observation"]).unsqueeze(-1) * factor
        torch.testing.assert_close(batch["next", "reward"], want)
    # the buffer itself is not changed: sampling still gives DUQ's reward, unscaled
    sample = rb.sample(8)
    torch.testing.assert_close(sample["next", "reward"], sample["next", "reward_original"] * duq.weight(sample["next", "observation"]).unsqueeze(-1))


def test_a_duq_run_may_take_the_original_rewards_scale(tmp_path, hopper_rollout, monkeypatch):
    # reward_scale_on="original": the scale of the original-reward run, on DUQ's shaped reward
    seen = []
    capture_batches(monkeypatch, seen)
    original = train(tiny(tmp_path, "iql"), buffer(hopper_rollout))
    returns = hand_returns(hopper_rollout, torch.ones(len(hopper_rollout)))
    factor = 1000.0 / (max(returns) - min(returns))
    assert original["preprocess"]["reward_scale"] == pytest.approx(factor, rel=1e-9)
    cfg = tiny(tmp_path, "iql", duq=True, n_clusters=8, reward_scale_on="original")
    assert cfg.run_dir().parent.name == "iql-duq-scale-original"
    seen.clear()
    rb = buffer(hopper_rollout)
    result = train(cfg, rb)
    assert result["preprocess"] == original["preprocess"]
    (duq,) = [t for t in rb.transform if isinstance(t, DUQTransform)]
    for batch in seen[:3]:
        want = batch["next", "reward_original"] * duq.weight(batch["next", "observation"]).unsqueeze(-1) * factor
        torch.testing.assert_close(batch["next", "reward"], want)
    # only a run that scales its reward takes it, and only with its original reward kept
    with pytest.raises(ValueError, match="reward_scale_on='original' sets the reward scale of a run that scales its reward, but this td3bc run does not"):
        TrainConfig(algo="td3bc", dataset="hopper-medium", duq=True, reward_scale_on="original").validate()
    with pytest.raises(ValueError, match="reward_scale_on must be 'shaped' or 'original', got 'both'"):
        TrainConfig(algo="iql", dataset="hopper-medium", duq=True, reward_scale_on="both").validate()
    from torchrl_duq.train.loop import _original_reward_key

    rb = buffer(hopper_rollout)
    rb.append_transform(DUQTransform(n_clusters=8, original_reward_key=None))
    with pytest.raises(ValueError, match="keeps none \\(original_reward_key=None\\)"):
        _original_reward_key(rb)
    # a field added after a run started reads as its default: older runs are the same runs
    old = {k: v for k, v in TrainConfig(algo="iql", duq=True).to_dict().items() if k != "reward_scale_on"}
    assert TrainConfig(algo="iql", duq=True).differences(old) == {}


def test_resumed_run_reuses_its_fitted_preprocessing(tmp_path, hopper_rollout, monkeypatch):
    whole = tiny(tmp_path / "whole", "td3bc", steps=40, eval_interval=20, checkpoint_interval=5)
    expected = train(whole, buffer(hopper_rollout))

    cfg = dataclasses.replace(whole, out_dir=str(tmp_path / "killed"))
    make_update = loop.make_update
    count = []

    def dying(agent, **kwargs):
        inner = make_update(agent, **kwargs)

        def update(batch, update_actor):
            if len(count) == 27:
                raise KeyboardInterrupt
            count.append(1)
            return inner(batch, update_actor)

        return update

    monkeypatch.setattr(loop, "make_update", dying)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, buffer(hopper_rollout))
    monkeypatch.setattr(loop, "make_update", make_update)
    monkeypatch.setattr(loop, "sampled_dataset", lambda *a, **k: pytest.fail("refitted on resume"))
    result = train(cfg, buffer(hopper_rollout))
    assert result["preprocess"] == expected["preprocess"]
    strip = lambda rows: [{k: v for k, v in r.items() if k != "updates_per_s"} for r in rows]  # noqa: E731
    assert strip(RunFiles(cfg.run_dir()).read_evals()) == strip(RunFiles(whole.run_dir()).read_evals())


def test_preprocessing_defaults_follow_each_paper_and_none_is_that_value():
    assert settings_for(TrainConfig(algo="td3bc"))["state_norm"] == {"eps": 1e-3}
    assert settings_for(TrainConfig(algo="iql"))["reward_scale"] == {"multiplier": 1000.0}
    for algo in ("cql", "bcq", "sac"):  # the settings the finished grid runs recorded are unchanged
        assert not {"state_norm", "reward_scale"} & set(settings_for(TrainConfig(algo=algo)))
    assert "state_norm" in settings_for(TrainConfig(algo="cql", state_norm=True))
    assert "reward_scale" not in settings_for(TrainConfig(algo="iql", reward_scale=False))
    # None stands for the paper's choice: the same run as writing it out; a config saved before
    # the fields existed reads as None
    assert TrainConfig(algo="td3bc", state_norm=True).differences(TrainConfig(algo="td3bc").to_dict()) == {}
    assert TrainConfig(algo="td3bc", state_norm=False).differences(TrainConfig(algo="td3bc").to_dict()) == {
        "state_norm": (True, False)
    }
    old = {k: v for k, v in TrainConfig(algo="cql").to_dict().items() if k not in ("state_norm", "reward_scale")}
    assert TrainConfig(algo="cql", state_norm=False, reward_scale=False).differences(old) == {}
    with pytest.raises(ValueError, match="state_norm must be True, False or None"):
        TrainConfig(algo="td3bc", state_norm="yes").validate()


def test_train_command_options():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert config_from_args(parser.parse_args([])) == TrainConfig()
    cfg = config_from_args(parser.parse_args(["--algo", "td3bc", "--no-state-norm", "--reward-scale"]))
    assert (cfg.state_norm, cfg.reward_scale) == (False, True)
    assert not cfg.uses("state_norm") and cfg.uses("reward_scale")
    # the thread flag as the other commands spell it, and as the config's field
    assert [config_from_args(parser.parse_args([flag, "2"])).num_threads for flag in ("--threads", "--num-threads")] == [2, 2]
