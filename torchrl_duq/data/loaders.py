"""One loader for every offline source: our generated data, a D4RL HDF5 file, a local Minari dataset.

All roads lead to :func:`load_dataset`, which reads the file's arrays with
``h5py`` and returns a :class:`~torchrl.data.TensorDictReplayBuffer` in
TorchRL's offline layout, all floats float32. It does not go through
TorchRL 0.15's own dataset classes, for three reasons the tests pin down:

* ``MinariExperienceReplay(..., load_from_local_minari=True)`` fills a
  tensordict and then calls ``memmap_like`` on it, which allocates a *new,
  zero* memory map: every value it returns is 0.
* Minari files hold float64 observations and rewards (Gymnasium's dtype);
  TorchRL's losses expect float32.
* ``D4RLExperienceReplay`` zeroes ``("next", "observation")`` at every
  episode end (terminated or truncated) and drops the last transition when it
  rebuilds next states.
"""
from __future__ import annotations

import hashlib
import json
import os
import shlex
from pathlib import Path

from torchrl_duq.data.formats import (
    TRANSITION_KEYS,
    DatasetError,
    minari_data_file,
    read_d4rl,
    read_metadata,
    read_minari,
    transitions_to_tensordict,
    validate_transitions,
)
from torchrl_duq.data.generate import dataset_paths, default_root, make_dataset

__all__ = ["dataset_info", "load_dataset", "load_transitions", "recorded_env", "small_dataset"]


def _minari_roots(root) -> list[Path]:
    roots = [default_root() / "minari"] if root is None else [Path(root) / "minari", Path(root)]
    roots.append(Path(os.environ.get("MINARI_DATASETS_PATH", Path.home() / ".minari" / "datasets")))
    return roots


def _resolve(name_or_path: str | Path, root) -> tuple[str, Path]:
    """``("d4rl" | "minari", path)`` of a dataset name, file or Minari dataset."""
    path = Path(name_or_path).expanduser()
    if path.suffix in (".hdf5", ".h5"):
        if not path.exists():
            raise FileNotFoundError(f"No D4RL HDF5 file at {path}.")
        return "d4rl", path
    not_minari = None
    if path.is_dir():
        if minari_data_file(path).exists():
            return "minari", path
        not_minari = f"{path} is a directory but not a Minari dataset (no data/main_data.hdf5 in it)"
        _check_minari_format(path)
    name = str(name_or_path)
    try:
        paths, name_error = dataset_paths(name, root), None
    except ValueError as err:
        paths, name_error = None, err
    if paths is not None:
        if paths["d4rl"].exists():
            return "d4rl", paths["d4rl"]
        if minari_data_file(paths["minari"]).exists():
            return "minari", paths["minari"]
    for minari_root in _minari_roots(root):
        if minari_data_file(minari_root / name).exists():
            return "minari", minari_root / name
    for minari_root in _minari_roots(root):  # none in HDF5: one of that id in a format not read here?
        _check_minari_format(minari_root / name)
    if not_minari is not None:  # a folder named like the dataset, and no dataset of that name
        raise FileNotFoundError(f"{not_minari}, and no dataset of that name was found either.")
    if paths is None:
        raise ValueError(  # what the name lacks, then what else it is not
            f"{name_error} {name!r} is not an .hdf5 file or the id of a Minari dataset under "
            f"{[str(r) for r in _minari_roots(root)]} either."
        )
    # the fix makes it where it was looked for: under the root asked for, if one was
    flag, kwarg = ("", "") if root is None else (f" --root {shlex.quote(str(root))}", f", root={str(root)!r}")
    raise FileNotFoundError(
        f"Dataset {name!r} has not been made yet (looked for {paths['d4rl']} and {paths['minari']}). "
        f"Make it with `torchrl-duq dataset make {name}{flag}` or "
        f"torchrl_duq.data.make_dataset({name!r}, size=...{kwarg})."
    )


def _check_minari_format(folder: Path) -> None:
    fmt = _minari_format(folder)
    if fmt is not None and fmt != "hdf5":
        raise DatasetError(
            f"{folder} is a Minari dataset stored as {fmt!r}; torchrl_duq reads Minari's HDF5 format only. "
            "Make it with data_format='hdf5' (minari.DataCollector or minari.create_dataset_from_buffers), "
            "or write its transitions to a D4RL .hdf5 file (torchrl_duq.data.write_d4rl)."
        )


def _minari_format(folder: Path) -> str | None:
    # the data_format a Minari dataset's metadata names (Minari 0.5 writes "hdf5" or "arrow")
    meta = folder / "data" / "metadata.json"
    if not meta.exists():
        return None
    try:
        return json.loads(meta.read_text()).get("data_format", "hdf5")
    except (OSError, ValueError, AttributeError):
        return None


def _recorded_env(metadata: dict) -> str | None:
    """The environment a file's metadata names, if it names one."""
    if "env" in metadata:
        return metadata["env"]
    if (metadata.get("torchrl_duq") or {}).get("env") is not None:  # (a caller's metadata may lack it)
        return metadata["torchrl_duq"]["env"]
    if metadata.get("env_spec"):  # (a null one says nothing: the name may)
        try:
            spec = json.loads(metadata["env_spec"])
        except (TypeError, ValueError):  # not a JSON string: it says nothing either
            return None
        return spec.get("id") if isinstance(spec, dict) else None
    return None


def recorded_env(name_or_path: str | Path, *, root=None) -> str | None:
    """The domain a dataset's metadata records (``"hopper"``), read without its data; ``None``
    where it records none (D4RL's own files) or one that is not a known domain.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_duq.data import make_actor, rollout, write_d4rl
        >>> from torchrl_duq.data.formats import episodes_to_transitions
        >>> episodes = rollout(make_actor(17, 6), "walker2d", size=20, num_envs=2, progress=False)
        >>> transitions = episodes_to_transitions(episodes)
        >>> recorded_env(write_d4rl(Path(tempfile.mkdtemp()) / "data.hdf5", transitions, {"env": "Walker2d-v5"}))
        'walker2d'
    """
    from torchrl_duq.envs import env_info

    _, path = _resolve(name_or_path, root)
    recorded = _recorded_env(read_metadata(path))
    try:
        return env_info(recorded).name if recorded is not None else None
    except ValueError:
        return None


def _env_of(metadata: dict, name_or_path, env: str | None) -> str:
    if env is not None:
        return env
    recorded = _recorded_env(metadata)
    if recorded is not None:
        return recorded
    # D4RL's own files carry no metadata; their names do ("hopper_medium-v2.hdf5").
    return Path(str(name_or_path)).name


def _env_info_of(path: Path, metadata: dict, name_or_path, env: str | None):
    from torchrl_duq.envs import env_info

    try:
        info = env_info(_env_of(metadata, name_or_path, env))
    except ValueError as err:
        if env is not None:  # the domain given is the one not known, whatever the file says
            raise DatasetError(f"env={env!r} (--env on the command line) is no domain this project knows. {err}") from err
        raise DatasetError(f"Cannot tell the environment of {path}; pass env='hopper' (or another domain; "
                           f"--env on the command line). {err}") from err
    recorded = _recorded_env(metadata) if env is not None else None
    if recorded is not None:
        try:
            theirs = env_info(recorded).name
        except ValueError:  # a domain we do not know: the caller's env= is the one to go by
            theirs = info.name
        if theirs != info.name:
            # shapes cannot tell them apart (halfcheetah and walker2d: 17 states, 6 actions)
            raise DatasetError(
                f"{path} records its environment as {recorded!r}, but env={env!r} was given: a run would "
                f"evaluate in {info.name} and score against its reference returns. Leave env out (it names "
                "the domain of a file that records none), or load that environment's dataset."
            )
    return info


def _needs_time_limit(path: Path) -> bool:
    """A D4RL file with the other keys but no ``timeouts`` or no ``next_observations`` (v0, v1 files),
    which read_d4rl cuts at the time limit; anything else is read_d4rl's to name."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            optional = ("timeouts", "next_observations")
            return any(k not in f for k in optional) and all(k in f for k in TRANSITION_KEYS if k not in optional)
    except OSError:
        return False


def load_transitions(name_or_path: str | Path, *, root=None, env: str | None = None):
    """The flat arrays of a dataset, checked against its environment.

    Returns:
        ``(transitions, metadata, env_name)``; see :func:`~torchrl_duq.data.formats.read_d4rl`.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_duq.data import make_actor, rollout, write_d4rl
        >>> from torchrl_duq.data.formats import episodes_to_transitions
        >>> episodes = rollout(make_actor(11, 3), "hopper", size=40, num_envs=2, progress=False)
        >>> path = write_d4rl(Path(tempfile.mkdtemp()) / "tiny.hdf5", episodes_to_transitions(episodes))
        >>> arrays, metadata, env = load_transitions(path, env="hopper")
        >>> env, arrays["observations"].shape, len(arrays["rewards"])
        ('hopper', (40, 11), 40)
    """
    kind, path = _resolve(name_or_path, root)
    if kind == "d4rl":
        # a D4RL v0 file without timeouts (or next states) is cut at its environment's time limit
        steps = _env_info_of(path, {}, name_or_path, env).max_episode_steps if _needs_time_limit(path) else None
        transitions, metadata = read_d4rl(path, max_episode_steps=steps)
    else:
        transitions, metadata = read_minari(path)
    env_name = _env_info_of(path, metadata, name_or_path, env).name
    metadata = metadata.get("torchrl_duq", metadata)
    return validate_transitions(transitions, env_name, path), {**metadata, "path": str(path), "format": kind}, env_name


def load_dataset(
    name_or_path: str | Path,
    *,
    root: str | Path | None = None,
    batch_size: int = 256,
    device="cpu",
    env: str | None = None,
    sampler=None,
    transform=None,
    prefetch: int | None = None,
):
    """A TorchRL replay buffer holding a whole offline dataset.

    Args:
        name_or_path (str or Path): a dataset name (``"hopper-medium"``, made by
            :func:`~torchrl_duq.data.make_dataset` under ``root``), a D4RL-style
            ``.hdf5`` file (ours or D4RL's own), or a local Minari dataset:
            its directory, or its id under ``<root>/minari``,
            ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``.

    Keyword Args:
        root (str or Path, optional): dataset root. Default: ``$TORCHRL_DUQ_DATASETS``
            or ``~/.cache/torchrl_duq/datasets``.
        batch_size (int, optional): the buffer's sampling batch size. Default: ``256``.
        device (str or torch.device, optional): where the storage lives. Default: ``"cpu"``.
        env (str, optional): the domain, for files that do not say. Default: read from the file.
        sampler (Sampler, optional): Default: :class:`~torchrl.data.RandomSampler`.
        transform (Transform, optional): applied on sampling (e.g. the DUQ transform).
        prefetch (int, optional): batches prefetched in background threads.

    Returns:
        a :class:`~torchrl.data.TensorDictReplayBuffer` over a
        :class:`~torchrl.data.TensorStorage` of the whole dataset, with entries
        ``"observation"``, ``"action"``, ``"episode"``, root ``done/terminated/truncated``
        (all ``False``) and ``("next", ...)`` ``observation``, ``reward`` ``[N, 1]``,
        ``done``, ``terminated``, ``truncated``. Its ``metadata`` attribute is the
        dataset's metadata (path, format, env, and for our data the policy hash,
        seed and normalised score).

    Raises:
        ValueError: an unknown dataset name.
        FileNotFoundError: a known name whose data has not been made.
        DatasetError: a corrupt or truncated file, or arrays that do not match the environment.

    Examples:
        >>> import tempfile, numpy as np
        >>> from torchrl_duq.data.formats import write_d4rl
        >>> n = 5
        >>> states = np.random.randn(n + 1, 11)  # one episode of 5 steps
        >>> path = write_d4rl(tempfile.mkdtemp() + "/tiny.hdf5", dict(
        ...     observations=states[:-1], actions=np.zeros((n, 3)), rewards=np.ones(n),
        ...     terminals=np.eye(n, dtype=bool)[-1], timeouts=np.zeros(n, bool),
        ...     next_observations=states[1:]), {"env": "hopper"})
        >>> rb = load_dataset(path, batch_size=2)
        >>> len(rb), rb.sample()["next", "reward"].shape
        (5, torch.Size([2, 1]))
    """
    from torchrl.data import RandomSampler, TensorDictReplayBuffer, TensorStorage
    from torchrl.data.replay_buffers.writers import ImmutableDatasetWriter

    transitions, metadata, env_name = load_transitions(name_or_path, root=root, env=env)
    td = transitions_to_tensordict(transitions).to(device)
    rb = TensorDictReplayBuffer(
        storage=TensorStorage(td, device=device),
        sampler=sampler if sampler is not None else RandomSampler(),
        writer=ImmutableDatasetWriter(),
        batch_size=batch_size,
        transform=transform,
        prefetch=prefetch,
    )
    rb.metadata = {**metadata, "env": env_name}
    return rb


def small_dataset(
    name: str = "hopper-medium",
    size: int = 50_000,
    seed: int = 0,
    *,
    root: str | Path | None = None,
    batch_size: int = 256,
    num_envs: int = 16,
    policy: str | Path | None = None,
    progress: bool = True,
    **kwargs,
):
    """A small dataset made on the fly (cached on disk), for tests, tutorials and the demo.

    The first call rolls the committed behaviour policy out for ``size``
    steps (under a minute for 50k hopper steps) and writes a D4RL file under
    ``<root>/small/``, named by the arguments, the policy file's hash and the
    generator's version; a later call with the same arguments and policy loads
    that file.

    Args:
        name (str, optional): dataset name. Default: ``"hopper-medium"``.
        size (int, optional): transitions. Default: ``50_000``.
        seed (int, optional): rollout seed. Default: ``0``.

    Keyword Args:
        root (str or Path, optional): dataset root. Default: :func:`~torchrl_duq.data.generate.default_root`.
        batch_size (int, optional): the buffer's batch size. Default: ``256``.
        num_envs (int, optional): envs stepped side by side. Default: ``16``.
        policy (str or Path, optional): policy file. Default: the committed one.
        progress (bool, optional): a tqdm bar while generating. Default: ``True``.
        **kwargs: forwarded to :func:`load_dataset`.

    Examples:
        >>> rb = small_dataset("hopper-medium", size=500, progress=False)  # doctest: +SKIP
        >>> len(rb)  # doctest: +SKIP
        500
    """
    from torchrl_duq.data.behaviour import policy_path, sha256_file

    policy_file = Path(policy) if policy is not None else policy_path(name)
    if not policy_file.exists():
        raise FileNotFoundError(f"No behaviour policy at {policy_file}; small_dataset needs one to roll out.")
    from torchrl_duq.data import generate

    # the generator's version too: a file the older generator made is not what this code makes
    key = f"{name}|{size}|{seed}|{num_envs}|{sha256_file(policy_file)}|v{generate.GENERATOR_VERSION}"
    key = hashlib.sha256(key.encode()).hexdigest()[:12]
    small_root = (Path(root) if root is not None else default_root()) / "small" / f"{name}-{size}-seed{seed}-{key}"
    path = dataset_paths(name, small_root)["d4rl"]
    if not path.exists():
        make_dataset(
            name, size=size, seed=seed, root=small_root, format="d4rl", num_envs=num_envs,
            policy=policy_file, progress=progress,
        )
    return load_dataset(path, batch_size=batch_size, **kwargs)


def dataset_info(name_or_path: str | Path, *, root=None, env: str | None = None) -> dict:
    """Metadata and simple statistics of a dataset (what ``torchrl-duq dataset info`` prints).

    Returns:
        a dict: the file's metadata plus ``transitions``, ``episodes``,
        ``terminated``/``truncated`` counts, per-episode return statistics (``return_range``
        over all episodes, ``return_range_complete_episodes`` over those that terminated or
        reached the time limit; ``episodes_cut_short`` counts the others) and the share of
        transitions with a negative reward (``negative_reward_share``).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_duq.data import make_actor, rollout, write_d4rl
        >>> from torchrl_duq.data.formats import episodes_to_transitions
        >>> episodes = rollout(make_actor(11, 3), "hopper", size=40, num_envs=2, progress=False)
        >>> path = write_d4rl(Path(tempfile.mkdtemp()) / "tiny.hdf5", episodes_to_transitions(episodes))
        >>> info = dataset_info(path, env="hopper")
        >>> info["format"], info["transitions"], info["observation_dim"]
        ('d4rl', 40, 11)
    """
    import numpy as np

    from torchrl_duq.envs import env_info, normalized_score

    tr, metadata, env_name = load_transitions(name_or_path, root=root, env=env)
    # an episode whose every row was dropped (a one-step episode ending on a timeout in a file
    # without next_observations) leaves a gap in the ids: count the episodes that are there
    _, ep = np.unique(tr["episode"], return_inverse=True)
    returns = np.bincount(ep, weights=tr["rewards"].astype(np.float64))
    # cut short: neither terminated nor at the time limit (a rollout's last episode, cut where the
    # size ran out: one per worker, or one per env in generator v2's files): IQL's reward scale
    # counts them in its return range
    ended = np.bincount(ep, weights=tr["terminals"].astype(np.float64)) > 0
    # (next states rebuilt from the next row, as in D4RL's v0 files: an episode's last row goes)
    limit = env_info(env_name).max_episode_steps - ("next_states_rule" in metadata)
    complete = ended | (np.bincount(ep) >= limit)
    return {
        **metadata,
        "env": env_name,
        "transitions": int(len(ep)),
        "episodes": int(len(returns)),
        "terminated": int(tr["terminals"].sum()),
        "truncated": int(tr["timeouts"].sum()),
        "observation_dim": int(tr["observations"].shape[1]),
        "action_dim": int(tr["actions"].shape[1]),
        "file_return_mean_all_episodes": float(returns.mean()),
        "episodes_cut_short": int((~complete).sum()),
        "return_range": [float(returns.min()), float(returns.max())],
        "return_range_complete_episodes": [float(returns[complete].min()), float(returns[complete].max())]
        if complete.any() else None,
        # DUQ's weight below 1 shrinks a negative reward too: a rare region's penalty gets milder
        "negative_reward_share": float((tr["rewards"] < 0).mean()),
        "file_score_all_episodes": float(normalized_score(env_name, float(returns.mean()))),
    }
