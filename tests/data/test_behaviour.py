"""Behaviour-policy training: saving, the JSON record, resuming from a checkpoint."""
from __future__ import annotations

import json
import re

import pytest
import torch

from torchrl_duq.data import behaviour
from torchrl_duq.data.behaviour import (
    BehaviourConfig,
    export_checkpoint_policy,
    load_policy,
    sha256_file,
    train_behaviour_policy,
)


def _config(tmp_path, **kw):
    base = dict(
        env="hopper", max_steps=400, init_random_steps=200, eval_every=200, eval_episodes=1,
        confirm_episodes=1, hidden=16, batch_size=32, run_dir=str(tmp_path / "runs"), out_dir=str(tmp_path / "out"),
    )
    return BehaviourConfig(**{**base, **kw})


def test_a_confirmed_policy_is_not_retrained_over_unless_asked(tmp_path, monkeypatch):
    # the README's retraining command wrote over the committed policy, whose datasets then changed
    # under the same name (a policy trained on another CPU is another policy)
    monkeypatch.setitem(behaviour.MEDIUM_BANDS, "hopper", (-100.0, 100.0))
    out = tmp_path / "out"
    out.mkdir()
    record = out / "hopper-medium.json"
    record.write_text(json.dumps({"provisional": False, "normalized_score": 36.0}))
    with pytest.raises(FileExistsError, match=r"is a confirmed policy .*training a new one would replace it.*--out-dir, or --overwrite"):
        train_behaviour_policy(_config(tmp_path))
    assert not (tmp_path / "runs").exists() and json.loads(record.read_text())["normalized_score"] == 36.0
    path = train_behaviour_policy(_config(tmp_path), overwrite=True)
    assert path is not None and not json.loads(path.with_suffix(".json").read_text())["provisional"]


def test_stops_in_band_and_saves(tmp_path, monkeypatch):
    monkeypatch.setitem(behaviour.MEDIUM_BANDS, "hopper", (-100.0, 100.0))
    path = train_behaviour_policy(_config(tmp_path), command="test")
    assert path is not None and path.exists()
    record = json.loads(path.with_suffix(".json").read_text())
    assert record["sha256"] == sha256_file(path) and record["command"] == "test"
    assert record["eval_episodes"] == 1 and not record["provisional"]  # the confirmation's fresh episode
    assert -100 <= record["normalized_score"] <= 100
    assert path.with_suffix(".log").exists()
    actor, meta = load_policy(path)
    from tensordict import TensorDict

    out = actor(TensorDict(observation=torch.zeros(3, 11), batch_size=[3]))
    assert out["action"].shape == (3, 3) and out["action"].abs().max() <= 1
    # the loaded actor holds the saved weights (not a fresh network's), which the run trained
    saved = torch.load(path, weights_only=True)["state_dict"]
    assert set(actor.state_dict()) == set(saved)
    assert all(torch.equal(actor.state_dict()[k], v) for k, v in saved.items())
    fresh = behaviour.make_actor(meta["obs_dim"], meta["action_dim"], meta["hidden"], meta["depth"])
    assert not all(torch.equal(fresh.state_dict()[k], v) for k, v in saved.items())


def test_score_interval():
    from torchrl_duq.envs import ENVS

    low, high = ENVS["hopper"].random_score, ENVS["hopper"].expert_score
    returns = [low + (high - low) * f for f in (0.3, 0.5)]  # scores 30 and 50
    mean, half = behaviour._score_interval("hopper", returns)
    # SD (ddof=1) of the scores is 10 * sqrt(2); 2 SE = 2 * 10 * sqrt(2) / sqrt(2) = 20
    assert mean == pytest.approx(40.0) and half == pytest.approx(20.0)
    assert behaviour._score_interval("hopper", returns[:1]) == (pytest.approx(30.0), 0.0)


def test_a_confirmation_straddling_the_band_trains_on(tmp_path, monkeypatch):
    from torchrl_duq.envs import ENVS

    zero = ENVS["hopper"].random_score  # the return of normalised score 0
    monkeypatch.setitem(behaviour.MEDIUM_BANDS, "hopper", (-1.0, 1.0))
    confirmations = iter([[zero - 100, zero + 100, zero - 100, zero + 100], [zero] * 4])

    def fake_evaluate(actor, env, episodes, seed):
        return next(confirmations) if episodes == 4 else [zero]

    monkeypatch.setattr(behaviour, "_evaluate", fake_evaluate)
    path = train_behaviour_policy(_config(tmp_path, confirm_episodes=4))
    record = json.loads(path.with_suffix(".json").read_text())
    # In band at step 200, but the confirmation's 2 SE (2 * SD / sqrt(4) = SD = 115.47 in return,
    # 3.5 points) left the band (-1, 1): kept training.
    assert record["env_steps"] == 400 and record["eval_episodes"] == 4
    sd = (4 * 100**2 / 3) ** 0.5
    assert record["history"][0]["confirm_2se"] == pytest.approx(100 * sd / (ENVS["hopper"].expert_score - zero))
    log = (tmp_path / "runs" / "hopper-medium" / "train.log").read_text()
    assert "not inside the band yet, training on" in log and log.count("fresh episodes") == 2


def test_resume_and_export(tmp_path, monkeypatch):
    monkeypatch.setitem(behaviour.MEDIUM_BANDS, "hopper", (1e6, 1e6 + 1))  # unreachable
    assert train_behaviour_policy(_config(tmp_path)) is None
    ckpt = torch.load(tmp_path / "runs" / "hopper-medium" / "checkpoint.pt", weights_only=False)
    assert ckpt["step"] == 400
    assert train_behaviour_policy(_config(tmp_path, max_steps=600)) is None
    log = (tmp_path / "runs" / "hopper-medium" / "train.log").read_text()
    assert "resumed hopper-medium" in log and "at step 400" in log
    assert torch.load(tmp_path / "runs" / "hopper-medium" / "checkpoint.pt", weights_only=False)["step"] == 600
    path = export_checkpoint_policy(_config(tmp_path))
    assert json.loads(path.with_suffix(".json").read_text())["provisional"]
    # the exported actor is the checkpoint's, weight for weight
    actor, _ = load_policy(path)
    ckpt = torch.load(tmp_path / "runs" / "hopper-medium" / "checkpoint.pt", weights_only=False)
    prefix = "actor_network_params."
    trained = {k[len(prefix):]: v for k, v in ckpt["loss"].items() if k.startswith(prefix)}
    assert trained and set(actor.state_dict()) == set(trained)
    assert all(torch.equal(actor.state_dict()[k], v) for k, v in trained.items())


def test_missing_policy_and_checkpoint_messages_keep_the_folders_asked_for(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match=re.escape(
        f"Train one with `torchrl-duq dataset train-policy walker2d-medium --out-dir {tmp_path}`."
    )):
        load_policy(tmp_path / "walker2d-medium.pt")
    # a file of a domain's name that train-policy does not write (hopper.pt): the hint's command
    # makes hopper-medium.pt, and says so (the same path given again met the same error)
    for other in ("hopper.pt", "hopper-expert.pt"):
        with pytest.raises(FileNotFoundError, match=re.escape(
            f"Train one with `torchrl-duq dataset train-policy hopper-medium --out-dir {tmp_path}` (it writes "
            f"{tmp_path / 'hopper-medium.pt'}, not {other}: pass that file)."
        )):
            load_policy(tmp_path / other)
    with pytest.raises(FileNotFoundError, match=re.escape(
        f"start the run with `torchrl-duq dataset train-policy hopper-medium --run-dir {tmp_path / 'runs'} "
        f"--out-dir {tmp_path / 'out'}`."
    )):
        export_checkpoint_policy(_config(tmp_path))
    monkeypatch.chdir(tmp_path)  # (no runs/behaviour/ there)
    # the default folders: the committed policy is confirmed, so the run needs a folder of its own
    # (the hint had no flags, and that command is refused)
    with pytest.raises(FileNotFoundError, match=r"start the run with `torchrl-duq dataset train-policy hopper-medium "
                       r"--out-dir OUT_DIR` \(a folder of your own: the committed hopper-medium policy is confirmed"):
        export_checkpoint_policy(BehaviourConfig(env="hopper"))
    with pytest.raises(FileExistsError, match="is a confirmed policy"):  # what the old hint's command met
        behaviour._refuse_confirmed(behaviour.POLICY_DIR / "hopper-medium.json", False, "it would replace it")
    # a policy file of no domain's name, and a file that is no policy
    with pytest.raises(FileNotFoundError, match=r"train-policy DOMAIN --out-dir .*` \(it writes <out-dir>/<domain>-medium.pt; "
                       r"nonexist.pt names no domain\)"):
        load_policy(tmp_path / "nonexist.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    (tmp_path / "broken.pt").write_bytes(b"not a pickle")
    for bad, error in (("other.pt", "KeyError: 'meta'"), ("broken.pt", "")):
        with pytest.raises(ValueError, match=rf"{bad} is not a behaviour policy as `torchrl-duq dataset train-policy` saves "
                           rf"one \({error}.*pass such a file, or a domain name"):
            load_policy(tmp_path / bad)


def test_resume_refuses_other_settings_and_export_keeps_a_confirmed_policy(tmp_path, monkeypatch):
    monkeypatch.setitem(behaviour.MEDIUM_BANDS, "hopper", (1e6, 1e6 + 1))  # unreachable
    assert train_behaviour_policy(_config(tmp_path)) is None  # checkpoint at step 400
    # another seed resumed the checkpoint's networks and data, then recorded seed 1
    with pytest.raises(ValueError, match="a run with other settings \\(seed: saved 0, now 1\\).*--run-dir"):
        train_behaviour_policy(_config(tmp_path, seed=1, max_steps=600))
    with pytest.raises(ValueError, match="already at step 400; --max-steps 200 leaves nothing to train"):
        train_behaviour_policy(_config(tmp_path, max_steps=200))
    # the budget and the confirmation rule may change on resume, and the env's other name is the same run
    assert train_behaviour_policy(_config(tmp_path, env="hopper-medium", max_steps=600, confirm_episodes=2)) is None
    # a confirmed policy in out_dir is not replaced by the checkpoint's provisional one
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    (out / "hopper-medium.json").write_text(json.dumps({"provisional": False}))
    (out / "hopper-medium.pt").write_bytes(b"confirmed")
    with pytest.raises(FileExistsError, match="is a confirmed policy .*Pass another --out-dir"):
        export_checkpoint_policy(_config(tmp_path))
    assert (out / "hopper-medium.pt").read_bytes() == b"confirmed"


def test_export_refuses_overwrite_rather_than_ignore_it(tmp_path):
    from torchrl_duq.cli import main

    with pytest.raises(ValueError, match="--overwrite does not apply to --export-checkpoint"):
        main(["dataset", "train-policy", "hopper", "--export-checkpoint", "--overwrite",
              "--run-dir", str(tmp_path / "runs"), "--out-dir", str(tmp_path / "out")])
    assert list(tmp_path.iterdir()) == []
