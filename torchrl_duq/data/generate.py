"""Dataset generation: roll a behaviour policy out, the way D4RL made its ``*-medium`` data.

The committed policy's *stochastic* actions are sampled (D4RL's medium
datasets roll the stochastic SAC policy) in ``num_envs`` Gymnasium envs
stepped side by side, with one batched policy call per step. The data are
the first episodes, in the order they started, that hold the ``size``
transitions; the last of them is cut there and marked ``truncated`` (D4RL's
one-env rollouts cut only the file's last episode too, and leave its last row
unflagged). So a file holds one cut episode per rollout worker
(``dataset_info``'s ``episodes_cut_short``; generator version 2 cut one per
env, about 32 per 1M file). Time-limit ends are ``truncated``,
MDP terminations ``terminated``; the two are never merged (a fall on the
time limit's last step is both; D4RL's rule flags only the timeout).
"""
from __future__ import annotations

import json
import os
import platform
import shutil
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_duq.data.behaviour import MEDIUM_BANDS, load_policy, policy_path, sha256_file
from torchrl_duq.data.formats import (
    episodes_to_transitions,
    write_d4rl,
    write_minari,
)
from torchrl_duq._machine import cpu_model
from torchrl_duq.envs import env_info, normalized_score

__all__ = [
    "DATASETS_ENV_VAR",
    "dataset_paths",
    "default_root",
    "make_dataset",
    "rollout",
]

#: what made a dataset's rows, recorded in its metadata (files without it are version 1):
#: 2 fixed each rollout env's first episode, whose first state was stored as the second-to-last;
#: 3 keeps the first episodes in start order that hold the size, only the last one cut (2 cut
#: every env's last episode where its equal share of the steps ran out)
GENERATOR_VERSION = 3
#: Environment variable that overrides the default dataset root.
DATASETS_ENV_VAR = "TORCHRL_DUQ_DATASETS"
_LEVELS = ("medium",)


def default_root() -> Path:
    """``$TORCHRL_DUQ_DATASETS``, else ``~/.cache/torchrl_duq/datasets``.

    Examples:
        >>> expected = os.environ.get("TORCHRL_DUQ_DATASETS", str(Path.home() / ".cache" / "torchrl_duq" / "datasets"))
        >>> str(default_root()) == expected
        True
    """
    return Path(os.environ.get(DATASETS_ENV_VAR, Path.home() / ".cache" / "torchrl_duq" / "datasets"))


def _check_name(name: str) -> tuple[str, str]:
    parts = name.lower().split("-")
    if len(parts) != 2 or parts[1] not in _LEVELS:
        raise ValueError(
            f"Unknown dataset name {name!r}: expected '<domain>-<level>' with a domain in "
            f"['ant', 'halfcheetah', 'hopper', 'walker2d'] and a level in {list(_LEVELS)}, e.g. 'hopper-medium'."
        )
    return env_info(parts[0]).name, parts[1]


def dataset_paths(name: str, root: str | Path | None = None) -> dict[str, Path]:
    """Where :func:`make_dataset` writes a dataset.

    Returns:
        ``{"d4rl": <root>/<name>.hdf5, "minari": <root>/minari/<name>-v0}``;
        ``<root>/minari`` can serve as ``MINARI_DATASETS_PATH``.

    Examples:
        >>> sorted(p.name for p in dataset_paths("hopper-medium", root="/tmp/x").values())
        ['hopper-medium-v0', 'hopper-medium.hdf5']
    """
    domain, level = _check_name(name)
    root = Path(root) if root is not None else default_root()
    return {"d4rl": root / f"{domain}-{level}.hdf5", "minari": root / "minari" / f"{domain}-{level}-v0"}


def rollout(
    actor, env_name: str, *, size: int, seed: int = 0, num_envs: int = 16, worker: int = 0, progress: bool = True
) -> list[dict]:
    """Collects ``size`` transitions with a stochastic actor in ``num_envs`` envs.

    Args:
        actor: a TorchRL actor reading ``"observation"`` and writing ``"action"``.
        env_name (str): domain or dataset name.

    Keyword Args:
        size (int): total number of transitions.
        seed (int, optional): seeds torch (actions) and the envs' first resets
            (env ``i`` resets with ``10000 * seed + worker * num_envs + i``; later resets
            continue its RNG). Default: ``0``.
        num_envs (int, optional): envs stepped side by side. Default: ``16``.
        worker (int, optional): index of this rollout among parallel ones, so
            that each draws its own random numbers. Default: ``0``.
        progress (bool, optional): a tqdm bar. Default: ``True``.

    Returns:
        a list of episodes in Minari's layout (observations float64, ``T + 1`` of them) in
        the order they started, each with ``"complete"`` (``False`` for the last, unless the
        size budget ends where it ended), ``"seed"`` (its env's first reset seed, else
        ``None``) and ``"return"``.

    Examples:
        >>> from torchrl_duq.data import make_actor
        >>> episodes = rollout(make_actor(11, 3), "hopper", size=40, num_envs=2, progress=False)
        >>> sum(len(ep["actions"]) for ep in episodes), sorted(episodes[0])[:4]
        (40, ['actions', 'complete', 'observations', 'return'])
    """
    import gymnasium as gym
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from tqdm import tqdm

    info = env_info(env_name)
    # each worker's env seeds from the requested num_envs, so that two workers never share one
    # when a share smaller than num_envs runs fewer envs
    first_seed = seed * 10_000 + worker * num_envs
    num_envs = max(1, min(num_envs, size))
    envs = [gym.make(info.gym_id, **info.gym_kwargs) for _ in range(num_envs)]
    gen = torch.Generator().manual_seed(seed * 1_000 + worker)
    obs = np.stack([env.reset(seed=first_seed + i)[0] for i, env in enumerate(envs)])
    # Episodes in the order they started (envs in index order within a step): the data are the
    # first of them that hold `size` steps, the last one cut there, as D4RL's one-env rollouts
    # cut only their last. Whether an episode is kept depends on the ones before it, never on
    # its own length, so the complete episodes are not biased towards short ones (cutting every
    # env at an equal share left about one short episode per env, which IQL's return range counted).
    # obs rows are copied: they are overwritten at every step (views kept the second-to-last
    # state as each env's first reset state: generator version 1)
    started = [_new_episode(i, o.copy(), first_seed + i) for i, o in enumerate(obs)]
    running = list(range(num_envs))  # env i's episode: started[running[i]]; None: idle
    total = 0  # steps of all started episodes so far
    done_before, first_open = 0, 0  # steps of the complete episodes before started[first_open]
    torch_state, threads = torch.get_rng_state(), torch.get_num_threads()
    torch.manual_seed(int(torch.randint(2**31 - 1, (1,), generator=gen)))
    torch.set_num_threads(1)  # batches of a few rows: more threads only contend with the simulator
    try:
        desc = f"rollout {info.name}" + (f" [worker {worker}]" if worker else "")
        with tqdm(total=size, desc=desc, disable=not progress, mininterval=2, position=worker) as bar:
            while True:
                # enough once the complete episodes in start order, and the steps of the first
                # one still running, reach size: nothing after them can enter the data
                while first_open < len(started) and started[first_open]["done"] and done_before < size:
                    done_before += len(started[first_open]["act"])
                    first_open += 1
                if done_before >= size or (first_open < len(started)
                                           and done_before + len(started[first_open]["act"]) >= size):
                    break
                # an episode whose forerunners already hold size steps cannot enter the data: its
                # env idles (they only grow), rather than step on for nothing
                held, later = done_before, len(started)
                for index in range(first_open, len(started)):
                    if held >= size:
                        later = index
                        break
                    held += len(started[index]["act"])
                running = [None if q is not None and q >= later else q for q in running]
                active = [i for i in range(num_envs) if running[i] is not None]
                # sampled, as D4RL's rollouts sample theirs, whatever exploration type a caller set
                with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
                    batch = torch.as_tensor(obs[active], dtype=torch.float32)
                    actions = actor(TensorDict(observation=batch, batch_size=[len(active)]))["action"].numpy()
                for j, i in enumerate(active):
                    a = actions[j].astype(envs[i].action_space.dtype)
                    o, r, term, trunc, _ = envs[i].step(a)
                    ep = started[running[i]]
                    ep["act"].append(a)
                    ep["rew"].append(r)
                    ep["term"].append(term)
                    ep["trunc"].append(trunc)
                    ep["obs"].append(o)
                    total += 1
                    if term or trunc:
                        ep["done"] = True
                        running[i] = None
                        if total < size:  # the started episodes may still fall short of size
                            o, _ = envs[i].reset()
                            started.append(_new_episode(i, o, None))
                            running[i] = len(started) - 1
                    obs[i] = o
                bar.update(min(len(active), size - bar.n))
    finally:
        torch.set_rng_state(torch_state)
        torch.set_num_threads(threads)
        for env in envs:
            env.close()
    episodes, left = [], size
    for ep in started:
        if left == 0:
            break
        steps = min(len(ep["act"]), left)
        left -= steps
        complete = ep["done"] and steps == len(ep["act"])
        rew = np.asarray(ep["rew"][:steps], dtype=np.float64)
        truncations = np.asarray(ep["trunc"][:steps], dtype=bool)
        truncations[-1] |= not complete  # cut by the size budget: a truncation
        episodes.append(
            {
                "observations": np.stack(ep["obs"][: steps + 1]),
                "actions": np.stack(ep["act"][:steps]),
                "rewards": rew,
                "terminations": np.asarray(ep["term"][:steps], dtype=bool),
                "truncations": truncations,
                "seed": ep["seed"],
                "complete": complete,
                "return": float(rew.sum()),
            }
        )
    return episodes


def _new_episode(env: int, first_obs: np.ndarray, seed: int | None) -> dict:
    return {"env": env, "seed": seed, "obs": [first_obs], "act": [], "rew": [], "term": [], "trunc": [], "done": False}


def _rollout_worker(policy_file: str, name: str, size: int, seed: int, num_envs: int, worker: int, progress: bool):
    actor, _ = load_policy(policy_file)
    return rollout(actor, name, size=size, seed=seed, num_envs=num_envs, worker=worker, progress=progress)


def _is_domain(name: str) -> bool:
    # whether policy_path reads a domain from ``name`` (hopper, hopper-medium)
    try:
        env_info(name)
    except ValueError:
        return False
    return True


def make_dataset(
    name: str,
    *,
    size: int,
    seed: int = 0,
    root: str | Path | None = None,
    format: str = "both",
    overwrite: bool = False,
    num_envs: int = 16,
    workers: int = 1,
    policy: str | Path | None = None,
    progress: bool = True,
) -> Path:
    """Generates a dataset by rolling a committed behaviour policy out, and writes it.

    Args:
        name (str): ``"<domain>-medium"``, e.g. ``"hopper-medium"``.

    Keyword Args:
        size (int): number of transitions (D4RL's: ``1_000_000``).
        seed (int, optional): seeds actions and envs. Default: ``0``.
        root (str or Path, optional): dataset root. Default: :func:`default_root`.
        format (str, optional): ``"d4rl"`` (one HDF5 file), ``"minari"`` (a
            Minari dataset directory) or ``"both"``. Default: ``"both"``.
        overwrite (bool, optional): replace an existing dataset. Default: ``False``.
        num_envs (int, optional): envs stepped side by side (per worker). Default: ``16``.
        workers (int, optional): rollout processes, each making an equal share
            of ``size``; use up to the number of free cores. Default: ``1``.
        policy (str or Path, optional): a ``.pt`` policy file. Default: the
            committed ``torchrl_duq/data/policies/<name>.pt``.
        progress (bool, optional): a tqdm bar. Default: ``True``.

    Returns:
        the D4RL file's path (``format`` ``"d4rl"`` or ``"both"``), else the Minari directory.

    Examples:
        >>> import tempfile
        >>> path = make_dataset("hopper-medium", size=200, root=tempfile.mkdtemp(), num_envs=2,
        ...                     progress=False)  # doctest: +SKIP
    """
    import gymnasium as gym
    import mujoco

    domain, level = _check_name(name)
    name = f"{domain}-{level}"
    if format not in ("d4rl", "minari", "both"):
        raise ValueError(f"make_dataset: format must be 'd4rl', 'minari' or 'both', got {format!r}.")
    if size < 1:
        raise ValueError(f"make_dataset: size must be positive, got {size}.")
    paths = dataset_paths(name, root)
    targets = {k: p for k, p in paths.items() if format in (k, "both")}
    existing = [str(p) for p in targets.values() if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"Dataset {name!r} already exists at {existing}; pass overwrite=True (--overwrite) to replace it.")
    for target in targets.values():  # before the rollout (minutes at 1M), not when writing
        folder = next(p for p in target.parents if p.exists())
        if not folder.is_dir() or not os.access(folder, os.W_OK | os.X_OK):
            what = "a file, not a folder" if not folder.is_dir() else "a folder this process cannot write to"
            raise NotADirectoryError(
                f"make_dataset: {name} goes to {target}, but {folder} is {what}; give a dataset root "
                "folder (root=, --root) that can be made or written to."
            )
    policy_file = Path(policy) if policy is not None else policy_path(name)
    if policy_file.suffix != ".pt":  # a name, as load_policy takes it
        if policy_file.suffix or len(policy_file.parts) > 1 or (policy_file.exists() and not _is_domain(str(policy))):
            # (a name has none of them; a domain's name stays one beside a folder of that name here)
            raise ValueError(
                f"make_dataset: policy={str(policy)!r} is a path, and a policy file ends in .pt (one that "
                "`torchrl-duq dataset train-policy` saved); pass that file, or a domain name (hopper) for "
                "its committed policy."
            )
        policy_file = policy_path(str(policy))
    _, policy_meta = load_policy(policy_file)  # fail here, before any worker starts
    if policy_meta.get("env") not in (None, domain):
        raise ValueError(
            f"make_dataset({name!r}): the policy {policy_file} is a {policy_meta['env']} policy; pass one "
            f"of {domain} (--policy), or leave it out for the committed {policy_path(name).name}."
        )
    info = env_info(name)

    t0 = time.time()
    workers = max(1, min(workers, size))
    shares = [size // workers + (w < size % workers) for w in range(workers)]
    jobs = [(str(policy_file), name, share, seed, num_envs, w, progress) for w, share in enumerate(shares)]
    if workers == 1:
        episodes = _rollout_worker(*jobs[0])
    else:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            parts = pool.starmap(_rollout_worker, jobs)
            # let the workers exit on their own (the with block's exit terminates them, and a killed
            # worker leaves its semaphores to the resource tracker's "leaked semaphore" warning)
            pool.close()
            pool.join()
        episodes = [ep for part in parts for ep in part]
    elapsed = time.time() - t0
    returns = np.array([e["return"] for e in episodes if e["complete"]])
    judged = len(returns) > 0
    if not judged:  # too small to finish an episode: score the cut ones (but judge no band on them)
        returns = np.array([e["return"] for e in episodes])
    env = gym.make(info.gym_id, **info.gym_kwargs)
    score = float(normalized_score(domain, float(returns.mean())))
    band = MEDIUM_BANDS.get(domain) if level == "medium" else None
    # judged on complete episodes only; None when there is no band or no complete episode
    in_band = bool(band[0] <= score <= band[1]) if band is not None and judged else None
    policy_json = policy_file.with_suffix(".json")
    provisional = bool(json.loads(policy_json.read_text()).get("provisional")) if policy_json.exists() else None
    if in_band is False:
        warnings.warn(
            f"{name}: the dataset's normalised score {score:.1f} is outside the medium band "
            f"[{band[0]:g}, {band[1]:g}]{' (the policy is provisional)' if provisional else ''}; "
            "it is written, and its metadata says in_band: false.",
            stacklevel=2,
        )
    metadata = {
        "name": name,
        "env": domain,
        "gym_id": info.gym_id,
        "gym_kwargs": info.gym_kwargs,
        "gymnasium_version": gym.__version__,
        "mujoco_version": mujoco.__version__,
        "python": platform.python_version(),
        "torch_version": torch.__version__,
        "numpy_version": np.__version__,
        # the same code, policy and seed make other data on another CPU (see cpu_model)
        "cpu": cpu_model(),
        "policy_file": policy_file.name,
        "policy_sha256": sha256_file(policy_file),
        "policy_sampling": "stochastic",
        "seed": seed,
        "size": size,
        "num_envs": max(1, min(num_envs, shares[0])),  # (each worker's at most: the first share is the largest)
        "workers": workers,
        "generator_version": GENERATOR_VERSION,
        "episodes": len(episodes),
        "complete_episodes": int(sum(e["complete"] for e in episodes)),
        "terminated_episodes": int(sum(bool(e["terminations"][-1]) for e in episodes)),
        "return_mean": float(returns.mean()),
        "return_sd": float(returns.std()),
        "normalized_score": score,
        "normalized_score_sd": float(100.0 * returns.std() / (info.expert_score - info.random_score)),
        "band": list(band) if band is not None else None,
        "in_band": in_band,
        "policy_provisional": provisional,
        "ref_min_score": info.random_score,
        "ref_max_score": info.expert_score,
        "rollout_seconds": round(elapsed, 1),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    # The old dataset stays whole until the new one is on disk: the Minari folder is written beside
    # it and swapped in last, the D4RL file replaces its own atomically (write_d4rl), so a failed or
    # interrupted write leaves the old pair (a training run reading it keeps it), but for the two
    # renames' instant between the D4RL file's swap and the Minari folder's
    staging = None
    try:
        if "minari" in targets:
            targets["minari"].parent.mkdir(parents=True, exist_ok=True)
            staging = Path(tempfile.mkdtemp(prefix=f".{targets['minari'].name}.", dir=targets["minari"].parent))
            write_minari(
                staging / targets["minari"].name,
                episodes,
                dataset_id=targets["minari"].name,
                observation_space=env.observation_space,
                action_space=env.action_space,
                env_spec_json=env.spec.to_json(),
                metadata=metadata,
                author="torchrl_duq",
                algorithm_name="SAC (medium, stochastic rollouts)",
            )
        if "d4rl" in targets:
            write_d4rl(targets["d4rl"], episodes_to_transitions(episodes), metadata)
        if staging is not None:
            target = targets["minari"]
            if target.exists():
                target.rename(staging / "replaced")
            (staging / target.name).rename(target)
    finally:
        if staging is not None:
            if (staging / "replaced").exists() and not targets["minari"].exists():  # stopped between the renames
                (staging / "replaced").rename(targets["minari"])
            shutil.rmtree(staging, ignore_errors=True)
    return targets["d4rl"] if "d4rl" in targets else targets["minari"]
