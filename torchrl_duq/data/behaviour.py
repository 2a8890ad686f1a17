"""Behaviour policies: SAC trained online and stopped at a "medium" level, as D4RL did.

D4RL's ``*-medium`` datasets were collected by a SAC policy stopped early, at
about a third of expert performance (its medium-v2 files score 44, 41, 62 and 80
on hopper, halfcheetah, walker2d and ant, which :data:`MEDIUM_BANDS` bracket). :func:`train_behaviour_policy` does the
same with TorchRL's :class:`~torchrl.objectives.SACLoss` on the Gymnasium v5
tasks: every ``eval_every`` steps it rolls the *stochastic* policy (the one a
dataset is sampled from) for ``eval_episodes`` episodes; when their mean D4RL
normalised score enters :data:`MEDIUM_BANDS`, ``confirm_episodes`` fresh episodes
must put the mean's ±2 standard errors inside the band too, and only then does
training stop (one lucky evaluation is not a medium policy). The actor is
then written to ``torchrl_duq/data/policies/<domain>-medium.pt`` with a JSON
record and the training log.

Training checkpoints (networks, optimisers, replay buffer, step counter and
RNG states) go to ``<run_dir>/<domain>-medium/checkpoint.pt`` after each evaluation that does
not end the run (an in-band one saves the policy instead); running
the same command again resumes from there (the episode in progress at the
checkpoint is restarted).
"""
from __future__ import annotations

import hashlib
import json
import logging
import random
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn

from torchrl_duq.envs import env_info, normalized_score

__all__ = [
    "MEDIUM_BANDS",
    "POLICY_DIR",
    "BehaviourConfig",
    "export_checkpoint_policy",
    "load_policy",
    "make_actor",
    "policy_path",
    "sha256_file",
    "train_behaviour_policy",
]

#: D4RL normalised-score band (lower, upper) that counts as "medium" per domain: each brackets
#: D4RL's own medium-v2 file's score (hopper 44, halfcheetah 41, walker2d 62, ant 80).
MEDIUM_BANDS: dict[str, tuple[float, float]] = {
    "hopper": (35.0, 55.0),
    "halfcheetah": (35.0, 45.0),
    "walker2d": (50.0, 70.0),
    "ant": (65.0, 90.0),
}

#: Where the committed behaviour policies live.
POLICY_DIR = Path(__file__).parent / "policies"


def policy_path(name: str, level: str = "medium") -> Path:
    """Path of the committed behaviour policy of a domain or dataset name.

    Examples:
        >>> policy_path("hopper-medium").name
        'hopper-medium.pt'
    """
    return POLICY_DIR / f"{env_info(name).name}-{level}.pt"


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def make_actor(obs_dim: int, action_dim: int, hidden: int = 256, depth: int = 2):
    """A tanh-Gaussian MLP actor in TorchRL's layout.

    The actor reads ``"observation"`` and writes ``"loc"``, ``"scale"`` and a
    sampled ``"action"`` in ``[-1, 1]`` (the action box of all four domains).

    Args:
        obs_dim (int): observation size.
        action_dim (int): action size.
        hidden (int, optional): width of the hidden layers. Default: ``256``.
        depth (int, optional): number of hidden layers. Default: ``2``.

    Examples:
        >>> actor = make_actor(11, 3)
        >>> td = actor(TensorDict(observation=torch.zeros(4, 11), batch_size=[4]))
        >>> td["action"].shape
        torch.Size([4, 3])
    """
    from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

    net = nn.Sequential(
        MLP(in_features=obs_dim, out_features=2 * action_dim, num_cells=[hidden] * depth, activation_class=nn.ReLU),
        NormalParamExtractor(),
    )
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=["action"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=True,
        default_interaction_type="random",
    )


def _make_qvalue(obs_dim: int, action_dim: int, hidden: int, depth: int):
    from torchrl.modules import MLP, ValueOperator

    net = MLP(in_features=obs_dim + action_dim, out_features=1, num_cells=[hidden] * depth, activation_class=nn.ReLU)
    return ValueOperator(net, in_keys=["observation", "action"])


def load_policy(path_or_name: str | Path):
    """Loads a behaviour policy saved by :func:`train_behaviour_policy`.

    Args:
        path_or_name (str or Path): a ``.pt`` file or a dataset name such as
            ``"hopper-medium"`` (resolved in :data:`POLICY_DIR`).

    Returns:
        ``(actor, meta)``: the actor from :func:`make_actor` in eval mode, and
        the dict saved beside its weights (domain, sizes).

    Examples:
        >>> actor, meta = load_policy("hopper-medium")  # doctest: +SKIP
    """
    path = Path(path_or_name)
    if not path.suffix == ".pt":
        path = policy_path(str(path_or_name))
    if not path.exists():
        # a policy file elsewhere than the committed ones is trained into its own folder
        flag = "" if path.parent == POLICY_DIR else f" --out-dir {shlex.quote(str(path.parent))}"
        try:
            name, named = env_info(path.stem).name + "-medium", ""
            if path.name != f"{name}.pt":  # (hopper.pt: the command writes hopper-medium.pt beside it)
                named = f" (it writes {path.with_name(name + '.pt')}, not {path.name}: pass that file)"
        except ValueError:  # a file name no domain is read from: train-policy names its files
            name, named = "DOMAIN", f" (it writes <out-dir>/<domain>-medium.pt; {path.name} names no domain)"
        raise FileNotFoundError(
            f"No behaviour policy at {path}. Train one with "
            f"`torchrl-duq dataset train-policy {name}{flag}`{named}."
        )
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        meta = blob["meta"]
        actor = make_actor(meta["obs_dim"], meta["action_dim"], meta["hidden"], meta["depth"])
        actor.load_state_dict(blob["state_dict"])
    except Exception as err:  # another file's pickle, a checkpoint, a damaged file
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise ValueError(
            f"{path} is not a behaviour policy as `torchrl-duq dataset train-policy` saves one "
            f"({type(err).__name__}: {first[:200]}); pass such a file, or a domain name (hopper) for its "
            "committed policy."
        ) from err
    actor.eval()
    return actor, meta


@dataclass
class BehaviourConfig:
    """Configuration of one behaviour-policy training run (SAC).

    Examples:
        >>> BehaviourConfig(env="walker2d").batch_size
        256
    """

    env: str = "hopper"  # domain or dataset name
    seed: int = 0  # seeds torch, numpy, python and the env
    max_steps: int = 1_000_000  # give up (without saving a policy) after this many env steps
    init_random_steps: int = 5_000  # uniform random actions before learning starts
    batch_size: int = 256  # SAC minibatch
    utd: int = 1  # gradient updates per env step
    lr: float = 3e-4  # Adam learning rate, actor, critics and alpha
    gamma: float = 0.99  # discount
    tau: float = 0.005  # target-network Polyak rate
    hidden: int = 256  # hidden width of actor and critics
    depth: int = 2  # hidden layers of actor and critics
    eval_every: int = 2_500  # env steps between evaluations (and checkpoints)
    eval_episodes: int = 10  # episodes per evaluation, stochastic policy as in D4RL
    # fresh episodes when an evaluation is in band; stop only if their mean +- 2 standard errors
    # lies inside the band (a 1M-transition dataset's mean must land in it, not one lucky evaluation)
    confirm_episodes: int = 100
    run_dir: str = "runs/behaviour"  # checkpoints and log go to <run_dir>/<domain>-medium/
    out_dir: str = field(default_factory=lambda: str(POLICY_DIR))  # where the final actor is written
    num_threads: int = 1  # torch intra-op threads; the machine is shared

    #: fields a resumed run may change (the budget, the confirmation rule, where files go)
    RESUMABLE = frozenset({"max_steps", "confirm_episodes", "eval_episodes", "run_dir", "out_dir", "num_threads"})

    @property
    def band(self) -> tuple[float, float]:
        return MEDIUM_BANDS[env_info(self.env).name]


def _evaluate(actor, env, episodes: int, seed: int) -> list[float]:
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    returns = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done, ret = False, 0.0
        while not done:
            with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # as the data sample it
                td = actor(TensorDict(observation=torch.as_tensor(obs, dtype=torch.float32)))
            obs, r, term, trunc, _ = env.step(td["action"].numpy())
            ret += float(r)
            done = term or trunc
        returns.append(ret)
    return returns


def _score_interval(name: str, returns: list[float]) -> tuple[float, float]:
    """Mean normalised score of ``returns`` and two standard errors of it."""
    r = np.asarray(returns, dtype=np.float64)
    mean = float(normalized_score(name, float(r.mean())))
    if len(r) < 2:
        return mean, 0.0
    two_se = 2.0 * r.std(ddof=1) / np.sqrt(len(r))
    return mean, float(normalized_score(name, float(r.mean() + two_se))) - mean


def _logger(path: Path) -> logging.Logger:
    log = logging.getLogger(f"torchrl_duq.behaviour.{path}")
    log.setLevel(logging.INFO)
    if not log.handlers:
        fmt = logging.Formatter("%(asctime)s %(message)s", "%Y-%m-%d %H:%M:%S")
        for h in (logging.FileHandler(path), logging.StreamHandler(sys.stdout)):
            h.setFormatter(fmt)
            log.addHandler(h)
    return log


def train_behaviour_policy(config: BehaviourConfig, command: str | None = None, *, overwrite: bool = False) -> Path | None:
    """Trains SAC online until the stochastic policy's score is confirmed inside the medium band.

    An in-band evaluation is confirmed over ``config.confirm_episodes`` fresh episodes whose
    mean score's ±2 standard errors must lie inside the band; otherwise training goes on.

    Args:
        config (BehaviourConfig): the run's configuration.
        command (str, optional): the command line, recorded in the policy's JSON.
        overwrite (bool, optional): replace a confirmed policy already in ``config.out_dir``
            (the committed one, by default): without it, such a policy is refused before
            anything trains, since a policy trained again on another CPU is another policy,
            and the datasets made from the file would change under the same name.

    Returns:
        the path of the saved actor, or ``None`` if ``max_steps`` ran out first.

    Examples:
        >>> path = train_behaviour_policy(BehaviourConfig(env="hopper"))  # doctest: +SKIP
        >>> load_policy(path)  # the medium-level actor  # doctest: +SKIP
    """
    import gymnasium as gym
    from torchrl.objectives import SACLoss, SoftUpdate

    info = env_info(config.env)
    name = f"{info.name}-medium"
    _refuse_confirmed(Path(config.out_dir) / f"{name}.json", overwrite, "training a new one would replace it")
    torch.set_num_threads(config.num_threads)
    run_dir = Path(config.run_dir) / name
    run_dir.mkdir(parents=True, exist_ok=True)
    log = _logger(run_dir / "train.log")
    ckpt_path = run_dir / "checkpoint.pt"
    lo, hi = config.band

    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    random.seed(config.seed)
    env = gym.make(info.gym_id, **info.gym_kwargs)
    eval_env = gym.make(info.gym_id, **info.gym_kwargs)
    env.action_space.seed(config.seed)

    actor = make_actor(info.obs_dim, info.action_dim, config.hidden, config.depth)
    qvalue = _make_qvalue(info.obs_dim, info.action_dim, config.hidden, config.depth)
    from torchrl.data import Bounded

    action_spec = Bounded(-1.0, 1.0, (info.action_dim,))
    loss = SACLoss(
        actor, qvalue, num_qvalue_nets=2, loss_function="l2", action_spec=action_spec
    )
    loss.make_value_estimator(gamma=config.gamma)
    updater = SoftUpdate(loss, tau=config.tau)
    opt_actor = torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=config.lr)
    opt_q = torch.optim.Adam(loss.qvalue_network_params.flatten_keys().values(), lr=config.lr)
    opt_alpha = torch.optim.Adam([loss.log_alpha], lr=config.lr)

    cap = config.max_steps
    buf = {
        "observation": torch.zeros(cap, info.obs_dim),
        "action": torch.zeros(cap, info.action_dim),
        "reward": torch.zeros(cap, 1),
        "terminated": torch.zeros(cap, 1, dtype=torch.bool),
        "next_observation": torch.zeros(cap, info.obs_dim),
    }
    step, evals, history = 0, 0, []
    if ckpt_path.exists():
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        saved = ck["config"]
        now = {**asdict(config), "env": info.name}  # "hopper" and "hopper-medium" are one run
        was = {**saved, "env": env_info(saved.get("env", info.name)).name}
        diff = {k: (was.get(k), v) for k, v in now.items() if k not in BehaviourConfig.RESUMABLE and was.get(k) != v}
        if diff:
            # the run would go on with the checkpoint's networks and data, and record these values
            raise ValueError(
                f"{ckpt_path} is a run with other settings ({', '.join(f'{k}: saved {a!r}, now {b!r}' for k, (a, b) in diff.items())}); "
                "resume it with its own settings, or start another run with --run-dir DIR."
            )
        if config.max_steps <= ck["step"]:
            raise ValueError(
                f"{ckpt_path} is already at step {ck['step']}; --max-steps {config.max_steps} leaves nothing to "
                "train: raise it to go on."
            )
        loss.load_state_dict(ck["loss"])
        opt_actor.load_state_dict(ck["opt_actor"])
        opt_q.load_state_dict(ck["opt_q"])
        opt_alpha.load_state_dict(ck["opt_alpha"])
        step, evals, history = ck["step"], ck["evals"], ck["history"]
        for k in buf:
            buf[k][:step] = ck["buffer"][k]
        torch.set_rng_state(ck["torch_rng"])
        np.random.set_state(ck["numpy_rng"])
        random.setstate(ck["python_rng"])
        log.info(f"resumed {name} from {ckpt_path} at step {step}")
    else:
        log.info(f"training {name}: {json.dumps(asdict(config))}")

    obs, _ = env.reset(seed=config.seed + step)
    ep_ret, t0, t_last, saved = 0.0, time.time(), time.time(), None
    while step < config.max_steps:
        if step < config.init_random_steps:
            action = env.action_space.sample()
        else:
            with torch.no_grad():
                action = actor(TensorDict(observation=torch.as_tensor(obs, dtype=torch.float32)))["action"].numpy()
        next_obs, r, term, trunc, _ = env.step(action)
        buf["observation"][step] = torch.as_tensor(obs)
        buf["action"][step] = torch.as_tensor(action)
        buf["reward"][step] = float(r)
        buf["terminated"][step] = bool(term)
        buf["next_observation"][step] = torch.as_tensor(next_obs)
        step += 1
        ep_ret += float(r)
        obs = next_obs
        if term or trunc:
            obs, _ = env.reset()
            ep_ret = 0.0

        if step >= config.init_random_steps:
            for _ in range(config.utd):
                idx = torch.randint(step, (config.batch_size,))
                batch = TensorDict(
                    {
                        "observation": buf["observation"][idx],
                        "action": buf["action"][idx],
                        "next": {
                            "observation": buf["next_observation"][idx],
                            "reward": buf["reward"][idx],
                            "terminated": buf["terminated"][idx],
                            "done": buf["terminated"][idx],
                        },
                    },
                    batch_size=[config.batch_size],
                )
                out = loss(batch)
                opt_q.zero_grad()
                opt_actor.zero_grad()
                opt_alpha.zero_grad()
                (out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]).backward()
                opt_q.step()
                opt_actor.step()
                opt_alpha.step()
                updater.step()

        if step % config.eval_every == 0:
            evals += 1
            returns = _evaluate(actor, eval_env, config.eval_episodes, seed=10_000 * evals)
            mean, sd = float(np.mean(returns)), float(np.std(returns))
            score = normalized_score(info.name, mean)
            fps = config.eval_every / (time.time() - t_last)
            t_last = time.time()
            history.append({"step": step, "return_mean": mean, "return_sd": sd, "score": score})
            log.info(
                f"step {step:>8d}  return {mean:8.1f} ± {sd:6.1f}  score {score:6.1f}  "
                f"band [{lo}, {hi}]  alpha {loss.log_alpha.exp().item():.3f}  {fps:.0f} steps/s"
            )
            in_band = lo <= score <= hi and step >= config.init_random_steps
            if in_band and config.confirm_episodes:
                # One lucky evaluation is not a medium policy: on fresh episodes (the selecting
                # evaluation would bias the mean upwards), the mean +- 2 standard errors must lie
                # inside the band, so that the dataset's mean lands in it too.
                returns = _evaluate(actor, eval_env, config.confirm_episodes, seed=10_000 * evals + 5_000)
                score, half = _score_interval(info.name, returns)
                in_band = lo <= score - half and score + half <= hi
                history[-1].update(confirm_score=score, confirm_2se=half, confirm_episodes=len(returns))
                log.info(
                    f"in band; confirmation over {len(returns)} fresh episodes: score {score:6.1f} ± {half:.1f} "
                    f"(2 SE) -> {'in band' if in_band else 'not inside the band yet, training on'}"
                )
            if in_band:
                saved = _save_policy(actor, config, info, name, step, returns, score, history, command, run_dir)
                log.info(f"score {score:.1f} in band: saved {saved}")
                break
            torch.save(
                {
                    "config": asdict(config),
                    "loss": loss.state_dict(),
                    "opt_actor": opt_actor.state_dict(),
                    "opt_q": opt_q.state_dict(),
                    "opt_alpha": opt_alpha.state_dict(),
                    "step": step,
                    "evals": evals,
                    "history": history,
                    "buffer": {k: v[:step].clone() for k, v in buf.items()},
                    "torch_rng": torch.get_rng_state(),
                    "numpy_rng": np.random.get_state(),
                    "python_rng": random.getstate(),
                },
                ckpt_path.with_suffix(".tmp"),
            )
            ckpt_path.with_suffix(".tmp").replace(ckpt_path)
    else:
        log.info(f"max_steps {config.max_steps} reached without entering the band")
    log.info(f"done in {time.time() - t0:.0f}s")
    if saved is not None:
        (Path(config.out_dir) / f"{name}.log").write_text((run_dir / "train.log").read_text())
    return saved


def export_checkpoint_policy(config: BehaviourConfig, command: str | None = None) -> Path:
    """Writes the actor of a run's latest checkpoint as a *provisional* policy.

    For a run still short of its band: the JSON says ``"provisional": true``
    and gives the checkpoint's last evaluation; the run keeps training, and
    replaces the file when it enters the band.
    """
    info = env_info(config.env)
    name = f"{info.name}-medium"
    ckpt_path = Path(config.run_dir) / name / "checkpoint.pt"
    if not ckpt_path.exists():
        flag = "" if config.run_dir == BehaviourConfig.run_dir else f" --run-dir {shlex.quote(str(config.run_dir))}"
        note = ""
        if Path(config.out_dir) != POLICY_DIR:  # (else it would export into the committed policies' folder)
            flag += f" --out-dir {shlex.quote(str(config.out_dir))}"
        elif _is_confirmed(POLICY_DIR / f"{name}.json"):  # which that command would refuse to replace
            flag += " --out-dir OUT_DIR"
            note = f" (a folder of your own: the committed {name} policy is confirmed, and is not replaced)"
        raise FileNotFoundError(
            f"No checkpoint at {ckpt_path}; start the run with `torchrl-duq dataset train-policy {name}{flag}`{note}."
        )
    ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    cfg = BehaviourConfig(**{**ck["config"], "out_dir": config.out_dir})
    _refuse_confirmed(Path(config.out_dir) / f"{name}.json", None,
                      f"exporting the checkpoint at step {ck['step']} would replace it with a provisional one")
    actor = make_actor(info.obs_dim, info.action_dim, cfg.hidden, cfg.depth)
    prefix = "actor_network_params."
    actor_state = {k[len(prefix):]: v for k, v in ck["loss"].items() if k.startswith(prefix)}
    actor.load_state_dict(actor_state)
    last = ck["history"][-1]
    path = _save_policy(actor, cfg, info, name, ck["step"], None, last["score"], ck["history"], command, None, last)
    return path


def _is_confirmed(record: Path) -> bool:
    # a confirmed policy's JSON record says provisional: false
    return record.exists() and not json.loads(record.read_text()).get("provisional", True)


def _refuse_confirmed(record: Path, overwrite: bool | None, what: str) -> None:
    # a confirmed policy is replaced only when asked to (overwrite None: it cannot be asked)
    if not overwrite and _is_confirmed(record):
        fix = "" if overwrite is None else ", or --overwrite (overwrite=True) to replace it"
        raise FileExistsError(f"{record} is a confirmed policy (provisional: false); {what}. Pass another --out-dir{fix}.")


def _save_policy(actor, config, info, name, step, returns, score, history, command, run_dir, last=None) -> Path:
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.pt"
    meta = {
        "env": info.name,
        "gym_id": info.gym_id,
        "gym_kwargs": info.gym_kwargs,
        "obs_dim": info.obs_dim,
        "action_dim": info.action_dim,
        "hidden": config.hidden,
        "depth": config.depth,
    }
    torch.save({"state_dict": actor.state_dict(), "meta": meta}, path)
    record = {
        **meta,
        "provisional": last is not None,
        "normalized_score": score,
        "return_mean": float(np.mean(returns)) if last is None else last["return_mean"],
        "return_sd": float(np.std(returns)) if last is None else last["return_sd"],
        "eval_episodes": config.eval_episodes if returns is None else len(returns),
        "eval_policy": "stochastic",
        "band": list(config.band),
        "env_steps": step,
        "seed": config.seed,
        "command": command,
        "config": asdict(config),
        "history": history,
        "sha256": sha256_file(path),
    }
    path.with_suffix(".json").write_text(json.dumps(record, indent=1) + "\n")
    return path
