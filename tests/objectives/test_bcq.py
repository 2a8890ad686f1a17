import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import SoftUpdate
from torchrl.objectives.utils import ValueEstimators

from torchrl_duq.objectives import BCQLoss, BCQPerturbation, BCQPolicy, BCQVAE

# Most tests call the loss without a SoftUpdate, which TorchRL warns about.
pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")

N_OBS, N_ACT = 4, 2


def parameters_of(params):
    return [p for p in params.values(True, True) if isinstance(p, torch.nn.Parameter)]


def make_loss(obs_key="observation", action_key="action", bounds=(-1.0, 1.0), phi=0.05, **kwargs):
    actor = TensorDictModule(
        BCQPerturbation(N_OBS, N_ACT, phi=phi, num_cells=(32, 32), bounds=bounds),
        in_keys=[obs_key, action_key],
        out_keys=[action_key],
    )
    qvalue = ValueOperator(
        MLP(N_OBS + N_ACT, 1, num_cells=(32, 32)), in_keys=[obs_key, action_key], out_keys=["state_action_value"]
    )
    vae = BCQVAE(N_OBS, N_ACT, num_cells=(32, 32), bounds=bounds)
    loss = BCQLoss(actor, qvalue, vae, bounds=bounds, **kwargs)
    return loss


def make_data(n=64, obs_key="observation", action_key="action", reward_key="reward", seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, N_OBS, generator=g)
    # A deterministic behaviour policy, so the VAE has something to learn.
    action = torch.tanh(obs[:, :N_ACT])
    return TensorDict(
        {
            obs_key: obs,
            action_key: action,
            ("next", obs_key): torch.randn(n, N_OBS, generator=g),
            ("next", reward_key): action.sum(-1, keepdim=True),
            ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        [n],
    )


def test_forward_keys_and_finite():
    loss = make_loss()
    loss.make_value_estimator(gamma=0.99)
    data = make_data()
    torch.manual_seed(5)
    out = loss(data)
    assert {"loss_actor", "loss_qvalue", "loss_vae"} <= set(out.keys())
    assert all(torch.isfinite(v).all() for v in out.values())
    assert set(loss.in_keys) >= {"observation", "action", ("next", "observation"), ("next", "reward")}
    # the values, recomputed here from the real modules (BCQVAE, each Q network called on its own)
    # with the same draws: the VAE's reparameterised noise, the target's clipped latents for
    # num_samples=10 actions per next state, then the actor's latent
    n, k, vae = 64, loss.num_samples, loss.vae_network
    obs, action, next_obs = data["observation"], data["action"], data["next", "observation"]

    def q(params, j, s, a):
        with params[j].to_module(loss.qvalue_network):
            return loss.qvalue_network(TensorDict({"observation": s, "action": a}, s.shape[:-1]))["state_action_value"][..., 0]

    def perturb(params, s, a):
        with params.to_module(loss.actor_network):
            return loss.actor_network(TensorDict({"observation": s, "action": a}, s.shape[:-1]))["action"]

    torch.manual_seed(5)
    with torch.no_grad():
        mean, log_std = vae.encoder(torch.cat([obs, action], -1)).chunk(2, -1)
        std = log_std.clamp(-4, 15).exp()
        recon = vae.decode(obs, mean + std * torch.randn(n, vae.latent_dim))
        z = torch.randn(n, k, vae.latent_dim).clamp(-0.5, 0.5)
        z_actor = torch.randn(n, vae.latent_dim).clamp(-0.5, 0.5)
        rep = next_obs.unsqueeze(1).expand(n, k, N_OBS)
        a_next = perturb(loss.target_actor_network_params, rep, vae.decode(rep, z))
        q1, q2 = (q(loss.target_qvalue_network_params, j, rep, a_next) for j in (0, 1))
        y = data["next", "reward"][:, 0] + 0.99 * (0.75 * torch.minimum(q1, q2) + 0.25 * torch.maximum(q1, q2)).max(1).values
        pred = torch.stack([q(loss.qvalue_network_params, j, obs, action) for j in (0, 1)])
        kl = 0.5 * (mean**2 + std**2 - 1 - torch.log(std**2))
        a_actor = perturb(loss.actor_network_params, obs, vae.decode(obs, z_actor))
        actor_q = q(loss.qvalue_network_params, 0, obs, a_actor)
    torch.testing.assert_close(out["target_value"], y.mean())
    torch.testing.assert_close(out["loss_qvalue"], ((pred - y) ** 2).sum(0).mean())
    torch.testing.assert_close(out["pred_value"], pred.mean())
    torch.testing.assert_close(out["loss_vae"], ((recon - action) ** 2).mean(-1).mean() + 0.5 * kl.mean(-1).mean())
    torch.testing.assert_close(out["loss_actor"], -actor_q.mean())
    torch.testing.assert_close(data["td_error"], (pred - y).abs().max(0).values)


def test_loss_decreases_on_toy_problem():
    torch.manual_seed(0)
    loss = make_loss()
    # gamma=0 makes the Q target the reward, a fixed regression target.
    loss.make_value_estimator(gamma=0.0)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-3)
    data = make_data(256)
    first = loss(data).detach()
    for _ in range(150):
        out = loss(data)
        total = out["loss_actor"] + out["loss_qvalue"] + out["loss_vae"]
        optim.zero_grad()
        total.backward()
        optim.step()
    last = loss(data).detach()
    assert last["loss_vae"] < 0.5 * first["loss_vae"]
    assert last["loss_qvalue"] < 0.1 * first["loss_qvalue"]
    # The actor learns to push Q up: the reward grows with the action.
    assert last["loss_actor"] < first["loss_actor"]


def test_losses_touch_disjoint_parameters():
    loss = make_loss()
    loss.make_value_estimator(gamma=0.99)
    out = loss(make_data())
    out["loss_actor"].backward()
    assert all(p.grad is None for p in loss.vae_network.parameters())
    assert all(p.grad is None for p in loss.qvalue_network_params.values(True, True))
    assert any(p.grad is not None for p in loss.actor_network_params.values(True, True))


def test_target_networks_update():
    loss = make_loss()
    loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, tau=0.5)
    with torch.no_grad():
        for p in parameters_of(loss.actor_network_params) + parameters_of(loss.qvalue_network_params):
            p.add_(1.0)
    before_actor = loss.target_actor_network_params.clone()
    before_q = loss.target_qvalue_network_params.clone()
    updater.step()
    for before, target, current in (
        (before_actor, loss.target_actor_network_params, loss.actor_network_params),
        (before_q, loss.target_qvalue_network_params, loss.qvalue_network_params),
    ):
        for key, value in target.items(True, True):
            if not isinstance(current.get(key), torch.nn.Parameter):
                continue
            expected = 0.5 * before.get(key) + 0.5 * current.get(key).data
            torch.testing.assert_close(value.data, expected)
            assert not torch.equal(value.data, before.get(key))


def test_targets_are_used_in_qvalue_target():
    torch.manual_seed(0)
    loss = make_loss()
    loss.make_value_estimator(gamma=0.99)
    data = make_data()
    torch.manual_seed(1)
    target_before = loss(data.clone())["target_value"]
    with torch.no_grad():
        for p in parameters_of(loss.actor_network_params) + parameters_of(loss.qvalue_network_params):
            p.add_(1.0)
    torch.manual_seed(1)
    # Only the current networks changed: the target, read from target networks, does not.
    torch.testing.assert_close(loss(data.clone())["target_value"], target_before)


def test_set_keys_renames():
    loss = make_loss(obs_key="obs", action_key="act")
    loss.set_keys(observation="obs", action="act", reward="reward_original")
    loss.make_value_estimator(gamma=0.0)
    data = make_data(obs_key="obs", action_key="act", reward_key="reward_original")
    out = loss(data)
    assert torch.isfinite(out["loss_qvalue"])
    # With gamma=0 the target is exactly the renamed reward.
    torch.testing.assert_close(out["target_value"], data["next", "reward_original"].mean())
    assert "obs" in loss.in_keys and ("next", "reward_original") in loss.in_keys
    policy = loss.make_policy()
    assert policy(TensorDict({"obs": torch.randn(3, N_OBS)}, [3]))["act"].shape == (3, N_ACT)


def test_modules_keyed_apart_from_the_loss_are_named_before_any_loss():
    data = make_data(obs_key="obs", action_key="act")
    loss = make_loss(obs_key="obs", action_key="act")  # tensor_keys left at observation / action
    loss.make_value_estimator(gamma=0.99)
    with pytest.raises(KeyError, match=r"feeds actor_network 'observation' and 'action' only .* reads \['obs', 'act'\]: .*set_keys"):
        loss(data)
    with pytest.raises(KeyError, match="feeds actor_network"):
        loss.make_policy()
    loss.set_keys(observation="obs")  # half the fix: the action key still differs
    with pytest.raises(KeyError, match=r"feeds actor_network 'obs' and 'action' only .* reads \['act'\]"):
        loss(data)
    loss.set_keys(action="act")
    assert torch.isfinite(loss(data)["loss_qvalue"])
    # a Q network writing elsewhere than tensor_keys.state_action_value
    actor = TensorDictModule(BCQPerturbation(N_OBS, N_ACT, num_cells=(8,)), ["observation", "action"], ["action"])
    qvalue = ValueOperator(MLP(N_OBS + N_ACT, 1, num_cells=(8,)), in_keys=["observation", "action"], out_keys=["q"])
    loss = BCQLoss(actor, qvalue, BCQVAE(N_OBS, N_ACT, num_cells=(8,)))
    loss.make_value_estimator(gamma=0.99)
    with pytest.raises(KeyError, match=r"reads qvalue_network's output at 'state_action_value' .* writes \['q'\]: call loss.set_keys\(state_action_value=...\)"):
        loss(make_data())
    loss.set_keys(state_action_value="q")
    assert torch.isfinite(loss(make_data())["loss_qvalue"])


def test_make_value_estimator():
    loss = make_loss()
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.5)
    assert loss.value_estimator.gamma == 0.5
    with pytest.raises(NotImplementedError, match="BCQLoss"):
        loss.make_value_estimator(ValueEstimators.GAE)


def test_bounds_validation():
    actor = TensorDictModule(BCQPerturbation(N_OBS, N_ACT, num_cells=(8,)), ["observation", "action"], ["action"])
    qvalue = ValueOperator(MLP(N_OBS + N_ACT, 1, num_cells=(8,)), in_keys=["observation", "action"])
    # neither given: the bounds the BCQ modules clip to, (-1, 1) by default
    loss = BCQLoss(actor, qvalue, BCQVAE(N_OBS, N_ACT, num_cells=(8,)))
    assert loss.min_action.tolist() == [-1.0, -1.0] and loss.max_action.tolist() == [1.0, 1.0]
    # ... and with modules of no known bounds, the loss asks for them
    plain = TensorDictModule(nn.Linear(N_OBS + N_ACT, N_ACT), ["observation", "action"], ["action"])
    with pytest.raises(ValueError, match="exactly one of 'action_spec' and 'bounds'"):
        BCQLoss(plain, qvalue, nn.Identity())
    with pytest.raises(ValueError, match="exactly one of 'action_spec' and 'bounds'"):
        BCQPerturbation(N_OBS, N_ACT, bounds=(-1.0, 1.0), action_spec=Bounded(-1.0, 1.0, shape=(N_ACT,)))
    # the modules clip the actions: the loss's bounds must be theirs
    with pytest.raises(ValueError, match=r"bounds \(-2.0, 2.0\).*BCQPerturbation was built with \(\[-1.0, -1.0\], \[1.0, 1.0\]\)"):
        BCQLoss(actor, qvalue, BCQVAE(N_OBS, N_ACT, num_cells=(8,), bounds=(-2.0, 2.0)), bounds=(-2.0, 2.0))
    actor2 = TensorDictModule(BCQPerturbation(N_OBS, N_ACT, num_cells=(8,), bounds=(-2.0, 2.0)), ["observation", "action"], ["action"])
    with pytest.raises(ValueError, match="BCQVAE was built with"):
        BCQLoss(actor2, qvalue, BCQVAE(N_OBS, N_ACT, num_cells=(8,)), bounds=(-2.0, 2.0))
    with pytest.raises(ValueError, match="BCQVAE was built with"):  # neither given: the modules disagree
        BCQLoss(actor2, qvalue, BCQVAE(N_OBS, N_ACT, num_cells=(8,)))


def test_modules_take_the_env_action_spec_once():
    # as TorchRL's modules take a spec: the bounds of one action spec, for the modules and the loss
    spec = Bounded(torch.tensor([-2.0, 0.0]), torch.tensor([1.0, 3.0]), shape=(N_ACT,))
    actor = TensorDictModule(BCQPerturbation(N_OBS, N_ACT, num_cells=(8,), action_spec=spec), ["observation", "action"], ["action"])
    vae = BCQVAE(N_OBS, N_ACT, num_cells=(8,), action_spec=spec)
    assert actor.module.action_low.tolist() == [-2.0, 0.0] and actor.module.action_high.tolist() == [1.0, 3.0]
    assert vae.action_center.tolist() == [-0.5, 1.5] and vae.action_scale.tolist() == [1.5, 1.5]
    qvalue = ValueOperator(MLP(N_OBS + N_ACT, 1, num_cells=(8,)), in_keys=["observation", "action"])
    loss = BCQLoss(actor, qvalue, vae)
    assert loss.min_action.tolist() == [-2.0, 0.0] and loss.max_action.tolist() == [1.0, 3.0]
    torch.manual_seed(0)
    action = loss.make_policy()(TensorDict({"observation": torch.randn(32, N_OBS)}, [32]))["action"]
    assert spec.is_in(action)


def test_actor_loss_is_minus_the_first_q():
    loss = make_loss()
    loss.make_value_estimator(gamma=0.99)
    data = make_data()
    torch.manual_seed(3)
    got, _ = loss.actor_loss(data)
    torch.manual_seed(3)  # the same VAE samples
    with torch.no_grad():
        sampled = loss.vae_network.decode(data["observation"])
        action = loss._perturb(data["observation"], sampled, loss.actor_network_params)
        both = loss._qvalues(data["observation"], action, loss.qvalue_network_params)
    assert both.shape == (2, 64) and not torch.allclose(both[0], both[1])  # Q_1 and Q_2 differ
    torch.testing.assert_close(got, -both[0].mean())


@pytest.mark.parametrize("phi", [0.05, 0.3])
def test_policy_within_phi_of_vae_samples(phi):
    torch.manual_seed(0)
    loss = make_loss(phi=phi, num_samples=7)
    loss.make_value_estimator(gamma=0.99)
    policy = loss.make_policy()
    assert isinstance(policy, BCQPolicy) and policy.num_samples == 7
    obs = torch.randn(16, N_OBS)
    torch.manual_seed(3)
    action = policy(TensorDict({"observation": obs}, [16]))["action"]
    torch.manual_seed(3)
    candidates = loss.vae_network.decode(obs.unsqueeze(1).expand(16, 7, N_OBS))
    distance = (action.unsqueeze(1) - candidates).abs().amax(-1).amin(-1)
    assert (distance <= phi + 1e-6).all()
    assert (action.abs() <= 1).all()


def test_policy_actions_inside_action_spec():
    low, high = torch.tensor([-2.0, 0.0]), torch.tensor([1.0, 3.0])
    spec = Bounded(low, high, shape=(N_ACT,))
    actor = TensorDictModule(
        BCQPerturbation(N_OBS, N_ACT, phi=0.5, num_cells=(16,), bounds=(low, high)),
        in_keys=["observation", "action"],
        out_keys=["action"],
    )
    qvalue = ValueOperator(MLP(N_OBS + N_ACT, 1, num_cells=(16,)), in_keys=["observation", "action"])
    loss = BCQLoss(actor, qvalue, BCQVAE(N_OBS, N_ACT, num_cells=(16,), bounds=(low, high)), action_spec=spec)
    policy = loss.make_policy(num_samples=5)
    vae, net = loss.vae_network, actor.module.net

    def by_hand(obs, seed):
        # 5 VAE candidates per state (clipped latents), each moved by at most phi * half-width and
        # clipped into [low, high]; the one of the largest Q_1, computed with Q_1's own parameters
        torch.manual_seed(seed)
        flat = obs.reshape(-1, N_OBS)
        rep = flat.unsqueeze(1).expand(len(flat), 5, N_OBS)
        with torch.no_grad():
            candidates = vae.decode(rep, torch.randn(len(flat), 5, vae.latent_dim).clamp(-0.5, 0.5))
            moved = candidates + 0.5 * (high - low) / 2 * torch.tanh(net(torch.cat([rep, candidates], -1)))
            moved = torch.maximum(torch.minimum(moved, high), low)
            with loss.qvalue_network_params[0].to_module(qvalue):
                q1 = qvalue(TensorDict({"observation": rep, "action": moved}, [len(flat), 5]))["state_action_value"][..., 0]
        return moved[torch.arange(len(flat)), q1.argmax(1)].reshape(*obs.shape[:-1], N_ACT)

    # Unbatched and batched inputs, as an env rollout and a batch give them.
    obs = 10 * torch.randn(N_OBS)
    torch.manual_seed(1)
    single = policy(TensorDict({"observation": obs}, []))["action"]
    assert single.shape == (N_ACT,) and spec.is_in(single)
    torch.testing.assert_close(single, by_hand(obs, 1), rtol=0, atol=1e-6)
    obs = 10 * torch.randn(2, 50, N_OBS)
    torch.manual_seed(2)
    batch = policy(TensorDict({"observation": obs}, [2, 50]))["action"]
    assert batch.shape == (2, 50, N_ACT) and spec.is_in(batch)
    torch.testing.assert_close(batch, by_hand(obs, 2), rtol=0, atol=1e-6)
    # states this far out give actions on the bounds themselves (the clip of the perturbation)
    assert bool(((batch == low) | (batch == high)).any())


def test_policy_in_env_rollout():
    from torchrl_duq.envs import env_info, make_env

    info = env_info("hopper")
    env = make_env("hopper", seed=0)
    actor = TensorDictModule(
        BCQPerturbation(info.obs_dim, info.action_dim, num_cells=(16,)),
        in_keys=["observation", "action"],
        out_keys=["action"],
    )
    qvalue = ValueOperator(MLP(info.obs_dim + info.action_dim, 1, num_cells=(16,)), in_keys=["observation", "action"])
    vae = BCQVAE(info.obs_dim, info.action_dim, num_cells=(16,))
    loss = BCQLoss(actor, qvalue, vae, action_spec=env.action_spec)
    policy = loss.make_policy()
    torch.manual_seed(0)
    td = env.rollout(5, policy)
    assert env.action_spec.is_in(td["action"])
    # each step's action is the policy's choice at the state the env gave (the same latent draws)
    torch.manual_seed(0)
    again = torch.stack([policy(TensorDict({"observation": obs}, []))["action"] for obs in td["observation"]])
    torch.testing.assert_close(td["action"], again, rtol=0, atol=0)
    assert not torch.equal(td["observation"][0], td["observation"][1])  # the env moved between steps


@pytest.mark.parametrize("target_rows", [7, 64])
def test_the_target_in_blocks_is_the_target_in_one_pass(target_rows):
    # blocks of states keep the [states x samples, hidden] activations small (speed); the
    # latents are drawn for the whole batch, so every state's target is the one-pass one
    data = make_data()
    outs = []
    for rows in (10**9, target_rows):
        torch.manual_seed(0)
        loss = make_loss(num_samples=10)
        loss.target_rows = rows
        loss.make_value_estimator(gamma=0.99)
        torch.manual_seed(1)
        outs.append(loss(data.clone()))
    torch.testing.assert_close(outs[1]["target_value"], outs[0]["target_value"])
    torch.testing.assert_close(outs[1]["loss_qvalue"], outs[0]["loss_qvalue"])


def test_deactivate_vmap_gives_the_same_losses():
    data = make_data()
    outs = []
    for deactivate in (False, True):
        torch.manual_seed(0)
        loss = make_loss(deactivate_vmap=deactivate)
        loss.make_value_estimator(gamma=0.99)
        torch.manual_seed(1)
        outs.append(loss(data.clone()))
    for key in ("loss_actor", "loss_qvalue", "loss_vae"):
        torch.testing.assert_close(outs[0][key], outs[1][key])


def losses(loss, data, seed=0):
    torch.manual_seed(seed)  # the same VAE draws for every call
    return loss(data.clone())


def test_n_step_data_discounts_by_gamma_to_the_n():
    # MultiStep data carries steps_to_next_obs; the target used gamma whatever it held
    data = make_data()
    loss = make_loss()
    loss.make_value_estimator(gamma=0.9)
    plain = losses(loss, data)["loss_qvalue"]
    three = losses(loss, data.set("steps_to_next_obs", torch.full((64, 1), 3)))["loss_qvalue"]
    loss.make_value_estimator(gamma=0.9**3)
    want = losses(loss, data.exclude("steps_to_next_obs"))["loss_qvalue"]
    torch.testing.assert_close(three, want)
    assert not torch.allclose(three, plain)


def test_priority_weights_weigh_each_sample_and_reduction_none_gives_them():
    data = make_data()
    weighted = make_loss()
    weighted.make_value_estimator(gamma=0.99)
    each = make_loss(reduction="none")
    each.load_state_dict(weighted.state_dict())
    each.make_value_estimator(gamma=0.99)
    per_sample = losses(each, data)
    mean = losses(weighted, data)
    for key in ("loss_qvalue", "loss_actor", "loss_vae"):
        assert per_sample[key].shape == (64,)
        torch.testing.assert_close(per_sample[key].mean(), mean[key])
    w = torch.linspace(0.0, 2.0, 64)
    got = losses(weighted, data.clone().set("priority_weight", w))
    for key in ("loss_qvalue", "loss_actor", "loss_vae"):
        torch.testing.assert_close(got[key], (per_sample[key] * w).sum() / w.sum())
    # use_prioritized_weights=False, as TorchRL's losses take it: the weights are not read
    unweighted = make_loss(use_prioritized_weights=False)
    unweighted.load_state_dict(weighted.state_dict())
    unweighted.make_value_estimator(gamma=0.99)
    got = losses(unweighted, data.clone().set("priority_weight", w))
    for key in ("loss_qvalue", "loss_actor", "loss_vae"):
        torch.testing.assert_close(got[key], mean[key])
    with pytest.raises(ValueError, match="reduction must be 'mean', 'sum' or 'none', got 'max'"):
        make_loss(reduction="max")


def test_gamma_belongs_to_the_value_estimator():
    # as TorchRL's CQLLoss, the loss refuses a discount of its own and says where it goes
    with pytest.raises(TypeError, match=r"BCQLoss takes no gamma.*loss\.make_value_estimator\(gamma=\.\.\.\)"):
        make_loss(gamma=0.9)
    loss = make_loss()
    loss.make_value_estimator(gamma=0.9)
    assert loss.value_estimator.gamma == pytest.approx(0.9)


def test_td_error_is_the_largest_absolute_error_over_the_q_networks():
    # |Q_j - y| as TorchRL's SAC and TD3 write it for a prioritised buffer (it was squared)
    data = make_data()
    loss = make_loss()
    loss.make_value_estimator(gamma=0.99)
    loss.value_estimator.value_estimate = lambda td, **kwargs: torch.zeros(64, 1)  # y = 0
    loss(data)
    pred = loss._qvalues(data["observation"], data["action"], loss.qvalue_network_params)
    assert pred.shape == (2, 64)
    torch.testing.assert_close(data["td_error"], pred.abs().max(0).values.detach())


def test_reset_parameters_recursive_resets_the_vae_too():
    loss = make_loss()
    before = {k: v.clone() for k, v in loss.vae_network.state_dict().items()}
    actor_before = parameters_of(loss.actor_network_params)[0].detach().clone()
    q_before = [p.detach().clone() for p in parameters_of(loss.qvalue_network_params)]
    torch.manual_seed(0)
    loss.reset_parameters_recursive()
    assert not torch.equal(parameters_of(loss.actor_network_params)[0], actor_before)
    changed = [k for k, v in loss.vae_network.state_dict().items() if not torch.equal(v, before[k])]
    assert changed and all(k.endswith(("weight", "bias")) for k in changed)
    # each Q network re-initialised as nn.Linear does, on its own fan-in: uniform within
    # 1/sqrt(fan_in), filling it (the stacked [2, out, in] weights reset as one gave 1/sqrt(out * fan_in))
    weights = [(k, v.detach()) for k, v in loss.qvalue_network_params.items(True, True) if k[-1] == "weight"]
    assert len(weights) == 3 and all(w.shape[0] == 2 for _, w in weights)
    for _, w in weights:
        bound = w.shape[-1] ** -0.5
        for copy in w:
            assert 0.75 * bound < float(copy.abs().max()) <= bound
        assert not torch.equal(w[0], w[1])
    assert all(not torch.equal(p, q) for p, q in zip(parameters_of(loss.qvalue_network_params), q_before))
    assert all(isinstance(p, torch.nn.Parameter) for p in loss.qvalue_network_params.values(True, True))
    # the targets start as copies of the new networks, as in a new loss
    for params in ("actor_network_params", "qvalue_network_params"):
        for p, t in zip(getattr(loss, params).values(True, True), getattr(loss, f"target_{params}").values(True, True)):
            torch.testing.assert_close(t, p.detach(), rtol=0, atol=0)


class _FixedVAE(torch.nn.Module):
    """A behaviour model with known outputs: ``decode`` proposes the same candidate actions for
    every state (candidate 0 alone without a sample dimension); ``forward`` gives a fixed
    reconstruction and latent Gaussian."""

    latent_dim = 1

    def __init__(self, candidates, recon, mean, std):
        super().__init__()
        self.candidates, self.recon, self.mean, self.std = candidates, recon, mean, std

    def decode(self, observation, z=None):
        if observation.ndim == 3:  # [n, num_samples, D]: one candidate per sample
            return self.candidates.expand(observation.shape[0], *self.candidates.shape).clone()
        return self.candidates[0].expand(*observation.shape[:-1], self.candidates.shape[-1]).clone()

    def forward(self, observation, action):
        return self.recon, self.mean, self.std


def test_losses_and_policy_against_a_hand_computation():
    # Linear Q networks of known weights, the identity perturbation (phi = 0) and fixed VAE
    # candidates: the target, the three losses, the TD error and the chosen action, each computed
    # here from Fujimoto et al.'s formulas in float64, over a batch half of whose rows terminate.
    n_obs, n_act, n, k = 2, 1, 6, 3
    g = torch.Generator().manual_seed(0)
    candidates = torch.tensor([[-0.5], [0.2], [0.9]])
    recon, mean, std = torch.rand(n, n_act, generator=g), torch.randn(n, 1, generator=g), torch.rand(n, 1, generator=g) + 0.5
    vae = _FixedVAE(candidates, recon, mean, std)
    actor = TensorDictModule(BCQPerturbation(n_obs, n_act, phi=0.0, num_cells=(4,)),
                             in_keys=["observation", "action"], out_keys=["action"])
    qvalue = ValueOperator(MLP(n_obs + n_act, 1, num_cells=[]), in_keys=["observation", "action"])
    loss = BCQLoss(actor, qvalue, vae, bounds=(-1.0, 1.0), num_samples=k, lmbda=0.75, reduction="none")
    loss.make_value_estimator(gamma=0.9)
    # Q_j(s, a) = w_j . [s, a] + b_j; the two nets cross over within the data (min and max swap)
    w = torch.tensor([[[1.0, -2.0, 3.0]], [[-1.0, 0.5, -2.0]]])
    b = torch.tensor([[0.1], [-0.2]])
    w_target, b_target = w * 0.5 + 0.25, b - 0.3
    with torch.no_grad():
        loss.qvalue_network_params["module", "0", "weight"].copy_(w)
        loss.qvalue_network_params["module", "0", "bias"].copy_(b)
        loss.target_qvalue_network_params["module", "0", "weight"].copy_(w_target)
        loss.target_qvalue_network_params["module", "0", "bias"].copy_(b_target)
    obs, next_obs = torch.randn(n, n_obs, generator=g), torch.randn(n, n_obs, generator=g)
    action, reward = torch.rand(n, n_act, generator=g) * 2 - 1, torch.randn(n, 1, generator=g)
    terminated = torch.tensor([[True], [False]] * (n // 2))
    data = TensorDict({"observation": obs, "action": action,
                       ("next", "observation"): next_obs, ("next", "reward"): reward,
                       ("next", "done"): terminated.clone(), ("next", "terminated"): terminated}, [n])
    out = loss(data)

    def q(weights, bias, s, a):  # [2] values of the two nets
        x = torch.cat([s, a]).double()
        return torch.stack([weights[j, 0].double() @ x + bias[j, 0].double() for j in range(2)])

    y = torch.zeros(n, dtype=torch.float64)
    loss_q = torch.zeros(n, dtype=torch.float64)
    td_error = torch.zeros(n, dtype=torch.float64)
    for i in range(n):
        soft = [0.75 * q(w_target, b_target, next_obs[i], c).min() + 0.25 * q(w_target, b_target, next_obs[i], c).max()
                for c in candidates]
        y[i] = reward[i, 0].double() + 0.9 * (1 - float(terminated[i, 0])) * max(soft)
        pred = q(w, b, obs[i], action[i])
        loss_q[i] = ((pred - y[i]) ** 2).sum()
        td_error[i] = (pred - y[i]).abs().max()
    torch.testing.assert_close(out["loss_qvalue"].double(), loss_q, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["target_value"].double(), y, rtol=1e-5, atol=1e-5)  # per sample (reduction="none")
    torch.testing.assert_close(data["td_error"].double(), td_error, rtol=1e-5, atol=1e-5)
    # the actor's loss: -Q_1(s, xi(s, G(s))) with G(s) the first candidate and xi the identity
    actor_expected = torch.stack([-q(w, b, obs[i], candidates[0])[0] for i in range(n)])
    torch.testing.assert_close(out["loss_actor"].double(), actor_expected, rtol=1e-5, atol=1e-5)
    # the VAE's: the squared reconstruction error plus half the KL of N(mean, std) to N(0, 1)
    kl = 0.5 * (mean.double() ** 2 + std.double() ** 2 - 1 - torch.log(std.double() ** 2))
    vae_expected = ((recon.double() - action.double()) ** 2).mean(-1) + 0.5 * kl.mean(-1)
    torch.testing.assert_close(out["loss_vae"].double(), vae_expected, rtol=1e-5, atol=1e-5)
    # the policy: the candidate of the largest Q_1 (Q_1 grows with the action: the last one)
    chosen = loss.make_policy()(TensorDict({"observation": obs}, [n]))["action"]
    best = torch.stack([torch.stack([q(w, b, obs[i], c)[0] for c in candidates]).argmax() for i in range(n)])
    assert torch.equal(chosen, candidates[best])
    assert torch.equal(best, torch.full((n,), 2))


def test_the_vae_squashes_clips_its_latent_and_clamps_its_log_std_by_hand():
    # BCQVAE's own numbers (the loss tests use a stand-in VAE): the decoder's output goes through
    # tanh into the bounds (d3rlpy 1.x and Fujimoto; d3rlpy 2.x's decoder returns it linear), a
    # drawn latent is clipped to [-0.5, 0.5], and the encoder's log-std is clamped to [-4, 15]
    import math

    vae = BCQVAE(3, 1, latent_dim=2, num_cells=(), bounds=(-2.0, 4.0))  # one Linear each way
    with torch.no_grad():
        vae.decoder[0].weight.zero_()
        vae.decoder[0].bias.fill_(math.atanh(0.5))
    # centre 1, half-width 3: 1 + 3 tanh(atanh(0.5)) = 2.5
    torch.testing.assert_close(vae.decode(torch.zeros(4, 3), torch.zeros(4, 2)), torch.full((4, 1), 2.5))
    with torch.no_grad():  # the decoder's output is the latent's first entry
        vae.decoder[0].weight.zero_()
        vae.decoder[0].weight[0, 3] = 1.0
        vae.decoder[0].bias.zero_()
    torch.manual_seed(0)
    with torch.no_grad():
        z = torch.atanh((vae.decode(torch.zeros(4000, 3)) - 1.0) / 3.0)
    assert float(z.abs().max()) == pytest.approx(0.5, abs=1e-5)  # clipped: P(|z| > 0.5) = 0.62 unclipped
    assert float((z.abs() > 0.4999).float().mean()) == pytest.approx(0.617, abs=0.03)
    with torch.no_grad():  # mean 0; log-std 20 for the first latent entry, -10 for the second
        vae.encoder[0].weight.zero_()
        vae.encoder[0].bias.copy_(torch.tensor([0.0, 0.0, 20.0, -10.0]))
    _, mean, std = vae(torch.zeros(2, 3), torch.zeros(2, 1))
    torch.testing.assert_close(mean, torch.zeros(2, 2))
    torch.testing.assert_close(std, torch.tensor([[math.exp(15.0), math.exp(-4.0)]] * 2))


def test_an_estimator_given_built_and_set_vmap_randomness_work_as_in_torchrls_losses():
    # the next value went under tensor_keys.state_action_value, where an estimator built apart
    # (whose keys the loss does not set) read "state_value" and found None
    from torchrl.objectives.value import TD0Estimator

    data = make_data()
    reference = make_loss()
    reference.make_value_estimator(gamma=0.9)
    expected = losses(reference, data)
    for given in (TD0Estimator(gamma=0.9, value_network=None), TD0Estimator):
        loss = make_loss()
        loss.load_state_dict(reference.state_dict(), strict=False)
        loss.make_value_estimator(given, **({} if isinstance(given, TD0Estimator) else {"gamma": 0.9, "value_network": None}))
        got = losses(loss, data)
        for key in ("loss_qvalue", "loss_actor", "loss_vae", "target_value"):
            torch.testing.assert_close(got[key], expected[key])
    # TorchRL's losses rebuild their vmap with the new randomness (it raised NotImplementedError)
    reference.set_vmap_randomness("different")
    assert reference.vmap_randomness == "different"
    torch.testing.assert_close(losses(reference, data)["loss_qvalue"], expected["loss_qvalue"])  # no dropout: the same


def test_reduction_none_gives_a_batch_shaped_output_of_per_sample_values():
    data = make_data(n=12).reshape(3, 4)  # a [B, T] batch, as TorchRL's losses take
    mean = make_loss()
    mean.make_value_estimator(gamma=0.99)
    each = make_loss(reduction="none")
    each.load_state_dict(mean.state_dict())
    each.make_value_estimator(gamma=0.99)
    per_sample, reduced = losses(each, data), losses(mean, data)
    assert per_sample.batch_size == (3, 4) and per_sample[0].batch_size == (4,)
    for key in ("loss_qvalue", "loss_actor", "loss_vae", "vae_recon", "vae_kl", "pred_value", "target_value"):
        assert per_sample[key].shape == (3, 4), key
        torch.testing.assert_close(per_sample[key].mean(), reduced[key])
    assert reduced.batch_size == () and all(v.shape == () for v in reduced.values())


def test_missing_entries_and_wrong_specs_are_named_with_the_fix():
    from torchrl.data import Composite

    loss = make_loss()
    loss.make_value_estimator(gamma=0.99)
    for key, name in ((("next", "observation"), r"\('next', 'observation'\) \(tensor_keys.observation under 'next'\)"),
                      ("action", r"'action' \(tensor_keys.action\)")):
        with pytest.raises(KeyError, match=rf"BCQLoss reads {name}, which the batch lacks; it holds .*loss.set_keys\("):
            loss(make_data().exclude(key))
    # an actor writing another key than the action it perturbs: the fix is the actor's, not set_keys
    actor = TensorDictModule(BCQPerturbation(N_OBS, N_ACT, num_cells=(8,)), ["observation", "action"], ["perturbed"])
    qvalue = ValueOperator(MLP(N_OBS + N_ACT, 1, num_cells=(8,)), in_keys=["observation", "action"])
    with pytest.raises(KeyError, match=r"writes \['perturbed'\]: have the actor write the action it reads, 'action'\."):
        BCQLoss(actor, qvalue, BCQVAE(N_OBS, N_ACT, num_cells=(8,)))(make_data())
    # specs: a Composite without the action's key (refused at the first forward), a batched env's,
    # one of another action size
    spec = Composite({("agent", "act"): Bounded(-1.0, 1.0, shape=(N_ACT,))})
    unkeyed = make_loss(bounds=None, action_spec=spec)
    unkeyed.make_value_estimator(gamma=0.99)
    assert unkeyed.min_action is None
    with pytest.raises(KeyError, match=r"bounds of 'action' in the Composite action_spec, which holds \('agent', 'act'\): pass the "
                       r"action's own Bounded spec \(action_spec=spec\[key\]\), or name the action's key in it with loss.set_keys"):
        unkeyed(make_data())
    assert make_loss(bounds=None, action_spec=spec[("agent", "act")]).max_action.tolist() == [1.0] * N_ACT
    with pytest.raises(ValueError, match="exactly one of 'action_spec' and 'bounds'"):
        make_loss(bounds=(-1.0, 1.0), action_spec=spec)
    with pytest.raises(ValueError, match=r"action spec of shape \(4, 2\), a batched env's: .*action_spec_unbatched"):
        BCQPerturbation(N_OBS, N_ACT, action_spec=Bounded(-1.0, 1.0, shape=(4, N_ACT)))
    with pytest.raises(ValueError, match=rf"The action bounds have 3 and 3 values for an action of {N_ACT}"):
        BCQPerturbation(N_OBS, N_ACT, bounds=(torch.zeros(3), torch.ones(3)))
    actor = TensorDictModule(BCQPerturbation(N_OBS, N_ACT, num_cells=(8,)), ["observation", "action"], ["action"])
    with pytest.raises(ValueError, match=rf"action bounds of 3 values but its BCQPerturbation acts in {N_ACT} dimensions"):
        BCQLoss(actor, qvalue, BCQVAE(N_OBS, N_ACT, num_cells=(8,)), action_spec=Bounded(-1.0, 1.0, shape=(3,)))


def test_a_composite_spec_is_read_at_the_action_key_set_keys_names():
    # an env's full_action_spec: read at tensor_keys.action as set_keys leaves it, as SACLoss reads
    # its spec late (construction refused a Composite without the default key, and a later
    # set_keys(action=...) was never read)
    from torchrl.data import Composite

    key = ("agent", "act")
    spec = Composite({key: Bounded(-2.0, 2.0, shape=(N_ACT,)), "action": Bounded(-1.0, 1.0, shape=(N_ACT,))})

    def build():
        actor = TensorDictModule(BCQPerturbation(N_OBS, N_ACT, num_cells=(8,), action_spec=spec[key]),
                                 ["observation", key], [key])
        qvalue = ValueOperator(MLP(N_OBS + N_ACT, 1, num_cells=(8,)), in_keys=["observation", key],
                               out_keys=["state_action_value"])
        loss = BCQLoss(actor, qvalue, BCQVAE(N_OBS, N_ACT, num_cells=(8,), action_spec=spec[key]), action_spec=spec)
        loss.make_value_estimator(gamma=0.99)
        return loss

    data = make_data().rename_key_("action", key)
    loss = build()
    # 'action' is in the spec, at bounds the modules were not built with: left to the first forward
    assert loss.min_action is None
    loss.set_keys(action=key)
    assert loss.min_action.tolist() == [-2.0] * N_ACT and loss.max_action.tolist() == [2.0] * N_ACT
    assert [k for k in loss.state_dict() if k.endswith("_action")] == ["min_action", "max_action"]
    assert torch.isfinite(loss(data)["loss_qvalue"])
    # its state_dict loads into a loss built as it was once set_keys names the key, and the error
    # before says so (PyTorch's alone named two unexpected keys)
    fresh = build()
    with pytest.raises(RuntimeError, match=r"min_action, max_action\) are in the state_dict, but this loss has not read them "
                       r"from its Composite action_spec at its action key 'action': call set_keys\(action=...\)"):
        fresh.load_state_dict(loss.state_dict())
    # strict=False ignores them, as PyTorch ignores unexpected keys (the hook refused that load too)
    assert fresh.load_state_dict(loss.state_dict(), strict=False).unexpected_keys == ["min_action", "max_action"]
    assert fresh.min_action is None
    fresh.set_keys(action=key)
    fresh.load_state_dict(loss.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(fresh.state_dict().values(), loss.state_dict().values()))
    loss.set_keys(action="action")  # back to the default key, whose bounds are not the modules'
    assert loss.min_action is None
    with pytest.raises(ValueError, match=r"BCQLoss has action bounds \(\[-1.0, -1.0\], \[1.0, 1.0\]\) but its BCQPerturbation "
                       r"was built with \(\[-2.0, -2.0\], \[2.0, 2.0\]\)"):
        loss(make_data())


def test_the_policys_keys_are_the_losss_as_they_are_now():
    loss = make_loss()
    policy = loss.make_policy()
    assert (policy.in_keys, policy.out_keys) == (["observation"], ["action"])
    loss.set_keys(observation="obs", action="act")  # built before, it reported the old keys
    assert (policy.in_keys, policy.out_keys) == (["obs"], ["act"])
