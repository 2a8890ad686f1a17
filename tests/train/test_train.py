import dataclasses
import json
import math
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

import torchrl_duq.train.loop as loop
from torchrl_duq.envs import make_env
from torchrl_duq.train import (
    ALGOS,
    ConfigMismatchError,
    DatasetMismatchError,
    RunFiles,
    TrainConfig,
    make_agent,
    make_update,
    train,
)

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

N = 400


def rollout_buffer(name="hopper", n=N, seed=0):
    data = make_env(name, seed=seed).rollout(n, break_when_any_done=False)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n))
    rb.extend(data)
    return rb


@pytest.fixture(scope="module")
def hopper_data():
    return rollout_buffer()


def rows_of(rb):
    """A buffer's transitions as data for a new buffer: without the cluster column a DUQ fit wrote."""
    return rb.storage[:N].exclude(("next", "duq_cluster"))


def tiny(tmp_path, algo="td3bc", **kwargs):
    defaults = dict(
        algo=algo,
        dataset="hopper-random",
        steps=30,
        batch_size=32,
        hidden=(32, 32),
        vae_hidden=(32,),
        eval_interval=15,
        eval_episodes=2,
        eval_max_steps=20,
        out_dir=str(tmp_path),
        progress=False,
    )
    return TrainConfig(**{**defaults, **kwargs})


def counting_updates(steps_seen, die_after=None, make_update=loop.make_update):
    """A make_update that records each update's losses in ``steps_seen`` and is killed after ``die_after`` of them."""

    def wrapped(agent, **kwargs):
        inner = make_update(agent, **kwargs)

        def update(batch, update_actor):
            if len(steps_seen) == die_after:
                raise KeyboardInterrupt(f"killed after {die_after} updates")
            out = inner(batch, update_actor)
            steps_seen.append({k: float(v) for k, v in out.items()})
            return out

        return update

    return wrapped


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_every_algorithm_trains(tmp_path, hopper_data, algo):
    cfg = tiny(tmp_path, algo)
    result = train(cfg, hopper_data)
    files = RunFiles(cfg.run_dir())
    assert files.dir == tmp_path / "hopper" / f"{algo}-original" / "seed0"
    assert result == json.loads(files.result.read_text())
    assert result["algo"] == algo and result["steps"] == 30 and result["all_finite"]
    evals = files.read_evals()
    assert [row["step"] for row in evals] == [15, 30]
    for row in evals:
        assert len(row["returns"]) == 2
        assert np.isfinite(row["score_mean"])
        losses = {k: v for k, v in row.items() if k.startswith("loss_")}
        assert losses and all(np.isfinite(v) for v in losses.values())
    assert result["final_score"] == evals[-1]["score_mean"]
    # the learnt temperature (SAC, CQL) and Lagrange multiplier (CQL) at the end, as the checkpoint holds them
    learnt = {"sac": {"alpha"}, "cql": {"alpha", "alpha_prime"}}.get(algo)
    assert (result["final_coefficients"] and set(result["final_coefficients"])) == (learnt or None)
    ckpt = torch.load(files.dir / "checkpoint.pt", weights_only=False)
    for name in learnt or ():
        assert result["final_coefficients"][name] == pytest.approx(float(ckpt["loss"][f"log_{name}"].exp()), rel=1e-6)
        assert result["final_coefficients"][name] != 1.0  # it moved from its start, exp(0)
    config = files.read_config()
    assert config["algo"] == algo and config["dataset_size"] == N and config["env"] == "hopper"
    # One row per evaluation in the TorchRL CSV logger's files.
    assert len((files.dir / "logs" / "scalars" / "score_mean.csv").read_text().splitlines()) == 2


def test_a_run_moved_with_its_checkpoint_logs_into_its_new_directory(tmp_path, hopper_data, monkeypatch):
    import shutil

    cfg = tiny(tmp_path / "here", checkpoint_interval=5)
    monkeypatch.setattr(loop, "make_update", counting_updates([], die_after=22))
    with pytest.raises(KeyboardInterrupt):
        train(cfg, hopper_data)
    monkeypatch.setattr(loop, "make_update", counting_updates([]))
    shutil.move(tmp_path / "here", tmp_path / "there")  # as a run copied elsewhere with its checkpoint
    moved = tiny(tmp_path / "there")
    assert train(moved, hopper_data)["steps"] == 30
    # both evaluations' rows in the moved run's CSV log; the old directory is not made again
    log = RunFiles(moved.run_dir()).dir / "logs" / "scalars" / "score_mean.csv"
    assert [line.split(",")[0] for line in log.read_text().splitlines()] == ["15", "30"]
    assert not (tmp_path / "here").exists()


def test_update_trains_each_parameter_group(hopper_data):
    torch.manual_seed(0)
    cfg = tiny(".", "td3bc")
    agent = make_agent(cfg.validate(), make_env("hopper").action_spec, 11)
    update = make_update(agent)
    actor = [p.detach().clone() for p in agent.optimizers["actor"].param_groups[0]["params"]]
    critic = [p.detach().clone() for p in agent.optimizers["critic"].param_groups[0]["params"]]
    update(hopper_data.sample(32), False)
    # A delayed step moves the critic only.
    assert all(torch.equal(a, p) for a, p in zip(actor, agent.optimizers["actor"].param_groups[0]["params"]))
    assert not all(torch.equal(a, p) for a, p in zip(critic, agent.optimizers["critic"].param_groups[0]["params"]))
    update(hopper_data.sample(32), True)
    assert not all(torch.equal(a, p) for a, p in zip(actor, agent.optimizers["actor"].param_groups[0]["params"]))


def test_td3bcs_delayed_steps_leave_the_actor_loss_out_and_train_as_the_full_loss(hopper_data):
    # TorchRL's TD3+BC script runs qvalue_loss alone on the steps between actor updates; the
    # loss's forward computed the actor's loss there too, only to drop it
    cfg = tiny(".", "td3bc").validate()
    spec = make_env("hopper").action_spec
    torch.manual_seed(0)
    ours = make_agent(cfg, spec, 11)
    torch.manual_seed(0)
    full = dataclasses.replace(make_agent(cfg, spec, 11), critic_loss=None)
    actor_losses, actor_loss = [], ours.loss.actor_loss
    ours.loss.actor_loss = lambda td: actor_losses.append(1) or actor_loss(td)
    batches = [hopper_data.sample(32) for _ in range(6)]
    runs = []
    for agent in (ours, full):
        update, rows, given = make_update(agent, keep_priority=True), [], [b.clone() for b in batches]
        torch.manual_seed(1)
        for i, batch in enumerate(given):
            rows.append(update(batch, i % 2 == 0))
            if i % 2 == 0:
                agent.updater.step()
        runs.append((rows, given, torch.get_rng_state()))
    assert len(actor_losses) == 3  # steps 0, 2 and 4 only
    (rows, given, _), (full_rows, full_given, _) = runs
    assert [sorted(r.keys()) for r in rows] == [["loss_actor", "loss_qvalue"], ["loss_qvalue"]] * 3
    for r, f in zip(rows, full_rows):  # the same losses, to the bit...
        assert all(torch.equal(r[k], f[k]) for k in r.keys())
    for b, f in zip(given, full_given):  # ...the same TD errors for a prioritized buffer...
        assert torch.equal(b["td_error"], f["td_error"]) and b["td_error"].shape == (32,)
    for (name, a), b in zip(ours.loss.state_dict().items(), full.loss.state_dict().values()):  # ...and weights
        assert torch.equal(a, b), name
    assert torch.equal(runs[0][2], runs[1][2])  # the same draws: later steps' noise is unchanged


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_the_loop_steps_every_optimiser_and_the_targets(tmp_path, hopper_data, monkeypatch, algo):
    # the loop's own bookkeeping: every optimiser steps each update but the actor's, which (with
    # the target update) steps every actor_every updates (TD3+BC's delay), and every group moves
    agents, make = [], loop.make_agent

    def spying(*args, **kwargs):
        agent = make(*args, **kwargs)
        agent.steps = {name: 0 for name in agent.optimizers}
        for name, opt in agent.optimizers.items():
            opt.register_step_post_hook(lambda opt, a, k, name=name: agent.steps.__setitem__(name, agent.steps[name] + 1))
        agent.target_steps, target_step = [], agent.updater.step
        agent.updater.step = lambda: agent.target_steps.append(sum(agent.steps.values())) or target_step()
        agent.start = {n: [p.detach().clone() for g in o.param_groups for p in g["params"]] for n, o in agent.optimizers.items()}
        agents.append(agent)
        return agent

    monkeypatch.setattr(loop, "make_agent", spying)
    train(tiny(tmp_path, algo, steps=6, eval_interval=6, eval_episodes=1), hopper_data)
    (agent,) = agents
    every = agent.actor_every
    assert every == (2 if algo == "td3bc" else 1)
    assert agent.steps == {n: (math.ceil(6 / every) if n == "actor" else 6) for n in agent.optimizers}
    # the target follows each actor step, after it: updates 1, 3, 5 (every 2) or each update
    per_update = len(agent.optimizers) - 1
    assert agent.target_steps == [
        sum(per_update + (j % every == 0) for j in range(i + 1)) for i in range(6) if i % every == 0
    ]
    for name, opt in agent.optimizers.items():
        now = [p for g in opt.param_groups for p in g["params"]]
        assert all(not torch.equal(a, b) for a, b in zip(agent.start[name], now)), name


LOSS_KEYS = {
    "bcq": {"actor": ("loss_actor",), "critic": ("loss_qvalue",), "vae": ("loss_vae",)},
    # TorchRL's loss_actor_bc is the behaviour-cloning warm-up of its example; d3rlpy's CQL has none
    "cql": {"actor": ("loss_actor",), "critic": ("loss_qvalue", "loss_cql"), "alpha": ("loss_alpha",),
            "alpha_prime": ("loss_alpha_prime",)},
    "iql": {"actor": ("loss_actor",), "critic": ("loss_qvalue", "loss_value")},
    "sac": {"actor": ("loss_actor",), "critic": ("loss_qvalue",), "alpha": ("loss_alpha",)},
    "td3bc": {"actor": ("loss_actor",), "critic": ("loss_qvalue",)},
}


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_each_optimiser_minimises_the_loss_terms_of_its_parameters(hopper_data, algo):
    # dropping a term (CQL trained without loss_cql) or giving a group another's parameters
    # trained another algorithm without any test noticing
    torch.manual_seed(0)
    agent = make_agent(tiny(".", algo).validate(), make_env("hopper").action_spec, 11)
    assert agent.loss_keys == LOSS_KEYS[algo]
    out = agent.loss(hopper_data.storage[:64].clone())
    terms = sorted(k for k in out.keys() if k.startswith("loss_") and k != "loss_actor_bc")
    assert sorted(k for keys in agent.loss_keys.values() for k in keys) == terms  # each term once
    groups = {n: [p for g in opt.param_groups for p in g["params"]] for n, opt in agent.optimizers.items()}
    ids = [id(p) for params in groups.values() for p in params]
    assert len(ids) == len(set(ids))  # disjoint groups...
    assert set(ids) == {id(p) for p in agent.loss.parameters() if p.requires_grad}  # ...covering every parameter
    # one backward of the summed terms moves each group as its own terms alone would
    total = sum(out[k] for keys in agent.loss_keys.values() for k in keys)
    for name, params in groups.items():
        own = sum(out[k] for k in agent.loss_keys[name])
        for a, b in zip(torch.autograd.grad(total, params, retain_graph=True),
                        torch.autograd.grad(own, params, retain_graph=True)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.parametrize("algo", ["sac", "td3bc"])
def test_evaluation_rows_hold_the_intervals_numbers(tmp_path, hopper_data, monkeypatch, algo):
    # what Table 1 is made of: each row's epoch, returns, scores and interval-mean losses (each
    # over the updates that computed it: TD3+BC's actor loss over its actor steps)
    from torchrl_duq.envs import normalized_score

    seen = []
    monkeypatch.setattr(loop, "make_update", counting_updates(seen))
    cfg = tiny(tmp_path, algo)
    train(cfg, hopper_data)
    evals = RunFiles(cfg.run_dir()).read_evals()
    assert [row["step"] for row in evals] == [15, 30] and len(seen) == 30
    for i, row in enumerate(evals):
        assert row["epoch"] == row["step"] * 32 / N
        returns = torch.tensor(row["returns"], dtype=torch.float64)
        assert row["return_mean"] == pytest.approx(float(returns.mean()), rel=1e-6)
        assert row["return_std"] == pytest.approx(float(returns.std(unbiased=False)), rel=1e-5, abs=1e-6)
        scores = normalized_score("hopper", row["returns"])
        assert row["score_mean"] == pytest.approx(float(torch.as_tensor(scores).double().mean()), rel=1e-6)
        interval = seen[15 * i : 15 * (i + 1)]
        keys = [k for ks in LOSS_KEYS[algo].values() for k in ks]
        assert sorted(k for k in row if k.startswith("loss_")) == sorted(keys)
        for key in keys:
            computed = [u[key] for u in interval if key in u]
            # TD3+BC's actor steps are the even ones: 8 of steps 0-14, 7 of 15-29
            assert len(computed) == (15 if algo == "sac" or key != "loss_actor" else [8, 7][i])
            assert row[key] == pytest.approx(np.mean(computed), rel=1e-5)


def test_evaluation_is_deterministic_and_seeded():
    from torchrl.envs.utils import ExplorationType, exploration_type

    from torchrl_duq.train.loop import evaluate

    env = make_env("hopper")
    agent = make_agent(TrainConfig(algo="sac", hidden=(16,)).validate(), env.action_spec, 11)
    modes = []

    def policy(td):
        modes.append(exploration_type())
        return agent.policy(td)

    first = evaluate(policy, env, episodes=2, max_steps=30, seed=7)
    assert set(modes) == {ExplorationType.DETERMINISTIC}
    assert evaluate(agent.policy, env, episodes=2, max_steps=30, seed=7) == first
    assert evaluate(agent.policy, env, episodes=2, max_steps=30, seed=8) != first


def cql_qvalue_loss(data, log_alpha, **loss_kwargs):
    torch.manual_seed(0)
    cfg = TrainConfig(algo="cql", hidden=(16,), loss_kwargs=loss_kwargs).validate()
    agent = make_agent(cfg, make_env("hopper").action_spec, 11)
    with torch.no_grad():
        agent.loss.log_alpha.fill_(log_alpha)
    torch.manual_seed(1)
    return agent.loss(data.clone())["loss_qvalue"].item()


def test_cql_target_has_no_entropy_term(hopper_data):
    # d3rlpy's CQL (soft_q_backup=False): the temperature does not enter the critic's target
    data = hopper_data.storage[:64]
    assert cql_qvalue_loss(data, 0.0) == cql_qvalue_loss(data, 3.0)
    # the soft (SAC) backup does depend on it: the check above can fail
    assert cql_qvalue_loss(data, 0.0, deterministic_backup=False) != cql_qvalue_loss(
        data, 3.0, deterministic_backup=False
    )


def test_cql_penalty_is_d3rlpys(hopper_data):
    # d3rlpy's CQL (weight 5, threshold 10) averages logsumexp_i - Q_i over the Q nets;
    # TorchRL's CQLLoss sums them, so our defaults halve both to give d3rlpy's loss
    torch.manual_seed(0)
    cfg = TrainConfig(algo="cql", hidden=(16,)).validate()
    agent = make_agent(cfg, make_env("hopper").action_spec, 11)
    loss = agent.loss
    with torch.no_grad():
        loss.log_alpha_prime.fill_(math.log(0.7))
    td = hopper_data.storage[:64].clone()
    out = loss(td)
    # per-state logsumexp - Q of each Q net, from TorchRL's own terms (weight times the gap)
    gaps = torch.stack([td["cql_q1_loss"], td["cql_q2_loss"]]) / loss.min_q_weight
    d3rlpy_gap = 5.0 * gaps.mean(0).mean() - 10.0
    torch.testing.assert_close(out["loss_cql"], 0.7 * d3rlpy_gap.detach())
    # the multiplier's loss is half of d3rlpy's -alpha' * gap: one Adam step moves it the same
    steps = []
    for objective in (lambda: out["loss_alpha_prime"], lambda: -loss.log_alpha_prime.exp() * d3rlpy_gap.detach()):
        with torch.no_grad():
            loss.log_alpha_prime.fill_(math.log(0.7))
        adam = torch.optim.Adam([loss.log_alpha_prime], lr=1e-4)
        adam.zero_grad()
        objective().backward(retain_graph=True)
        adam.step()
        steps.append(loss.log_alpha_prime.item() - math.log(0.7))
    assert steps[0] == pytest.approx(steps[1], rel=1e-6) and steps[0] != 0.0
    assert agent.settings["min_q_weight"] == 2.5 and agent.settings["lagrange_thresh"] == 5.0


def test_cql_target_is_d3rlpys(hopper_data):
    # d3rlpy (soft_q_backup=False): y = r + gamma (1 - terminated) min_j Q'_j(s', tanh(mu(s'))), the
    # policy's mean, so the critic's loss is the same for any seed; TorchRL's CQLLoss samples a'
    torch.manual_seed(0)
    cfg = TrainConfig(algo="cql", hidden=(16,)).validate()
    agent = make_agent(cfg, make_env("hopper").action_spec, 11)
    loss = agent.loss
    data = hopper_data.storage[:64].clone()
    data["next", "terminated"][::3] = True  # a third of the rows end their episode
    with torch.no_grad():
        for p in loss.target_qvalue_network_params.values(True, True):
            p.add_(0.1 * torch.randn_like(p))  # targets apart from the live nets
    losses = []
    for seed in (1, 2):
        torch.manual_seed(seed)
        td = data.clone()
        losses.append(loss(td)["loss_qvalue"])
    assert losses[0] == losses[1]
    # by hand: the actor's mean action at s', both target Q nets, the min, the discount
    nxt = data["next"]
    with torch.no_grad():
        with loss.actor_network_params.to_module(loss.actor_network):
            loc, _ = loss.actor_network.module[0].module(nxt["observation"])
        action = torch.tanh(loc)
        qs = []
        for i in range(2):
            params = loss.target_qvalue_network_params[i]
            with params.to_module(loss.qvalue_network):
                qs.append(loss.qvalue_network(nxt.clone().set("action", action))["state_action_value"])
        target = nxt["reward"] + cfg.gamma * (~nxt["terminated"]).float() * torch.minimum(*qs)
    preds = torch.stack([td["pred_q1"], td["pred_q2"]])  # the live Q nets at (s, a), [2, 64, 1]
    expected = ((preds - target) ** 2).sum(0).mean()
    torch.testing.assert_close(losses[1], expected)
    assert agent.settings["target_action"] == "mean"


def test_cql_actor_head_is_d3rlpys():
    # d3rlpy's squashed Gaussian: std = exp(clamp(log_std, -20, 2)); SAC keeps the biased softplus
    # its runs were made with
    spec = make_env("hopper").action_spec
    cql = make_agent(TrainConfig(algo="cql", hidden=(16,)).validate(), spec, 11)
    pre = torch.tensor([[0.0, 0.0, 0.0, -50.0, 0.0, 50.0]])  # loc 0, log-std pre-activations
    _, scale = cql.loss.actor_network.module[0].module[1](pre)
    torch.testing.assert_close(scale, torch.tensor([[math.exp(-20.0), 1.0, math.exp(2.0)]]))
    assert cql.settings["actor_log_std_range"] == [-20.0, 2.0]
    sac = make_agent(TrainConfig(algo="sac", hidden=(16,)).validate(), spec, 11)
    _, scale = sac.loss.actor_network.module[0].module[1](pre)
    assert scale[0, 0] == pytest.approx(0.01, abs=1e-4) and scale[0, 2] > 50  # no cap
    assert "actor_log_std_range" not in sac.settings


def test_iql_actor_is_d3rlpys(hopper_data):
    # d3rlpy's (and the IQL authors') actor: N(tanh(mu(s)), sigma) with one learned log-std per
    # action dimension, in [-5, 2] by a sigmoid, no tanh on the samples: the actor loss scores
    # dataset actions with the Gaussian's log-probability, finite at the bounds
    torch.manual_seed(0)
    agent = make_agent(TrainConfig(algo="iql", hidden=(16,)).validate(), make_env("hopper").action_spec, 11)
    actor = agent.loss.actor_network
    data = hopper_data.storage[:32].clone()
    data["action"][0] = torch.tensor([1.0, -1.0, 1.0])  # at the bounds
    with agent.loss.actor_network_params.to_module(actor):
        mu = actor.module[0].module[0](data["observation"])
        dist = actor.get_dist(data.clone())
    sigma = math.exp(-5.0 + 0.5 * 7.0)  # the parameter starts at 0: halfway
    expected = torch.distributions.Normal(torch.tanh(mu), sigma).log_prob(data["action"]).sum(-1)
    torch.testing.assert_close(dist.log_prob(data["action"]), expected)
    assert torch.isfinite(expected[0]) and expected[0] > -100
    torch.testing.assert_close(dist.deterministic_sample, torch.tanh(mu))
    with agent.loss.actor_network_params.to_module(actor):
        actor.module[0].module[1].log_std.data.fill_(-100.0)  # the sigmoid's floor: exp(-5)
        floor = actor.get_dist(data.clone()).base_dist.scale
    torch.testing.assert_close(floor, torch.full_like(floor, math.exp(-5.0)))
    assert agent.settings["actor_log_std_range"] == [-5.0, 2.0]


def test_bcq_follows_d3rlpy():
    # d3rlpy's BCQ (the paper's library): n_action_samples=100 in the target and for the
    # evaluation action, a 256x256 VAE (its default encoder)
    cfg = TrainConfig(algo="bcq", dataset="hopper-medium").validate()
    agent = make_agent(cfg, make_env("hopper").action_spec, 11)
    assert (agent.policy.num_samples, agent.loss.num_samples) == (100, 100)
    vae_layers = [m for m in agent.loss.vae_network.encoder.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in vae_layers][:2] == [(14, 256), (256, 256)]
    # Fujimoto's reference settings stay one config away
    fujimoto = TrainConfig(algo="bcq", dataset="hopper-medium", vae_hidden=(750, 750), loss_kwargs={"num_samples": 10})
    agent = make_agent(fujimoto.validate(), make_env("hopper").action_spec, 11)
    assert (agent.policy.num_samples, agent.loss.num_samples) == (100, 10)


def test_resume_continues_from_checkpoint(tmp_path, hopper_data):
    first = train(tiny(tmp_path, steps=15), hopper_data)
    files = RunFiles(tiny(tmp_path).run_dir())
    evals_before = files.read_evals()
    assert first["steps"] == 15 and len(evals_before) == 1
    assert torch.load(files.checkpoint, weights_only=False)["step"] == 15
    result = train(tiny(tmp_path, steps=45), hopper_data)
    evals = files.read_evals()
    assert [row["step"] for row in evals] == [15, 30, 45]
    assert evals[0] == evals_before[0]
    assert result["steps"] == 45 and result["n_evals"] == 3
    # A finished run is not run again.
    assert train(tiny(tmp_path, steps=45), hopper_data) == result


def test_a_result_without_its_last_row_is_made_again_from_the_checkpoint(tmp_path, hopper_data):
    # a copy of the folder taken while the run wrote its end (git add reads evals.jsonl before
    # result.json) held the result and not its row: the sweep skipped the run for good, and the
    # report left it out of Table 1 without a word
    from torchrl_duq.report import collect_runs
    from torchrl_duq.sweep import run_standing

    cfg = tiny(tmp_path, steps=30)
    first = train(cfg, hopper_data)
    files = RunFiles(cfg.run_dir())
    rows = files.read_evals()
    files.write_evals(rows[:-1])  # as the copy holds them
    assert files.finished_result(30) is None and files.status() == "interrupted"
    assert run_standing(cfg.validate()) == ("unfinished", {})
    assert collect_runs(tmp_path)[0]["result"] is None
    again = train(cfg, hopper_data)  # from the checkpoint at step 30: the last evaluation again
    strip = lambda r: {k: v for k, v in r.items() if k not in ("train_wall_s_this_session", "code_version")}  # noqa: E731
    assert strip(again) == strip(first)
    assert [loop._same_row(a, b) for a, b in zip(files.read_evals(), rows)] == [True, True]
    assert run_standing(cfg.validate()) == ("finished", {}) and collect_runs(tmp_path)[0]["result"]["steps"] == 30
    # extended past the budget since, and stopped after a later evaluation: still finished at 30
    # for the sweep (it once failed it: a checkpoint beyond its steps), progress for the report
    files.write_evals(rows + [{**rows[-1], "step": 45}])
    assert files.finished_result(30) == files.read_result() and files.finished_result(31) is None
    assert run_standing(cfg.validate()) == ("finished", {}) and collect_runs(tmp_path)[0]["result"] is None


def test_a_budget_extended_from_between_evaluations_keeps_the_later_rows_episodes(tmp_path, hopper_data, monkeypatch):
    # the evaluation seed follows the step's slot, not the row count: a run finished at 20 of
    # eval_interval 15 (rows at 15 and 20), then extended to 45, evaluates 30 and 45 on the
    # episodes a fresh 45-step run does (the row at 20 used to shift them)
    seeds = []
    evaluate = loop.evaluate
    monkeypatch.setattr(loop, "evaluate", lambda *a, **kw: seeds.append(kw["seed"]) or evaluate(*a, **kw))
    fresh = tiny(tmp_path / "fresh", steps=45)
    train(fresh, hopper_data)
    assert seeds == [1000, 2000, 3000]  # seed 0's rows 1, 2, 3, as before the change
    seeds.clear()
    train(tiny(tmp_path / "extended", steps=20), hopper_data)
    train(tiny(tmp_path / "extended", steps=45), hopper_data)
    assert seeds == [1000, 2000, 2000, 3000]
    rows = RunFiles(tiny(tmp_path / "extended").run_dir()).read_evals()
    expected = RunFiles(fresh.run_dir()).read_evals()
    assert [r["step"] for r in rows] == [15, 20, 30, 45]
    # td3bc evaluates without drawing from torch's generator: the same training, the same episodes
    assert [r["returns"] for r in rows[2:]] == [r["returns"] for r in expected[1:]]


def test_killed_run_keeps_finished_evaluations(tmp_path, hopper_data, monkeypatch):
    calls = []
    evaluate = loop.evaluate

    def dying_evaluate(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt("killed")
        return evaluate(*args, **kwargs)

    monkeypatch.setattr(loop, "evaluate", dying_evaluate)
    with pytest.raises(KeyboardInterrupt):
        train(tiny(tmp_path, steps=45), hopper_data)
    files = RunFiles(tiny(tmp_path).run_dir())
    kept = files.read_evals()
    assert [row["step"] for row in kept] == [15] and files.status() == "interrupted"
    monkeypatch.setattr(loop, "evaluate", evaluate)
    steps_seen = []
    monkeypatch.setattr(loop, "make_update", counting_updates(steps_seen))
    result = train(tiny(tmp_path, steps=45), hopper_data)
    assert len(steps_seen) == 30  # resumed at step 15
    assert files.read_evals()[0] == kept[0]
    assert result["n_evals"] == 3 and files.status() == "finished"


def lose_checkpoint(cfg, keep_rows):
    """The run directory as a copy without its checkpoint (e.g. committed run files on a fresh machine)."""
    files = RunFiles(cfg.run_dir())
    rows = files.read_evals()
    files.checkpoint.unlink()
    files.result.unlink()
    files.write_evals(rows[:keep_rows])
    return files, rows


def without_timing(rows):
    return [{k: v for k, v in row.items() if k != "updates_per_s"} for row in rows]


def test_a_restart_killed_while_it_keeps_the_earlier_rows_keeps_their_config(tmp_path, hopper_data, monkeypatch):
    # the earlier training's config is written before its rows: once the rows are kept, the next
    # start takes them as kept and never writes the config again (config.json is then this
    # training's), so a kill between the two lost it
    cfg = tiny(tmp_path, steps=45)
    train(cfg, hopper_data)
    files, whole = lose_checkpoint(cfg, keep_rows=2)
    earlier = json.loads(files.config.read_text())
    write_evals = RunFiles.write_evals

    def killed_at_the_rows(self, rows, path=None):
        if path == files.previous:
            raise KeyboardInterrupt("killed while keeping the earlier rows")
        return write_evals(self, rows, path)

    monkeypatch.setattr(RunFiles, "write_evals", killed_at_the_rows)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, hopper_data)
    monkeypatch.setattr(RunFiles, "write_evals", write_evals)
    assert json.loads(files.previous_config.read_text()) == earlier and not files.previous.exists()
    assert without_timing(files.read_evals()) == without_timing(whole[:2])  # still where they were
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(loop, "make_update", counting_updates([], die_after=10))
        with pytest.raises(KeyboardInterrupt):
            train(cfg, hopper_data)
    assert without_timing(files.read_previous()) == without_timing(whole[:2])
    assert json.loads(files.previous_config.read_text()) == earlier


def test_a_checkpoint_a_full_disk_cuts_short_is_named_and_the_last_one_kept(tmp_path, hopper_data, monkeypatch):
    # torch.save reports a short write as "RuntimeError: [enforce fail at inline_container.cc:672] .
    # unexpected pos 39040 vs 38932", which said nothing of the disk
    cfg = tiny(tmp_path, steps=15)
    train(cfg, hopper_data)
    files = RunFiles(cfg.run_dir())
    before = files.checkpoint.read_bytes()

    def short_write(obj, path):
        Path(path).write_bytes(b"PK")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 39040 vs 38932")

    monkeypatch.setattr(torch, "save", short_write)
    with pytest.raises(OSError, match=r"checkpoint.pt could not be written \(\[enforce fail.*\); \d+ MiB are free on its disk, and a "
                       r"full disk gives this error\. The previous checkpoint is as it was"):
        files.save_checkpoint({"step": 16})
    assert files.checkpoint.read_bytes() == before and not list(files.dir.glob(".*.tmp"))
    # another error of torch's is its own, not a full disk's
    monkeypatch.setattr(torch, "save", lambda obj, path: (_ for _ in ()).throw(RuntimeError("CUDA error: an illegal memory access")))
    with pytest.raises(RuntimeError, match="^CUDA error: an illegal memory access$"):
        files.save_checkpoint({"step": 16})
    assert files.checkpoint.read_bytes() == before and not list(files.dir.glob(".*.tmp"))


def test_a_restart_from_step_0_moves_the_earlier_trainings_logs_aside(tmp_path, hopper_data):
    # TorchRL's CSV logger appends: logs/ held both trainings' lines, steps 15, 30, 45, 15, ...
    cfg = tiny(tmp_path, steps=45)
    train(cfg, hopper_data)
    run_dir = cfg.run_dir()
    csv = lambda folder: [line.split(",")[0] for line in (folder / "scalars" / "score_mean.csv").read_text().split()]  # noqa: E731
    assert csv(run_dir / "logs") == ["15", "30", "45"]
    for attempt in ("logs.previous", "logs.previous.1"):
        lose_checkpoint(cfg, keep_rows=3)
        train(cfg, hopper_data)
        assert csv(run_dir / "logs") == ["15", "30", "45"] and csv(run_dir / attempt) == ["15", "30", "45"]
    # a resume from the checkpoint logs on into logs/
    train(tiny(tmp_path, steps=60), hopper_data)
    assert csv(run_dir / "logs") == ["15", "30", "45", "60"] and not (run_dir / "logs.previous.2").exists()


def test_a_restart_from_step_0_moves_the_earlier_result_aside(tmp_path, hopper_data, monkeypatch):
    # a copy with the result but not its row, and no checkpoint, trains again from step 0; killed
    # after its own row at that step and before its result, the earlier result read as its own
    cfg = tiny(tmp_path, steps=30)
    first = train(cfg, hopper_data)
    files = RunFiles(cfg.run_dir())
    rows = files.read_evals()
    files.checkpoint.unlink()
    files.write_evals(rows[:-1])
    assert files.status() == "restart"
    monkeypatch.setattr(loop, "_learnt_coefficients", lambda loss: (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):  # stopped between the last row and the result
        train(cfg, hopper_data)
    monkeypatch.undo()
    assert [row["step"] for row in files.read_evals()] == [15, 30] and files.finished_result(30) is None
    assert json.loads(files.previous_result.read_text()) == first and files.status() == "interrupted"
    again = train(cfg, hopper_data)  # from its checkpoint at 30: its result, the earlier one set aside
    assert files.finished_result(30) == again and again["final_score"] == first["final_score"]
    assert again["previous_evals"] == {"rows": 1, "reproduced": 1} and not files.previous_result.exists()
    # a second restart keeps the next one apart, and one that has not re-done its rows keeps it
    for kept in ("result.previous.json", "result.previous.1.json"):
        files.checkpoint.unlink(missing_ok=True)
        files.write_evals(rows[:1])
        files.write_json(files.result, first)  # (its row lost, as above)
        monkeypatch.setattr(loop, "make_update", counting_updates([], die_after=5))
        with pytest.raises(KeyboardInterrupt):
            train(cfg, hopper_data)
        monkeypatch.undo()
        assert json.loads((files.dir / kept).read_text()) == first and not files.result.exists()


def test_a_restart_extending_a_run_past_its_budget_reproduces_its_result_there(tmp_path, hopper_data, monkeypatch):
    # a run finished at 30, copied without its checkpoint and extended to 60: stopped at 45 once
    # it had reproduced the rows to 30, the earlier result is the run's at 30 again (aside, a
    # sweep of 30 steps failed the run: a checkpoint beyond its steps)
    from torchrl_duq.sweep import run_standing

    cfg = tiny(tmp_path, steps=30)
    first = train(cfg, hopper_data)
    files = RunFiles(cfg.run_dir())
    files.checkpoint.unlink()
    monkeypatch.setattr(loop, "make_update", counting_updates([], die_after=50))
    with pytest.raises(KeyboardInterrupt):
        train(tiny(tmp_path, steps=60), hopper_data)
    monkeypatch.undo()
    assert [row["step"] for row in files.read_evals()] == [15, 30, 45] and not files.previous_result.exists()
    assert files.finished_result(30) == first and run_standing(cfg.validate()) == ("finished", {})
    assert train(cfg, hopper_data) == first
    longer = train(tiny(tmp_path, steps=60), hopper_data)
    assert longer["steps"] == 60 and longer["previous_evals"] == {"rows": 2, "reproduced": 2}


def test_an_unreadable_earlier_result_stays_aside_and_training_goes_on(tmp_path):
    # a result.previous.json cut by an edit, or of another shape, is not put back and does not
    # stop the training at an evaluation (its own result.json is written at its end)
    files = RunFiles(tmp_path / "run")
    files.dir.mkdir()
    rows = [{"step": 15, "score_mean": 1.0, "return_mean": 2.0}]
    for text in ('{"steps": 15, "final_sc', '[15]', '{"final_score": 1.0}'):
        files.previous_result.write_text(text)
        loop._restore_earlier_result(files, rows)
        assert files.previous_result.read_text() == text and not files.result.exists()


def test_run_restarted_without_checkpoint_reproduces_and_keeps_its_earlier_evaluations(tmp_path, hopper_data):
    cfg = tiny(tmp_path, steps=45)
    train(cfg, hopper_data)
    files, whole = lose_checkpoint(cfg, keep_rows=2)
    assert files.status() == "restart"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(loop, "make_update", counting_updates([], die_after=10))
        with pytest.raises(KeyboardInterrupt):
            train(cfg, hopper_data)
    # killed before its first evaluation: evals.jsonl holds only the restart's rows (none yet)
    assert files.read_evals() == [] and without_timing(files.read_previous()) == without_timing(whole[:2])
    assert not files.checkpoint.exists() and files.status() == "restart"  # the earlier rows still mark it

    steps_seen = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(loop, "make_update", counting_updates(steps_seen, die_after=20))
        with pytest.raises(KeyboardInterrupt):
            train(cfg, hopper_data)
    # killed after re-doing one of the two rows: the earlier training's rows are all still there
    assert without_timing(files.read_previous()) == without_timing(whole[:2])
    assert without_timing(files.read_evals()) == without_timing(whole[:1])
    assert json.loads(files.previous_config.read_text())["code_version"]  # the config that made them

    result = train(cfg, hopper_data)  # resumes the restart from its checkpoint at step 20
    assert without_timing(files.read_evals()) == without_timing(whole)
    assert result["previous_evals"] == {"rows": 2, "reproduced": 2}
    assert not files.previous.exists() and not files.previous_config.exists()  # all re-done, all the same
    assert files.status() == "finished"


def restart_cut_off_without_checkpoint(cfg, hopper_data, die_after):
    """Restarts ``cfg`` and kills it after ``die_after`` updates, then loses its checkpoint too."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(loop, "make_update", counting_updates([], die_after=die_after))
        with pytest.raises(KeyboardInterrupt):
            train(cfg, hopper_data)
    files = RunFiles(cfg.run_dir())
    files.checkpoint.unlink(missing_ok=True)
    return files


def test_restart_cut_off_without_checkpoint_adds_the_rows_beyond_the_earlier_ones(tmp_path, hopper_data):
    cfg = tiny(tmp_path, steps=45)
    train(cfg, hopper_data)
    files, whole = lose_checkpoint(cfg, keep_rows=1)
    # the restart re-does the first row and adds the second, then is cut off without checkpoint
    files = restart_cut_off_without_checkpoint(cfg, hopper_data, die_after=35)
    assert without_timing(files.read_previous()) == without_timing(whole[:1])
    assert without_timing(files.read_evals()) == without_timing(whole[:2])

    # the next restart finds the two trainings one: the earlier rows now reach step 30
    files = restart_cut_off_without_checkpoint(cfg, hopper_data, die_after=5)
    assert files.read_evals() == []
    assert without_timing(files.read_previous()) == without_timing(whole[:2])
    assert not list(files.dir.glob("evals.previous.*.jsonl"))

    result = train(cfg, hopper_data)
    assert result["previous_evals"] == {"rows": 2, "reproduced": 2}
    assert without_timing(files.read_evals()) == without_timing(whole)
    assert not files.previous.exists()


def test_rows_kept_apart_twice_stay_in_one_file(tmp_path):
    # a run killed after keeping another training's rows apart, before rewriting the file they
    # came from, keeps the same rows again when resumed: they stay where they are
    files = RunFiles(tmp_path)
    rows, other = [{"step": 15, "score_mean": 1.5}], [{"step": 15, "score_mean": 2.5}]
    first = loop._keep_apart(files, rows, {"seed": 0})
    assert loop._keep_apart(files, rows, {"seed": 0}) == first == tmp_path / "evals.previous.1.jsonl"
    assert loop._keep_apart(files, other, {"seed": 1}) == tmp_path / "evals.previous.2.jsonl"
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "config.previous.1.json", "config.previous.2.json", "evals.previous.1.jsonl", "evals.previous.2.jsonl"]
    assert files._read_rows(first) == rows and json.loads((tmp_path / "config.previous.2.json").read_text()) == {"seed": 1}


def test_restart_cut_off_without_checkpoint_that_differs_keeps_its_rows_apart(tmp_path, hopper_data):
    cfg = tiny(tmp_path, steps=45)
    train(cfg, hopper_data)
    files, whole = lose_checkpoint(cfg, keep_rows=1)
    files = restart_cut_off_without_checkpoint(cfg, hopper_data, die_after=35)
    # the cut-off restart's rows, as another machine would have made them
    other = [dict(row, score_mean=row["score_mean"] + 1.0) for row in files.read_evals()]
    files.write_evals(other)
    config = files.read_config()

    with pytest.warns(RuntimeWarning, match=r"cut off at step 30, did not reproduce .*2 rows are kept in evals\.previous\.1\.jsonl"):
        result = train(cfg, hopper_data)
    assert json.loads((files.dir / "evals.previous.1.jsonl").read_text().splitlines()[1]) == other[1]
    assert json.loads((files.dir / "config.previous.1.json").read_text()) == config
    # the first training's row is what the new training is compared with, and it reproduced it
    assert result["previous_evals"] == {"rows": 1, "reproduced": 1}
    assert not files.previous.exists() and (files.dir / "evals.previous.1.jsonl").exists()
    assert without_timing(files.read_evals()) == without_timing(whole)


def test_restart_that_does_not_reproduce_warns_and_keeps_the_earlier_rows(tmp_path, hopper_data):
    cfg = tiny(tmp_path, steps=30)
    train(cfg, hopper_data)
    files, whole = lose_checkpoint(cfg, keep_rows=2)
    tampered = [dict(whole[0]), dict(whole[1], score_mean=whole[1]["score_mean"] + 1.0)]
    files.write_evals(tampered)

    with pytest.warns(RuntimeWarning, match=r"re-done at step 30 .* differs .*evals\.previous\.jsonl"):
        result = train(cfg, hopper_data)
    assert result["previous_evals"] == {"rows": 2, "reproduced": 1}
    assert files.read_previous() == tampered and files.previous_config.exists()
    assert without_timing(files.read_evals()) == without_timing(whole)


def test_restart_on_another_file_of_its_dataset_keeps_the_earlier_rows_without_comparing(tmp_path, hopper_data):
    # the run files came from another machine, whose file of the dataset differs (its return mean):
    # the restart's rows cannot reproduce the earlier ones, so they are kept, not compared
    cfg = tiny(tmp_path, steps=30)
    hopper_data.metadata = {"name": "hopper-random", "seed": 0, "size": N, "policy_sha256": "abc", "return_mean": 1152.28}
    try:
        train(cfg, hopper_data)
        files, whole = lose_checkpoint(cfg, keep_rows=2)
        hopper_data.metadata = {**hopper_data.metadata, "return_mean": 1151.99}
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = train(cfg, hopper_data)
    finally:
        del hopper_data.metadata
    messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(messages) == 1 and "ran on other data (return_mean: then 1152.28, now 1151.99)" in messages[0]
    assert result["previous_evals"] == {"rows": 2, "reproduced": 2, "other_data": {"return_mean": [1152.28, 1151.99]}}
    # the same data underneath, so the rows came out the same; they stay, with the config that made them
    assert files.read_previous() == whole[:2] and files.previous_config.exists()
    assert json.loads(files.config.read_text())["dataset_metadata"]["return_mean"] == 1151.99


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_run_killed_between_evaluations_resumes_from_its_last_checkpoint(tmp_path, hopper_data, monkeypatch, algo):
    # The uninterrupted run, for comparison: each algorithm's optimisers (CQL's and SAC's
    # temperatures, CQL's multiplier), target nets and random draws (BCQ's in evaluation too)
    whole = tiny(tmp_path / "whole", algo, steps=45, checkpoint_interval=5)
    train(whole, hopper_data)
    expected = RunFiles(whole.run_dir()).read_evals()

    steps_seen = []
    cfg = tiny(tmp_path / "killed", algo, steps=45, checkpoint_interval=5)
    files = RunFiles(cfg.run_dir())
    monkeypatch.setattr(loop, "make_update", counting_updates(steps_seen, die_after=22))
    with pytest.raises(KeyboardInterrupt):
        train(cfg, hopper_data)
    ckpt = torch.load(files.checkpoint, weights_only=False)
    assert ckpt["step"] == 20 and ckpt["count"] == 5  # 5 steps into the second evaluation interval
    assert [row["step"] for row in files.read_evals()] == [15]

    steps_seen.clear()
    monkeypatch.setattr(loop, "make_update", counting_updates(steps_seen))
    train(cfg, hopper_data)
    assert len(steps_seen) == 25  # from step 20, not from the evaluation at 15
    evals = files.read_evals()
    assert [row["step"] for row in evals] == [row["step"] for row in expected] == [15, 30, 45]
    # Same batches, same updates, same means over each interval as the run that was never stopped.
    assert without_timing(evals) == without_timing(expected)
    assert all(row["updates_per_s"] > 0 for row in evals)


def test_a_checkpoint_from_before_per_term_counts_resumes_as_the_run_would_have_gone_on(tmp_path, hopper_data,
                                                                                     monkeypatch):
    # such a checkpoint holds its interval's loss sums as a TensorDict, each over "count" updates
    from tensordict import TensorDict

    whole = tiny(tmp_path / "whole", "sac", checkpoint_interval=5)
    train(whole, hopper_data)
    cfg = tiny(tmp_path / "killed", "sac", checkpoint_interval=5)
    files = RunFiles(cfg.run_dir())
    monkeypatch.setattr(loop, "make_update", counting_updates([], die_after=22))
    with pytest.raises(KeyboardInterrupt):
        train(cfg, hopper_data)
    ckpt = torch.load(files.checkpoint, weights_only=False)
    assert ckpt.pop("terms") == {"loss_actor": 5, "loss_alpha": 5, "loss_qvalue": 5}
    ckpt["sums"] = TensorDict(ckpt["sums"], [])
    torch.save(ckpt, files.checkpoint)
    monkeypatch.setattr(loop, "make_update", make_update)
    train(cfg, hopper_data)
    assert without_timing(files.read_evals()) == without_timing(RunFiles(whole.run_dir()).read_evals())


@pytest.mark.parametrize("algo", ALGOS)
def test_a_prioritized_buffers_priorities_become_the_td_errors_of_the_batches_trained_on(tmp_path, hopper_data,
                                                                                      monkeypatch, algo):
    # as TorchRL's own scripts do after each loss: the buffer reads the loss's TD errors back
    # (they stayed at the data's first priority before, so a prioritized buffer sampled uniformly)
    from segment_trees import use_python_trees
    from torchrl.data import PrioritizedSampler

    use_python_trees(monkeypatch)
    key = "td_error" if algo != "cql" else "my_priority"  # a buffer's own priority key: the loss writes there
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(N), sampler=PrioritizedSampler(N, alpha=0.7, beta=0.5),
                                priority_key=key)
    rb.extend(rows_of(hopper_data))
    first = torch.as_tensor(rb.sampler._sum_tree[torch.arange(N)])
    batches = []

    def recording(agent, **kwargs):
        inner = make_update(agent, **kwargs)

        def update(batch, update_actor):
            out = inner(batch, update_actor)
            batches.append((batch["index"].clone(), batch[key].clone(), batch["priority_weight"].clone()))
            return out

        return update

    monkeypatch.setattr(loop, "make_update", recording)
    train(tiny(tmp_path, algo=algo, steps=3, eval_interval=3, eval_episodes=1, eval_max_steps=5), rb)
    assert len(batches) == 3
    expected = first.clone()
    for index, td_error, _ in batches:  # in order: a row drawn twice keeps its last error
        expected[index] = (td_error + rb.sampler._eps) ** 0.7
    assert torch.equal(torch.as_tensor(rb.sampler._sum_tree[torch.arange(N)]), expected)
    assert not torch.equal(expected, first)
    # the importance weights of the second batch are those of the first batch's priorities
    index, _, weight = batches[1]
    after_first = first.clone()
    after_first[batches[0][0]] = (batches[0][1] + rb.sampler._eps) ** 0.7
    torch.testing.assert_close(weight, (after_first[index] / after_first.min()) ** -0.5)


def test_prioritized_buffers_whose_priorities_a_run_cannot_update_or_keep_are_refused_before_any_run_file(
        tmp_path, hopper_data, monkeypatch):
    from segment_trees import use_python_trees
    from torchrl.data import PrioritizedSampler, ReplayBuffer, TensorDictPrioritizedReplayBuffer

    use_python_trees(monkeypatch)
    cfg = tiny(tmp_path)
    plain = ReplayBuffer(storage=LazyTensorStorage(N), sampler=PrioritizedSampler(N, alpha=0.7, beta=0.5))
    apart = TensorDictPrioritizedReplayBuffer(storage=LazyTensorStorage(N), alpha=0.7, beta=0.5, sync=False)
    for rb, error, match in ((plain, TypeError, "has no update_tensordict_priority.*make it a TensorDictReplayBuffer"),
                             (apart, ValueError, r"apart from its sampler \(sync=False\).*make it with sync=True")):
        rb.extend(rows_of(hopper_data))
        with pytest.raises(error, match=match):
            train(cfg, rb)
        assert not RunFiles(cfg.run_dir()).dir.exists()
    # the default, sync=True, trains and updates its priorities
    synced = TensorDictPrioritizedReplayBuffer(storage=LazyTensorStorage(N), alpha=0.7, beta=0.5)
    synced.extend(rows_of(hopper_data))
    first = torch.as_tensor(synced.sampler._sum_tree[torch.arange(N)])
    train(tiny(tmp_path, steps=2, eval_interval=2, eval_episodes=1, eval_max_steps=5), synced)
    assert not torch.equal(torch.as_tensor(synced.sampler._sum_tree[torch.arange(N)]), first)


def test_an_update_keeps_the_losss_td_errors_on_the_batch_in_float32_only_when_asked(hopper_data):
    # a prioritized run asks for them (a GPU batch's copy back costs a sync per step); a loss
    # under autocast may write them in bfloat16, which the buffer's float32 trees cannot take
    agent = make_agent(tiny(".", hidden=(16,)), make_env("hopper").action_spec, 11)

    def to_bf16(module, args, output):
        args[0].set("td_error", args[0].get("td_error").bfloat16())

    agent.loss.register_forward_hook(to_bf16)
    for keep, dtype in ((True, torch.float32), (False, torch.bfloat16)):
        batch = hopper_data.sample(32)
        make_update(agent, keep_priority=keep)(batch, True)
        assert batch.get("td_error").dtype == dtype


@pytest.mark.parametrize("sampling", ["without_replacement", "generator", "prioritized", "prioritized_numpy"])
def test_a_resumed_run_draws_on_from_its_buffers_sampler_and_generator(tmp_path, hopper_data, monkeypatch, sampling):
    from segment_trees import use_python_trees
    from torchrl.data import PrioritizedSampler, SamplerWithoutReplacement

    use_python_trees(monkeypatch)

    def fresh_buffer():  # what a new process makes: the same data, a sampler and a generator at their start
        kwargs = ({"sampler": SamplerWithoutReplacement()} if sampling == "without_replacement"
                  else {} if sampling == "prioritized_numpy" else {"generator": torch.Generator().manual_seed(7)})
        if sampling.startswith("prioritized"):  # its trees change every step, drawn with the buffer's generator
            kwargs["sampler"] = PrioritizedSampler(N, alpha=0.7, beta=0.5)  # or numpy's global RNG, without one
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(N), **kwargs)
        rb.extend(rows_of(hopper_data))
        return rb

    whole = tiny(tmp_path / "whole", steps=45, checkpoint_interval=5)
    train(whole, fresh_buffer())
    expected = RunFiles(whole.run_dir()).read_evals()
    cfg = tiny(tmp_path / "killed", steps=45, checkpoint_interval=5)
    monkeypatch.setattr(loop, "make_update", counting_updates([], die_after=22))
    with pytest.raises(KeyboardInterrupt):
        train(cfg, fresh_buffer())
    monkeypatch.setattr(loop, "make_update", counting_updates(steps_seen := []))
    train(cfg, fresh_buffer())
    assert len(steps_seen) == 25
    # 400 states in batches of 32: the permutation is mid-way through its second pass at step 20
    assert without_timing(RunFiles(cfg.run_dir()).read_evals()) == without_timing(expected)
    # a buffer that samples otherwise cannot resume it: it would not draw on as it did
    other = TensorDictReplayBuffer(storage=LazyTensorStorage(N))
    other.extend(rows_of(hopper_data))
    later = tiny(tmp_path / "killed", steps=60, checkpoint_interval=5)
    expected_diff = {"without_replacement": "sampler_type: saved 'SamplerWithoutReplacement' vs now 'RandomSampler'",
                     "generator": "generator: saved True vs now False",
                     "prioritized": "sampler_type: saved 'PrioritizedSampler' vs now 'RandomSampler', generator: saved True",
                     "prioritized_numpy": "sampler_type: saved 'PrioritizedSampler' vs now 'RandomSampler'",
                     }[sampling]
    with pytest.raises(ConfigMismatchError, match=expected_diff):
        train(later, other)


def test_sampler_tensors_go_back_to_the_device_they_were_saved_from():
    # a checkpoint loads on the CPU: a GPU buffer's permutation must go back to its GPU (the
    # next permutation is drawn where the last one lives); "meta" stands in for the GPU here
    seen = {}

    class Sampler:
        def load_state_dict(self, state):
            seen.update(state)

    class Buffer:
        sampler, _rng = Sampler(), None

    state = {"sampler_type": "Sampler", "sampler": {"_sample_list": torch.arange(3), "drop_last": False},
             "devices": {"_sample_list": "meta"}, "generator": None}
    loop._check_sampling(Buffer(), state)
    loop._restore_sampling(Buffer(), state)
    assert seen["_sample_list"].device.type == "meta" and seen["drop_last"] is False
    loop._restore_sampling(Buffer(), None)  # a checkpoint from before sampling was saved


@pytest.mark.parametrize("die_after, lowered, rows", [(22, 20, [15, 20]), (7, 5, [5])])
def test_a_budget_lowered_to_a_checkpoint_between_evaluations_evaluates_there(tmp_path, hopper_data, monkeypatch,
                                                                             die_after, lowered, rows):
    # killed 2 steps after a checkpoint taken between evaluations, then given that checkpoint's step
    # as its budget: the run evaluates there and finishes as a run of that budget does (it used to
    # finish on the earlier evaluation's score, which the report does not count, or, with no
    # evaluation yet, fail)
    fresh = tiny(tmp_path / "fresh", steps=lowered, checkpoint_interval=5)
    train(fresh, hopper_data)
    expected = RunFiles(fresh.run_dir()).read_evals()
    cfg = tiny(tmp_path / "killed", steps=45, checkpoint_interval=5)
    files = RunFiles(cfg.run_dir())
    monkeypatch.setattr(loop, "make_update", counting_updates([], die_after=die_after))
    with pytest.raises(KeyboardInterrupt):
        train(cfg, hopper_data)
    assert torch.load(files.checkpoint, weights_only=False)["step"] == lowered
    monkeypatch.setattr(loop, "make_update", counting_updates(steps_seen := []))
    result = train(tiny(tmp_path / "killed", steps=lowered, checkpoint_interval=5), hopper_data)
    assert steps_seen == []  # nothing to train: only the evaluation
    evals = files.read_evals()
    assert [row["step"] for row in evals] == [row["step"] for row in expected] == rows
    assert without_timing(evals) == without_timing(expected)
    assert (result["steps"], result["n_evals"], result["final_score"]) == (lowered, len(rows), evals[-1]["score_mean"])


def older_checkpoint(tmp_path, hopper_data):
    """A run trained to 30 steps whose checkpoint is the one it had at 15 (restored from a backup)."""
    files = RunFiles(tiny(tmp_path).run_dir())
    train(tiny(tmp_path, steps=15), hopper_data)
    at_15 = files.checkpoint.read_bytes()
    train(tiny(tmp_path, steps=30), hopper_data)
    rows = files.read_evals()
    files.checkpoint.write_bytes(at_15)
    files.result.unlink()
    return files, rows


def test_an_older_checkpoint_keeps_the_rows_it_lacks_and_redoes_them(tmp_path, hopper_data):
    files, rows = older_checkpoint(tmp_path, hopper_data)
    assert [row["step"] for row in rows] == [15, 30]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = train(tiny(tmp_path, steps=15), hopper_data)  # finishes at once: 30 is not re-done
    messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(messages) == 1 and "holds rows its checkpoint (step 15) does not (steps 30)" in messages[0]
    assert files.read_evals() == rows[:1] and files.read_previous() == rows[1:]
    assert result["previous_evals"] == {"rows": 1, "reproduced": 0}

    result = train(tiny(tmp_path, steps=30), hopper_data)  # re-does step 30: the same row
    assert result["previous_evals"] == {"rows": 1, "reproduced": 1}
    assert not files.previous.exists() and not files.previous_config.exists()
    assert without_timing(files.read_evals()) == without_timing(rows)


def test_an_older_checkpoint_that_disagrees_with_the_rows_keeps_them_apart(tmp_path, hopper_data):
    files, rows = older_checkpoint(tmp_path, hopper_data)
    other = [{**row, "score_mean": row["score_mean"] + 1.0} for row in rows]  # another training's rows
    files.write_evals(other)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = train(tiny(tmp_path, steps=30), hopper_data)
    messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(messages) == 1 and "another training's, kept in evals.previous.1.jsonl" in messages[0]
    assert files._read_rows(files.dir / "evals.previous.1.jsonl") == other
    assert json.loads((files.dir / "config.previous.1.json").read_text()) == json.loads(files.config.read_text())
    assert without_timing(files.read_evals()) == without_timing(rows) and "previous_evals" not in result


def test_a_checkpoint_beyond_the_steps_asked_is_refused_before_anything_changes(tmp_path, hopper_data):
    files = RunFiles(tiny(tmp_path).run_dir())
    train(tiny(tmp_path, steps=30), hopper_data)
    files.result.unlink()
    before = {path.name: path.read_bytes() for path in files.dir.iterdir() if path.is_file()}
    with pytest.raises(ConfigMismatchError, match="checkpoint.pt is at step 30, beyond this run's steps=15: give steps >= 30"):
        train(tiny(tmp_path, steps=15), hopper_data)
    assert {path.name: path.read_bytes() for path in files.dir.iterdir() if path.is_file()} == before


def test_a_checkpoint_without_its_config_resumes_under_the_checkpoints_config(tmp_path, hopper_data):
    files = RunFiles(tiny(tmp_path).run_dir())
    train(tiny(tmp_path, steps=15), hopper_data)
    saved = json.loads(files.config.read_text())
    files.config.unlink()
    with pytest.raises(ConfigMismatchError, match="batch_size: saved 32 vs now 16"):  # not the checkpoint's
        train(tiny(tmp_path, steps=30, batch_size=16), hopper_data)
    assert not files.config.exists()
    result = train(tiny(tmp_path, steps=30), hopper_data)
    assert result["n_evals"] == 2
    rebuilt = json.loads(files.config.read_text())
    assert {k: v for k, v in rebuilt.items() if k not in ("steps", "code_version")} == {
        k: v for k, v in saved.items() if k not in ("steps", "code_version")
    }


def test_unreadable_run_files_are_named_and_nothing_changes(tmp_path, hopper_data):
    from torchrl_duq.train import RunFileError

    files = RunFiles(tiny(tmp_path).run_dir())
    train(tiny(tmp_path, steps=15), hopper_data)
    files.result.unlink()
    rows_text = files.evals.read_text()
    files.evals.write_text(rows_text + "<<<<<<< HEAD\n")  # a merge conflict
    with pytest.raises(RunFileError, match=r"evals.jsonl line 2: not an evaluation row .*'<<<<<<< HEAD'.*git checkout"):
        train(tiny(tmp_path, steps=30), hopper_data)
    assert files.evals.read_text() == rows_text + "<<<<<<< HEAD\n"

    files.evals.write_text(rows_text)
    files.checkpoint.write_bytes(files.checkpoint.read_bytes()[:100])  # cut short
    with pytest.raises(RunFileError, match=r"checkpoint.pt cannot be read .* Move it aside"):
        train(tiny(tmp_path, steps=30), hopper_data)
    assert len(files.checkpoint.read_bytes()) == 100 and files.evals.read_text() == rows_text

    files.config.write_text('{"algo": "td3bc",')
    with pytest.raises(RunFileError, match=r"config.json: not JSON"):
        train(tiny(tmp_path, steps=30), hopper_data)


def test_run_files_record_the_code_version(tmp_path, hopper_data):
    cfg = tiny(tmp_path, steps=15)
    result = train(cfg, hopper_data)
    version = loop.code_version()
    assert RunFiles(cfg.run_dir()).read_config()["code_version"] == version == result["code_version"]
    import torchrl_duq

    assert version["torchrl_duq"] == torchrl_duq.__version__
    if version["git_commit"] is not None:
        assert len(version["git_commit"]) == 40 and isinstance(version["git_dirty"], bool)


HOLD_LOCK = """
import sys, time
from torchrl_duq.train.loop import run_lock
with run_lock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(60)
"""


def test_a_run_locked_by_a_live_process_is_not_touched(tmp_path, hopper_data):
    import subprocess
    import sys

    cfg = tiny(tmp_path)
    other = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(cfg.run_dir())], stdout=subprocess.PIPE, text=True)
    try:
        assert other.stdout.readline() == "held\n"
        with pytest.raises(loop.RunLockedError, match=f"is being trained by pid {other.pid} on .*released when"):
            train(cfg, hopper_data)
        assert sorted(p.name for p in cfg.run_dir().iterdir()) == [".lock"]  # nothing written
    finally:
        other.kill()
        other.wait()
    # Its process killed, the lock went with it (the file it left is not a lock).
    assert (cfg.run_dir() / ".lock").exists()
    result = train(cfg, hopper_data)
    assert result["steps"] == 30 and not (cfg.run_dir() / ".lock").exists()


def test_run_lock_is_held_by_one_opener_at_a_time(tmp_path):
    # flock belongs to an open file: a second open, even in the same process, is refused
    with loop.run_lock(tmp_path):
        with pytest.raises(loop.RunLockedError, match=f"pid {os.getpid()}"):
            with loop.run_lock(tmp_path):
                pass
    assert not (tmp_path / ".lock").exists()
    # a lock file whose holder has gone (old pid-file locks, a crash) is simply taken
    (tmp_path / ".lock").write_text(json.dumps({"pid": 1, "host": "elsewhere"}))
    with loop.run_lock(tmp_path):
        assert json.loads((tmp_path / ".lock").read_text())["pid"] == os.getpid()


def test_a_resumed_run_refuses_changed_algorithm_defaults(tmp_path, hopper_data, monkeypatch):
    # BCQ's target samples are a factory default, not a config field: a run that started with
    # 100 must not resume with 10 (the defaults changed between sessions once)
    import torchrl_duq.train.factories as factories

    cfg = tiny(tmp_path, "bcq", steps=15, checkpoint_interval=5)
    train(cfg, hopper_data)
    saved = RunFiles(cfg.run_dir()).read_config()["loss_settings"]
    assert saved == {"lmbda": 0.75, "num_samples": 100, "phi": 0.05, "eval_samples": 100, "vae_lr": "critic_lr"}
    evals = RunFiles(cfg.run_dir()).read_evals()
    monkeypatch.setattr(factories, "BCQ_SAMPLES", 10)
    with pytest.raises(ConfigMismatchError, match="eval_samples: saved 100 vs now 10, num_samples: saved 100 vs now 10"):
        train(tiny(tmp_path, "bcq", steps=30, checkpoint_interval=5), hopper_data)
    assert RunFiles(cfg.run_dir()).read_evals() == evals  # nothing written
    monkeypatch.undo()
    assert train(tiny(tmp_path, "bcq", steps=30, checkpoint_interval=5), hopper_data)["steps"] == 30


def test_resume_with_other_config_errors(tmp_path, hopper_data):
    train(tiny(tmp_path, steps=15), hopper_data)
    with pytest.raises(ConfigMismatchError, match="batch_size"):
        train(tiny(tmp_path, steps=30, batch_size=64), hopper_data)
    with pytest.raises(FileExistsError):
        train(tiny(tmp_path, steps=30, resume=False), hopper_data)


def test_a_field_the_algorithm_does_not_read_does_not_make_another_run(tmp_path, hopper_data):
    # SAC and CQL runs saved before vae_hidden's default changed are the same runs; a BCQ run is not
    old = {**TrainConfig(algo="sac").to_dict(), "vae_hidden": [750, 750]}
    TrainConfig(algo="sac").check_same_run(old, "runs/x")
    with pytest.raises(ConfigMismatchError, match=r"vae_hidden: saved \[750, 750\] vs now \[256, 256\]"):
        TrainConfig(algo="bcq").check_same_run({**old, "algo": "bcq"}, "runs/x")
    # a resumed run: the same rule in train()
    train(tiny(tmp_path, steps=15, vae_hidden=(8,)), hopper_data)
    assert train(tiny(tmp_path, steps=30, vae_hidden=(16,)), hopper_data)["steps"] == 30


def test_learning_rates():
    assert TrainConfig(algo="cql").lr() == ALGOS["cql"]
    assert TrainConfig(algo="cql", actor_lr=3e-5).lr() == (3e-5, ALGOS["cql"][1])
    with pytest.raises(ValueError, match="actor_lr must be positive"):
        TrainConfig(algo="cql", actor_lr=0.0).validate()


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("tau", 2.0, r"tau .* must be in \(0, 1\], got 2.0"),  # SoftUpdate said "eps = -1.0"
        ("tau", 0.0, r"tau .* must be in \(0, 1\]"),
        ("gamma", 1.5, r"gamma .* must be in \[0, 1\], got 1.5"),  # was accepted
        ("hidden", (0,), r"hidden must be positive layer widths"),  # "min(): Expected reduction dim"
        ("vae_hidden", (256, -1), r"vae_hidden must be positive layer widths"),
        ("loss_kwargs", [1], r"loss_kwargs must be a mapping"),  # "'list' object is not a mapping"
        ("logger", "mlfow", r"logger must be one of \['', 'csv', .*got 'mlfow'"),
        ("seed", -1, r"seed must be >= 0, got -1"),  # a grid's -1 trained into seed-1/ (--seed refused it)
    ],
)
def test_bad_values_are_named_before_anything_runs(field, value, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(algo="cql", **{field: value}).validate()


@pytest.mark.parametrize(
    "field, value, match",
    [
        # a non-empty string is true: this trained with DUQ
        ("duq", "false", r"duq must be True or False, got 'false' \(type str\): pass the boolean itself"),
        ("progress", 0, r"progress must be True or False, got 0"),
        # both failed after the run's folder and config were written
        ("seed", 1.5, r"seed must be an integer, got 1.5 \(type float\)"),
        ("eval_episodes", 1.5, r"eval_episodes must be an integer, got 1.5"),
        ("steps", 5e4, r"steps must be an integer, got 50000.0 \(type float\): write 50000"),
        # "'<=' not supported between instances of 'str' and 'int'"
        ("steps", "5e4", r"steps must be an integer, got '5e4' \(type str\): pass the number itself"),
        ("gamma", "0.9", r"gamma must be a number, got '0.9'"),
        ("n_clusters", True, r"n_clusters must be an integer, got True \(type bool\): a boolean is not a number"),
        # "cannot unpack non-iterable int object" and "too many values to unpack"
        ("sigmoid_range", -10, r"sigmoid_range must be a pair of numbers \(low, high\)"),
        ("sigmoid_range", (1, 2, 3), r"sigmoid_range must be a pair of numbers"),
        # infinite: refused by the transform only after the dataset loaded
        ("sigmoid_range", (-10, float("inf")), r"sigmoid_range must satisfy low < high with finite values, got \(-10.0, inf\)"),
        ("dataset", None, r"dataset must be a string or a path, got None"),
        ("state_norm", "yes", r"state_norm must be True, False or None, got 'yes'"),
    ],
)
def test_values_of_the_wrong_type_are_named(field, value, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(algo="cql", **{field: value}).validate()


def test_numpy_scalars_and_arrays_are_read_as_pythons(tmp_path):
    # a seed from np.arange and numpy's floats failed in config.json's json.dumps
    cfg = TrainConfig(seed=np.int64(2), gamma=np.float32(0.5), duq=np.bool_(True), n_clusters=np.int32(64),
                      sigmoid_range=np.array([-10, 25]), hidden=np.array([64, 64]), out_dir=tmp_path).validate()
    assert (cfg.seed, cfg.gamma, cfg.duq, cfg.n_clusters, cfg.sigmoid_range, cfg.hidden) == (2, 0.5, True, 64, (-10.0, 25.0), (64, 64))
    assert [type(v) for v in (cfg.seed, cfg.gamma, cfg.duq, *cfg.hidden)] == [int, float, bool, int, int]
    assert json.loads(json.dumps(cfg.to_dict()))["seed"] == 2 and cfg.run_dir().name == "seed2"
    with pytest.raises(ValueError, match=r"seed must be an integer, got np.True_ .*a boolean is not a number here"):
        TrainConfig(seed=np.bool_(True)).validate()
    with pytest.raises(ValueError, match=r"seed must be an integer, got tensor\(True\) .*a boolean is not a number here"):
        TrainConfig(seed=torch.tensor(True)).validate()
    with pytest.raises(ValueError, match=r"seed must be an integer, got '1.5' \(type str\): fix the value"):
        TrainConfig(seed="1.5").validate()  # (no "pass the number itself": 1.5 is refused too)
    # numpy raised its own "truth value of an array ... is ambiguous" for an array of booleans
    with pytest.raises(ValueError, match=r"duq must be True or False, got array\(\[ True, False\]\) \(type ndarray\): "
                                         r"pass one boolean, not an array of them"):
        TrainConfig(duq=np.array([True, False])).validate()
    with pytest.raises(ValueError, match=r"duq must be True or False, got tensor\(\[ True, False\]\) \(type Tensor\): "
                                         r"pass one boolean"):
        TrainConfig(duq=torch.tensor([True, False])).validate()
    # a meta tensor holds no value (torch's own "cannot be called on meta tensors" before)
    with pytest.raises(ValueError, match=r"duq must be True or False, got tensor\(\.\.\., device='meta', size=\(\), dtype=torch.bool\) "
                                         r"\(type Tensor\): a meta tensor holds no value: pass True or False"):
        TrainConfig(duq=torch.tensor(True, device="meta")).validate()
    # one boolean in an array of either library (numpy's one-element array was read before, and is still)
    assert [TrainConfig(duq=v, out_dir=tmp_path).validate().duq for v in (torch.tensor([False]), np.array([True]))] == [False, True]


def test_a_wrong_type_is_refused_before_the_run_writes_anything(tmp_path, hopper_data):
    with pytest.raises(ValueError, match="seed must be an integer"):
        train(tiny(tmp_path, seed=1.5), hopper_data)
    assert list(tmp_path.iterdir()) == []


def test_files_numbers_become_the_fields_types_and_paths_become_strings(tmp_path):
    # YAML 1.1 reads 5e4 as a string and JSON may hold 50000.0: an int field reads both as 50000
    cfg = TrainConfig.from_dict({"steps": "5e4", "eval_interval": 5000.0, "seed": "2", "hidden": [64.0, 64]}).validate()
    assert (cfg.steps, cfg.eval_interval, cfg.seed, cfg.hidden) == (50_000, 5_000, 2, (64, 64))
    assert all(type(v) is int for v in (cfg.steps, cfg.eval_interval, cfg.seed, *cfg.hidden))
    with pytest.raises(ValueError, match="seed must be an integer, got 1.5"):
        TrainConfig.from_dict({"seed": 1.5}).validate()
    # a pathlib.Path dataset and out_dir, as Python users pass them, are saved as strings
    cfg = TrainConfig(dataset=tmp_path / "hopper-medium.hdf5", out_dir=tmp_path / "runs").validate()
    assert cfg.to_dict()["dataset"] == str(tmp_path / "hopper-medium.hdf5")
    assert cfg.run_dir() == tmp_path / "runs" / "hopper" / "cql-original" / "seed0"


def test_device_is_checked_and_is_not_part_of_the_run():
    with pytest.raises(ValueError, match="device must be 'cpu' or a CUDA device such as 'cuda:0', got 'tpu'"):
        TrainConfig(device="tpu").validate()
    # a CPU machine may read, list and report GPU runs; it refuses to train one, before any file
    assert TrainConfig(device="cuda").validate().device == "cuda"
    if not torch.cuda.is_available():
        cfg = TrainConfig(algo="td3bc", dataset="hopper-random", device="cuda", out_dir="/nonexistent/runs")
        with pytest.raises(ValueError, match=r"device='cuda' but this torch build sees no CUDA device.*device='cpu'"):
            train(cfg)
    # a run may resume on another device (a CPU-started run finished on a GPU)
    assert TrainConfig(device="cuda:1").differences(TrainConfig().to_dict()) == {}


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("algo", ["cql", "bcq"])
def test_a_cuda_run_trains_there_and_resumes_exactly(tmp_path, hopper_data, algo):
    whole = tiny(tmp_path / "whole", algo=algo, steps=30, device="cuda")
    train(whole, hopper_data)
    cfg = tiny(tmp_path / "split", algo=algo, steps=15, device="cuda")
    train(cfg, hopper_data)
    train(tiny(tmp_path / "split", algo=algo, steps=30, device="cuda"), hopper_data)
    ckpt = torch.load(RunFiles(cfg.run_dir()).checkpoint, weights_only=False)
    assert ckpt["cuda_rng"] is not None
    # the networks trained there (the checkpoint keeps their tensors' devices)
    assert all(v.is_cuda for v in ckpt["loss"].values() if isinstance(v, torch.Tensor) and v.is_floating_point())
    got = RunFiles(cfg.run_dir()).read_evals()
    want = RunFiles(whole.run_dir()).read_evals()
    assert [r["returns"] for r in got] == [r["returns"] for r in want]


def test_a_resumed_run_refuses_other_data(tmp_path, hopper_data):
    # a regenerated dataset (another generator, seed or size) is other data: the checkpoint's
    # networks, DUQ fit and evaluations belong to the data the run started on
    cfg = tiny(tmp_path, steps=15, checkpoint_interval=5)
    hopper_data.metadata = {"name": "hopper-random", "seed": 0, "size": N, "policy_sha256": "abc"}
    try:
        train(cfg, hopper_data)
        RunFiles(cfg.run_dir()).result.unlink()  # as if interrupted after its checkpoint
        hopper_data.metadata = {**hopper_data.metadata, "generator_version": 2}
        with pytest.raises(ConfigMismatchError, match="started on other data .*generator_version: then None, now 2"):
            train(tiny(tmp_path, steps=30), hopper_data)
        with pytest.raises(ConfigMismatchError, match="transitions: then 400, now 300"):
            train(tiny(tmp_path, steps=30), rollout_buffer(n=300))
    finally:
        del hopper_data.metadata


def test_logger_none_means_no_logger():
    assert TrainConfig(logger=None).validate().logger == ""


def test_demo_refuses_an_unknown_algorithm_before_making_data(capsys):
    from torchrl_duq.cli import main

    with pytest.raises(SystemExit):
        main(["demo", "--algo", "foo"])
    assert "invalid choice: 'foo'" in capsys.readouterr().err


def test_a_resumed_run_passes_its_logger_state_only_to_the_same_resumable_logger(tmp_path, hopper_data, monkeypatch):
    import torchrl.record.loggers as loggers

    real, calls = loggers.get_logger, []

    def get_logger(logger_type, *args, state_dict=None, **kwargs):
        calls.append((logger_type, state_dict is not None))
        if logger_type == "mlflow" and state_dict is None:  # no mlflow here: log to CSV instead
            return real("csv", *args, **kwargs)
        # TorchRL's own check: a saved state for mlflow raises "Checkpoint resume is unsupported"
        return real(logger_type, *args, state_dict=state_dict, **kwargs)

    monkeypatch.setattr(loggers, "get_logger", get_logger)
    monkeypatch.setattr(loop, "check_logger_available", lambda logger: None)  # the stand-in above is mlflow here
    for steps, logger in ((15, "csv"), (30, "mlflow"), (45, "csv"), (60, "csv")):
        assert train(tiny(tmp_path, steps=steps, logger=logger), hopper_data)["steps"] == steps
    # the csv state goes to the csv logger only, never to mlflow nor across a logger change
    assert calls == [("csv", False), ("mlflow", False), ("csv", False), ("csv", True)]


def test_a_run_killed_while_checkpointing_an_evaluation_logs_it_once(tmp_path, hopper_data, monkeypatch):
    cfg = tiny(tmp_path, steps=30, checkpoint_interval=5)
    files = RunFiles(cfg.run_dir())
    save, saved_steps = RunFiles.save_checkpoint, []

    def dying_save(self, state):  # killed as it checkpoints the evaluation at step 15
        if state["step"] == 15 and not saved_steps.count(15):
            saved_steps.append(15)
            raise KeyboardInterrupt("killed")
        save(self, state)

    monkeypatch.setattr(RunFiles, "save_checkpoint", dying_save)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, hopper_data)
    assert torch.load(files.checkpoint, weights_only=False)["step"] == 10 and files.read_evals() == []
    train(cfg, hopper_data)  # re-does steps 10 to 30 and the evaluation at 15
    (csv,) = (files.dir / "logs").rglob("score_mean.csv")
    logged = [int(line.split(",")[0]) for line in csv.read_text().splitlines() if line.strip()]
    assert logged == [15, 30] and [row["step"] for row in files.read_evals()] == [15, 30]


def test_a_failed_checkpoint_write_keeps_the_old_checkpoint_and_leaves_no_part_file(tmp_path):
    files = RunFiles(tmp_path)
    files.save_checkpoint({"step": 10})
    with pytest.raises(Exception, match="lambda"):  # torch.save cannot pickle it: the write fails midway
        files.save_checkpoint({"step": 20, "fn": lambda: None})
    assert torch.load(files.checkpoint, weights_only=False) == {"step": 10}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]


def test_bcqs_training_draws_the_same_whatever_the_evaluation_settings(tmp_path, hopper_data):
    # BCQ's policy samples candidate actions: its evaluations drew on torch's generator, so that
    # a run evaluated over more episodes trained on other batches and latents from then on
    losses = {}
    for episodes in (1, 3):
        cfg = tiny(tmp_path / str(episodes), "bcq", steps=30, eval_interval=10, eval_episodes=episodes)
        train(cfg, hopper_data)
        rows = RunFiles(cfg.run_dir()).read_evals()
        losses[episodes] = [{k: v for k, v in row.items() if k.startswith("loss_")} for row in rows]
    assert len(losses[1]) == 3 and losses[1][0]
    assert losses[1] == losses[3]


def test_evaluation_leaves_torchs_generator_as_it_was_and_repeats_its_episodes():
    from torchrl.envs.utils import RandomPolicy

    env = make_env("hopper")
    policy = RandomPolicy(env.action_spec)  # draws on torch's generator at every step
    torch.manual_seed(0)
    state = torch.get_rng_state()
    first = loop.evaluate(policy, env, episodes=2, max_steps=10, seed=3)
    assert torch.equal(torch.get_rng_state(), state)
    torch.rand(5)  # whatever state training left it in
    assert loop.evaluate(policy, env, episodes=2, max_steps=10, seed=3) == first
    assert loop.evaluate(policy, env, episodes=2, max_steps=10, seed=4) != first


def test_unknown_algorithm_and_environment():
    with pytest.raises(ValueError, match="Unknown algorithm 'dqn'"):
        TrainConfig(algo="dqn").validate()
    with pytest.raises(ValueError, match="Unknown environment"):
        TrainConfig(dataset="pendulum-medium").validate()
    # a file whose name does not say its domain: the error says how to give it
    with pytest.raises(FileNotFoundError, match=r"No dataset file at 'data/tiny.hdf5' \(from .*\), and its name does "
                                                r"not say its domain either .*check the path"):
        TrainConfig(dataset="data/tiny.hdf5").validate()
    assert TrainConfig(dataset="data/tiny.hdf5", env="hopper").validate().env == "hopper"


def test_a_files_recorded_environment_names_its_domain(tmp_path, hopper_data, monkeypatch):
    import h5py

    from rollout_files import write_rollout_d4rl

    def recording(name, env):
        path = write_rollout_d4rl(tmp_path / name, hopper_data[:60])
        with h5py.File(path, "a") as f:
            f.attrs["torchrl_duq"] = json.dumps({"env": env})
        return path

    # the name says nothing and the file records Hopper-v5: a hopper run (it asked for --env)
    data = recording("data.hdf5", "Hopper-v5")
    cfg = tiny(tmp_path / "runs", dataset=str(data), steps=10, eval_interval=10, eval_episodes=1).validate()
    assert cfg.env == "hopper" and cfg.run_dir() == tmp_path / "runs" / "hopper" / "td3bc-original" / "seed0"
    assert train(cfg)["steps"] == 10
    # the name says one domain and the file records another: which one is the user's to say
    other = recording("hopper-mine.hdf5", "Walker2d-v5")
    with pytest.raises(ValueError, match=r"'.*hopper-mine.hdf5' is named after hopper but records its environment "
                                         r"as walker2d: give env='walker2d' \(--env walker2d\)"):
        TrainConfig(dataset=str(other)).validate()
    assert TrainConfig(dataset=str(other), env="walker2d").validate().env == "walker2d"
    # a file that records none (D4RL's own): its name, as before; one that records none and is
    # not named after a domain: the error says how to give it
    bare = write_rollout_d4rl(tmp_path / "hopper-bare.hdf5", hopper_data[:60])
    assert TrainConfig(dataset=str(bare)).validate().env == "hopper"
    unnamed = write_rollout_d4rl(tmp_path / "tiny.hdf5", hopper_data[:60])
    with pytest.raises(ValueError, match=r"'.*tiny.hdf5' is not named after a domain and records none .*--env hopper"):
        TrainConfig(dataset=str(unnamed)).validate()
    # the command line's rerun of the finished run names its folder from the record too (it
    # took the domain from the file's name, "data", and failed)
    from torchrl_duq.cli import main

    argv = ["train", "--algo", "td3bc", "--dataset", str(data), "--steps", "10", "--batch-size", "32", "--hidden",
            "32", "32", "--eval-interval", "10", "--eval-episodes", "1", "--eval-max-steps", "20",
            "--out-dir", str(tmp_path / "runs"), "--no-progress"]
    import torchrl_duq.data.loaders as loaders

    reads = []
    monkeypatch.setattr(loaders, "recorded_env", lambda path, _read=loaders.recorded_env: reads.append(path) or _read(path))
    assert main(argv) == 0
    assert reads == [data]  # the file's record read once (three times: the command, train() and its message)


def test_dataset_shape_mismatch_errors_before_training(tmp_path, hopper_data, monkeypatch):
    monkeypatch.setattr(loop, "make_agent", lambda *a: pytest.fail("training started"))
    with pytest.raises(DatasetMismatchError, match=r"Walker2d-v5 needs \(17,\)"):
        train(tiny(tmp_path, env="walker2d"), hopper_data)
    with pytest.raises(DatasetMismatchError, match="The replay buffer is empty: extend it with the offline dataset"):
        train(tiny(tmp_path), TensorDictReplayBuffer(storage=LazyTensorStorage(10)))
    assert RunFiles(tiny(tmp_path).run_dir()).status() == "new"  # refused before any run file was written
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
    rb.extend(hopper_data[:10].exclude(("next", "terminated")))
    with pytest.raises(DatasetMismatchError, match="terminated"):
        train(tiny(tmp_path), rb)


def test_dataset_values_a_reader_got_wrong_error_before_training(tmp_path, hopper_data, monkeypatch):
    monkeypatch.setattr(loop, "make_agent", lambda *a: pytest.fail("training started"))

    def buffer(edit):
        data = rows_of(hopper_data).clone()
        edit(data)
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(N))
        rb.extend(data)
        return rb

    def nan_reward(data):
        data["next", "reward"][[3, 7]] = float("nan")

    with pytest.raises(DatasetMismatchError, match=r"\('next', 'reward'\) is NaN or infinite in 2 of 400 transitions"):
        train(tiny(tmp_path), buffer(nan_reward))
    with pytest.raises(DatasetMismatchError, match="Every 'observation' of the dataset is 0.*MinariExperienceReplay.*load_dataset"):
        train(tiny(tmp_path), buffer(lambda data: data["observation"].zero_()))

    ends = []

    def zero_after_ends(data):  # as TorchRL's D4RLExperienceReplay stores episode ends, terminal ones too
        data["next", "truncated"][[50, 150]] = True
        done = (data["next", "terminated"] | data["next", "truncated"]).squeeze(-1)
        ends.append(int(done.sum()))
        assert bool(data["next", "terminated"].squeeze(-1)[done].any())  # the data's own terminals
        data["next", "observation"][done] = 0.0

    with pytest.raises(DatasetMismatchError, match=r"next state of every episode's last transition \((\d+), terminated or truncated\) is all zeros") as err:
        train(tiny(tmp_path), buffer(zero_after_ends))
    assert f"({ends[0]}, terminated" in str(err.value)
    assert RunFiles(tiny(tmp_path).run_dir()).status() == "new"  # refused before any run file was written

    def one_zero_state(data):  # a state of zeros where the others are not: data, not a reader's fault
        data["next", "truncated"][[50, 150]] = True
        data["next", "observation"][50] = 0.0

    monkeypatch.undo()
    assert train(tiny(tmp_path, steps=15), buffer(one_zero_state))["steps"] == 15


def test_duq_run(tmp_path, hopper_data):
    rb = rollout_buffer()
    result = train(tiny(tmp_path, "iql", duq=True, n_clusters=8), rb)
    assert result["duq"] and result["all_finite"]
    assert RunFiles(tiny(tmp_path, duq=True).run_dir()).dir.name == "seed0"
    batch = rb.sample(16)
    assert ("next", "reward_original") in batch.keys(True)
    # The result records the fit: the buffer's transform is the one that was fitted.
    from torchrl_duq.transform import DUQTransform

    (duq,) = [t for t in rb.transform if isinstance(t, DUQTransform)]
    # what the run trained on: each sampled reward times its next state's weight
    torch.testing.assert_close(batch["next", "reward"], batch["next", "reward_original"] * duq.weight(batch["next", "observation"]).unsqueeze(-1))
    assert duq.n_clusters == 8 and duq.sigmoid_range == (-10.0, 25.0)
    fit = result["duq_fit"]
    assert fit["fit_seconds"] > 0
    assert {k: v for k, v in fit.items() if k not in ("fit_seconds", "solver")} == duq.fit_summary()
    assert fit["solver"] == {"backend": "torch", "algorithm": "lloyd", "kmeans_kwargs": {}}  # the run's own fit
    assert fit["n_clusters"] == 8 and fit["counts_max"] == int(duq.counts_.max())
    # A buffer that already holds a fitted DUQ transform is used as it is.
    again = train(tiny(tmp_path / "again", "td3bc", duq=True, n_clusters=8), rb)
    assert sum(isinstance(t, DUQTransform) for t in rb.transform) == 1
    assert again["duq_fit"]["fit_seconds"] is None and again["duq_fit"]["inertia"] == fit["inertia"]
    assert train(tiny(tmp_path / "plain"), rollout_buffer())["duq_fit"] is None


def test_a_buffers_duq_that_the_config_does_not_describe_is_refused_before_any_run_file(tmp_path, hopper_data):
    from torchrl_duq.transform import DUQTransform

    rb = rollout_buffer()
    # as a first train(cfg, rb) of seed 0 leaves it
    rb.append_transform(DUQTransform(n_clusters=8, seed=0).fit(rb))
    counts = rb.transform[-1].counts_.clone()
    refused = {
        "seed=0 but the run's seed is 1": tiny(tmp_path, duq=True, n_clusters=8, seed=1),
        r"config has duq=False: the run would train on DUQ's reshaped reward": tiny(tmp_path),
        r"n_clusters=8, sigmoid_range=\(-10.0, 25.0\), weight_on='next' but the run's config says n_clusters=16":
            tiny(tmp_path, duq=True, n_clusters=16),
    }
    unfitted = rollout_buffer()
    unfitted.append_transform(DUQTransform(n_clusters=8, seed=0))
    for match, cfg in refused.items():
        with pytest.raises(ValueError, match=match):
            train(cfg, rb)
        assert not cfg.run_dir().exists()
    with pytest.raises(ValueError, match=r"DUQTransform is not fitted: fit it first \(duq.fit\(replay_buffer\)\)"):
        train(tiny(tmp_path, duq=True, n_clusters=8), unfitted)
    assert not tiny(tmp_path, duq=True, n_clusters=8).run_dir().exists()
    # settings a TrainConfig cannot record: the run would be filed as DUQ on standardised states
    for kwargs, match in (({"normalize": False}, "has normalize=False, which a TrainConfig cannot record"),
                          ({"features": "state_action"}, "has features='state_action', which a TrainConfig")):
        other = rollout_buffer()
        other.append_transform(DUQTransform(n_clusters=8, seed=0, **kwargs).fit(other))
        cfg = tiny(tmp_path, duq=True, n_clusters=8, weight_on="current" if "features" in kwargs else "next")
        with pytest.raises(ValueError, match=match):
            train(cfg, other)
        assert not cfg.run_dir().exists()
    (duq,) = [t for t in rb.transform if isinstance(t, DUQTransform)]
    assert torch.equal(duq.counts_, counts)
    # a DUQ made without a seed is the caller's choice: used as it is, whatever the run's seed
    # (here clustered by scikit-learn with its own options, which the run's fit summary records)
    seedless = rollout_buffer()
    seedless.append_transform(
        DUQTransform(n_clusters=8, backend="sklearn", kmeans_kwargs={"n_init": 2, "max_iter": 50}).fit(seedless)
    )
    result = train(tiny(tmp_path, duq=True, n_clusters=8, seed=1), seedless)
    assert result["duq_fit"]["fit_seconds"] is None and result["duq_fit"]["counts_max"] == int(seedless.transform[-1].counts_.max())
    assert result["duq_fit"]["solver"] == {"backend": "sklearn", "algorithm": "lloyd", "kmeans_kwargs": {"n_init": 2, "max_iter": 50}}


def test_a_resumed_duq_run_refuses_a_buffer_fitted_otherwise(tmp_path, hopper_data, monkeypatch):
    # a seedless DUQ, fitted again in a new process, clustered otherwise: the resumed run trained
    # on its weights from then on, without a word, and its files described the new fit
    from torchrl_duq.transform import DUQTransform

    def fitted_buffer(seed):
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(N))
        rb.extend(rows_of(hopper_data))
        rb.append_transform(DUQTransform(n_clusters=8, seed=seed).fit(rb))
        return rb

    cfg = tiny(tmp_path, "td3bc", duq=True, n_clusters=8, steps=30, checkpoint_interval=5, seed=0)
    make_update = loop.make_update
    monkeypatch.setattr(loop, "make_update", counting_updates([], die_after=12))
    with pytest.raises(KeyboardInterrupt):
        train(cfg, fitted_buffer(seed=0))
    files = RunFiles(cfg.run_dir())
    before = {p.name: p.read_bytes() for p in files.dir.iterdir() if p.is_file()}
    monkeypatch.setattr(loop, "make_update", make_update)
    with pytest.raises(ConfigMismatchError, match=r"holds another \(cluster_centers_, counts_, weights_ differ\).*load the run's fit.*duq.label\(rb\)"):
        train(cfg, fitted_buffer(seed=None))
    assert {p.name: p.read_bytes() for p in files.dir.iterdir() if p.is_file()} == before
    # the fix it names: the run's own fit loaded into the caller's transform
    rb = fitted_buffer(seed=None)
    duq = next(t for t in rb.transform if isinstance(t, DUQTransform))
    duq.load_state_dict(torch.load(files.checkpoint, weights_only=False)["duq"]["state"])
    duq.label(rb)
    assert train(cfg, rb)["steps"] == 30


def test_resumed_duq_run_loads_its_fit(tmp_path, hopper_data, monkeypatch):
    from torchrl_duq.transform import DUQTransform

    def fresh_buffer():  # the same transitions, without the transforms a run appends
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(N))
        rb.extend(rows_of(hopper_data))
        return rb

    whole = tiny(tmp_path / "whole", "td3bc", duq=True, n_clusters=8, steps=45, checkpoint_interval=5)
    whole_result = train(whole, fresh_buffer())
    expected = RunFiles(whole.run_dir()).read_evals()

    cfg = tiny(tmp_path / "killed", "td3bc", duq=True, n_clusters=8, steps=45, checkpoint_interval=5)
    make_update = loop.make_update
    monkeypatch.setattr(loop, "make_update", counting_updates([], die_after=22))
    with pytest.raises(KeyboardInterrupt):
        train(cfg, fresh_buffer())
    path = RunFiles(cfg.run_dir()).checkpoint
    ckpt = torch.load(path, weights_only=False)
    saved = ckpt["duq"]
    assert saved["summary"]["n_clusters"] == 8 and saved["state"]["counts_"].sum() == N
    # as a checkpoint saved before fits recorded their solver: the resumed run adds its own fit's
    assert saved["summary"].pop("solver") == {"backend": "torch", "algorithm": "lloyd", "kmeans_kwargs": {}}
    torch.save(ckpt, path)

    # the resumed run clusters nothing: it loads the checkpoint's fit
    monkeypatch.setattr(loop, "make_update", make_update)
    monkeypatch.setattr(DUQTransform, "fit", lambda *a, **k: pytest.fail("refitted on resume"))
    resumed = fresh_buffer()
    result = train(cfg, resumed)
    # the loaded fit wrote its column: sampling reads each row's cluster, searching none
    assert ("next", "duq_cluster") in resumed.storage._storage.keys(True)
    with monkeypatch.context() as m:
        m.setattr(DUQTransform, "_assign", lambda *a, **k: pytest.fail("a resumed run's sampling searched clusters"))
        resumed.sample(32)
    # the same rewards, so the same evaluations as the run that was never stopped
    got = RunFiles(cfg.run_dir()).read_evals()
    assert [row["step"] for row in got] == [15, 30, 45]
    assert without_timing(got) == without_timing(expected)
    assert result["duq_fit"] == {**saved["summary"], "solver": {"backend": "torch", "algorithm": "lloyd", "kmeans_kwargs": {}}}
    assert {k: v for k, v in result["duq_fit"].items() if k != "fit_seconds"} == {
        k: v for k, v in whole_result["duq_fit"].items() if k != "fit_seconds"
    }


@pytest.mark.parametrize("weight_on", ["next", "current"])
def test_weight_on_reaches_the_transform_and_the_run_files(tmp_path, weight_on):
    # the paper writes both W(s') (Eq. 7) and W(s) (Algorithm 2); the config picks one
    rb = rollout_buffer()
    cfg = tiny(tmp_path, duq=True, n_clusters=8, weight_on=weight_on, steps=10, eval_interval=10)
    transform, _ = loop._apply_duq(cfg, rb)
    batch = rb.sample(64)
    state = batch["next", "observation"] if weight_on == "next" else batch["observation"]
    other = batch["observation"] if weight_on == "next" else batch["next", "observation"]
    assert not torch.equal(transform.weight(state), transform.weight(other))  # so the check can fail
    torch.testing.assert_close(
        batch["next", "reward"], batch["next", "reward_original"] * transform.weight(state).unsqueeze(-1)
    )
    assert transform.weight_on == weight_on
    assert train(cfg, rollout_buffer())["weight_on"] == weight_on
    with pytest.raises(ValueError, match="weight_on must be 'next' or 'current', got 'previous'"):
        TrainConfig(weight_on="previous").validate()


def test_a_saved_config_without_a_later_field_reads_its_default():
    # runs saved before weight_on existed weighed by s': the same runs as weight_on="next"
    old = TrainConfig(algo="cql", duq=True).to_dict()
    del old["weight_on"]
    TrainConfig(algo="cql", duq=True).check_same_run(old, "runs/x")
    with pytest.raises(ConfigMismatchError, match="weight_on: saved 'next' vs now 'current'"):
        TrainConfig(algo="cql", duq=True, weight_on="current").check_same_run(old, "runs/x")
    # a run of the original reward reads no DUQ field
    original = {**TrainConfig(algo="cql").to_dict(), "n_clusters": 4096, "sigmoid_range": [-25.0, 10.0]}
    del original["weight_on"]
    TrainConfig(algo="cql", weight_on="current").check_same_run(original, "runs/x")
    with pytest.raises(ConfigMismatchError, match="duq: saved False vs now True"):
        TrainConfig(algo="cql", duq=True).check_same_run(original, "runs/x")
    # the two readings of DUQ train in directories of their own
    dirs = {TrainConfig(duq=d, weight_on=w).run_dir().parent.name for d in (False, True) for w in ("next", "current")}
    assert dirs == {"cql-original", "cql-duq", "cql-duq-current"}


def test_duq_transform_of_other_settings_than_the_config_errors(tmp_path):
    from torchrl_duq.transform import DUQTransform

    rb = rollout_buffer()
    rb.append_transform(DUQTransform(n_clusters=4, seed=0).fit(rb))
    with pytest.raises(ValueError, match="n_clusters=4.*config says n_clusters=8"):
        train(tiny(tmp_path, duq=True, n_clusters=8), rb)


@pytest.fixture(scope="module")
def hopper_file(tmp_path_factory, hopper_data):
    from rollout_files import write_rollout_d4rl

    return write_rollout_d4rl(tmp_path_factory.mktemp("data") / "hopper-tiny.hdf5", hopper_data[:])


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_cli_trains_from_a_dataset_file(tmp_path, hopper_file, algo):
    from torchrl_duq.cli import main

    path = hopper_file
    argv = ["train", "--algo", algo, "--dataset", str(path), "--steps", "20", "--batch-size", "32",
            "--hidden", "16", "--vae-hidden", "16", "--eval-interval", "10", "--eval-episodes", "1",
            "--eval-max-steps", "10", "--out-dir", str(tmp_path / "runs"), "--no-progress"]
    assert main(argv) == 0
    run_dir = tmp_path / "runs" / "hopper" / f"{algo}-original" / "seed0"
    result = json.loads((run_dir / "result.json").read_text())
    assert result["steps"] == 20 and result["dataset"] == str(path)
    # The run records where its data came from.
    provenance = json.loads((run_dir / "config.json").read_text())["dataset_metadata"]
    assert provenance["format"] == "d4rl" and Path(provenance["path"]).resolve() == Path(path).resolve()
    # and each evaluation row the CPU its speed was timed on
    from torchrl_duq._machine import cpu_model

    assert [row["cpu"] for row in RunFiles(run_dir).read_evals()] == [cpu_model()] * 2


def test_ctrl_c_says_how_to_resume_and_the_same_command_does(tmp_path, hopper_file, monkeypatch, capsys):
    from torchrl_duq.cli import console

    monkeypatch.delenv("TORCHRL_DUQ_TRACEBACK", raising=False)
    argv = ["train", "--algo", "td3bc", "--dataset", str(hopper_file), "--steps", "20", "--batch-size", "32",
            "--hidden", "16", "--eval-interval", "10", "--eval-episodes", "1", "--eval-max-steps", "10",
            "--checkpoint-interval", "5", "--no-progress"]
    assert console([*argv, "--out-dir", str(tmp_path / "whole")]) == 0
    save = RunFiles.save_checkpoint
    saved = []

    def interrupted_after_the_second(self, state):  # Ctrl-C just after the step-10 checkpoint
        save(self, state)
        saved.append(state["step"])
        if len(saved) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(RunFiles, "save_checkpoint", interrupted_after_the_second)
    capsys.readouterr()
    assert console([*argv, "--out-dir", str(tmp_path / "split")]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == (
        "torchrl-duq train: interrupted. The run keeps its last checkpoint (every --checkpoint-interval steps "
        "and at each evaluation) and its evaluations: the same command resumes it from there."
    )
    run_dir = tmp_path / "split" / "hopper" / "td3bc-original" / "seed0"
    assert saved == [5, 10] and RunFiles(run_dir).status() == "interrupted"
    monkeypatch.setattr(RunFiles, "save_checkpoint", save)
    assert console([*argv, "--out-dir", str(tmp_path / "split")]) == 0
    whole = RunFiles(tmp_path / "whole" / "hopper" / "td3bc-original" / "seed0").read_evals()
    assert [r["returns"] for r in RunFiles(run_dir).read_evals()] == [r["returns"] for r in whole]


def test_a_runs_data_record_keeps_the_rollouts_layout():
    # the same policy and seed make other data with other rollout workers (each rolls out its own
    # seeded share): the run records them beside the CPU, not as part of the data's identity
    from torchrl_duq.train.loop import _DATA_IDENTITY, _dataset_metadata

    class Buffer:
        metadata = {"name": "halfcheetah-medium", "cpu": "AMD EPYC", "workers": 2, "num_envs": 16, "episodes": 1024}

    assert _dataset_metadata(Buffer()) == {"name": "halfcheetah-medium", "cpu": "AMD EPYC", "workers": 2, "num_envs": 16}
    assert "workers" not in _DATA_IDENTITY  # runs that recorded none still resume


@pytest.mark.parametrize("algo", ["cql", "bcq"])
def test_bf16_and_plain_kernels_train(tmp_path, hopper_data, monkeypatch, algo):
    asked = []
    make_update = loop.make_update
    monkeypatch.setattr(loop, "make_update", lambda agent, **kw: asked.append(kw) or make_update(agent, **kw))
    for name, kwargs in (("bf16", {"bf16": True}), ("plain", {"fast_kernels": False})):
        result = train(tiny(tmp_path / name, algo, steps=15, **kwargs), hopper_data)
        assert result["all_finite"] and result["steps"] == 15
    # the run's switch reaches the update (and a buffer without priorities keeps no TD errors)
    assert asked == [{"bf16": True, "keep_priority": False}, {"bf16": False, "keep_priority": False}]


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_plain_kernels_are_the_same_arithmetic_and_bf16_rounds(hopper_data, algo):
    # fast_kernels switches fused Adam, in-place ReLU and (CQL, SAC) TorchRL's vmap off for a loop
    # over the Q nets: the same losses and steps; bf16 autocast rounds the forward pass
    from torch import nn

    batch = hopper_data.sample(64)

    def run(fast, bf16=False):
        torch.manual_seed(0)
        agent = make_agent(tiny(".", algo, fast_kernels=fast).validate(), make_env("hopper").action_spec, 11)
        update = make_update(agent, bf16=bf16)
        losses = []
        for _ in range(3):
            torch.manual_seed(1)
            losses.append(update(batch.clone(), True))
        return agent, torch.stack([torch.stack([l[k] for k in sorted(l.keys())]) for l in losses])

    fast, fast_losses = run(True)
    plain, plain_losses = run(False)
    assert all(o.defaults["fused"] for o in fast.optimizers.values())
    assert not any(o.defaults["fused"] for o in plain.optimizers.values())
    relus = lambda agent: {m.inplace for net in (agent.loss, agent.policy) for m in net.modules() if isinstance(m, nn.ReLU)}  # noqa: E731
    assert relus(fast) == {True} and relus(plain) == {False}
    if hasattr(fast.loss, "deactivate_vmap"):
        assert fast.loss.deactivate_vmap and not plain.loss.deactivate_vmap
    torch.testing.assert_close(fast_losses, plain_losses, rtol=1e-4, atol=1e-5)
    _, bf16_losses = run(True, bf16=True)
    assert not torch.equal(bf16_losses, fast_losses)
    torch.testing.assert_close(bf16_losses[0], fast_losses[0], rtol=0.1, atol=0.05)


def test_duq_nested_in_a_compose_is_not_applied_twice(tmp_path, hopper_data):
    from torchrl.envs.transforms import Compose, RewardScaling

    from torchrl_duq import DUQTransform

    rb = rollout_buffer()
    duq = DUQTransform(n_clusters=4, seed=0).fit(rb)
    rb.append_transform(Compose(RewardScaling(0.0, 1.0, in_keys=[("next", "reward")]), duq))
    train(tiny(tmp_path, duq=True, n_clusters=4, steps=2, eval_interval=2, eval_episodes=1), rb)
    found = [t for t in loop._all_transforms(rb.transform) if isinstance(t, DUQTransform)]
    assert found == [duq]


def test_code_version_is_dirty_only_for_code_changes(tmp_path):
    import subprocess

    def git(*args):
        return subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True, text=True).stdout

    version = loop.code_version.__wrapped__  # uncached: the tree changes within the test
    (tmp_path / "torchrl_duq").mkdir()
    (tmp_path / "torchrl_duq" / "a.py").write_text("x = 1\n")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "evals.jsonl").write_text("{}\n")
    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    clean = version(tmp_path)
    assert clean["git_commit"] == git("rev-parse", "HEAD").strip() and clean["git_dirty"] is False
    # a sweep rewriting its run files leaves the code clean
    (tmp_path / "results" / "evals.jsonl").write_text("{}\n{}\n")
    (tmp_path / "results" / "new.json").write_text("{}")
    assert version(tmp_path)["git_dirty"] is False
    # an edited or a new, uncommitted module is a dirty code version
    (tmp_path / "torchrl_duq" / "b.py").write_text("y = 2\n")
    assert version(tmp_path)["git_dirty"] is True
    (tmp_path / "torchrl_duq" / "b.py").unlink()
    (tmp_path / "torchrl_duq" / "a.py").write_text("x = 2\n")
    assert version(tmp_path)["git_dirty"] is True
    assert version(tmp_path / "torchrl_duq")["git_commit"] is None  # not the checkout's root


def test_a_run_that_fails_before_writing_leaves_no_empty_folder(tmp_path):
    # the lock made the run's folder (and the out dir above it): a run that fails before its
    # first file (here, its dataset file is missing) removes the folders it made, and no others
    missing = tmp_path / "nowhere" / "hopper-medium.hdf5"
    cfg = tiny(tmp_path, "td3bc", dataset=str(missing), out_dir=str(tmp_path / "runs" / "a"))
    with pytest.raises(FileNotFoundError, match="nowhere"):
        train(cfg)
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    kept = tmp_path / "kept"
    kept.mkdir()
    cfg = tiny(tmp_path, "td3bc", dataset=str(missing), out_dir=str(kept))
    with pytest.raises(FileNotFoundError, match="nowhere"):
        train(cfg)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept"] and list(kept.iterdir()) == []


def test_run_lock_keeps_a_folder_the_run_wrote_into(tmp_path):
    with loop.run_lock(tmp_path / "new" / "run"):
        (tmp_path / "new" / "run" / "config.json").write_text("{}")
    assert (tmp_path / "new" / "run" / "config.json").read_text() == "{}"
    assert not (tmp_path / "new" / "run" / ".lock").exists()


def test_a_finished_run_extended_to_more_steps_records_its_new_budget(tmp_path, hopper_data, monkeypatch):
    # its old result.json stays until the new end; config.json's budget tells the report that it
    # is the old budget's (before, until the next evaluation the run read as finished at 30)
    from torchrl_duq.report import _read_run

    cfg = tiny(tmp_path, steps=30, checkpoint_interval=15)
    train(cfg, hopper_data)
    files = RunFiles(cfg.run_dir())
    assert _read_run(files.dir)["result"]["steps"] == 30
    longer = dataclasses.replace(cfg, steps=60)
    monkeypatch.setattr(loop, "make_update", counting_updates([], die_after=5))
    with pytest.raises(KeyboardInterrupt):
        train(longer, hopper_data)
    assert files.read_config()["steps"] == 60 and files.read_result()["steps"] == 30
    assert [row["step"] for row in files.read_evals()] == [15, 30]
    assert _read_run(files.dir)["result"] is None
    monkeypatch.undo()
    assert train(longer, hopper_data)["steps"] == 60 and _read_run(files.dir)["result"]["steps"] == 60


def test_a_finished_run_is_not_returned_for_other_data(tmp_path, hopper_data):
    # its result.json was returned for any buffer (or a file made anew), and nothing said so
    cfg = tiny(tmp_path, steps=15)
    first = train(cfg, hopper_data)
    assert train(cfg, hopper_data) == first  # the same data: its result, nothing trained
    other = rollout_buffer(n=N - 50, seed=1)
    with pytest.raises(ConfigMismatchError, match=rf"finished on other data than this buffer holds \(transitions: then {N}, "
                       rf"now {N - 50}\): its result is not this data's"):
        train(cfg, other)
    assert RunFiles(cfg.run_dir()).read_result() == first


def test_a_logger_whose_package_is_missing_is_refused_before_anything_is_written(tmp_path, hopper_data, monkeypatch):
    # TorchRL's logger imported its package after the run's folder was made: a traceback, and a config.json left
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    cfg = tiny(tmp_path, logger="wandb")
    with pytest.raises(ValueError, match=r"logger='wandb' needs the 'wandb' package, which is not installed: `pip install wandb`"):
        train(cfg, hopper_data)
    assert not Path(cfg.run_dir()).exists()


def test_demo_prints_the_same_on_a_first_run_and_a_cached_one(tmp_path, monkeypatch, capsys):
    # the README's main job: its sampled batch drew after the dataset's rollout had used torch's RNG
    # on a first run only (65.4% of the reward kept, then 75.9% at the same seed)
    from torchrl_duq.cli import main

    monkeypatch.setenv("TORCHRL_DUQ_DATASETS", str(tmp_path / "datasets"))
    lines = []
    for run in ("made", "cached"):
        args = ["demo", "--size", "600", "--steps", "2", "--n-clusters", "8", "--eval-episodes", "1",
                "--out-dir", str(tmp_path / run)]
        assert main(args) == 0
        lines.append(next(line for line in capsys.readouterr().out.splitlines() if line.startswith("DUQ on 600")))
    assert lines[0] == lines[1] and "of its reward" in lines[0]
    # the same --out-dir again under other settings: refused before the dataset is rolled out
    import torchrl_duq.data as data

    monkeypatch.setattr(data, "small_dataset", lambda *a, **k: pytest.fail("rolled out first"))
    base = ["demo", "--steps", "2", "--n-clusters", "8", "--eval-episodes", "1", "--out-dir", str(tmp_path / "made")]
    with pytest.raises(ConfigMismatchError, match=r"holds a demo run on 600 transitions, not --size 700: give --size 600"):
        main([*base, "--size", "700"])
    with pytest.raises(ConfigMismatchError, match=r"n_clusters: saved 8 vs now 16"):
        main([*base[:4], "16", *base[5:], "--size", "600"])
