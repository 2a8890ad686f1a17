"""Reading and writing the two offline formats TorchRL knows: D4RL HDF5 and Minari.

Both readers return the same flat *transitions* dict of NumPy arrays, in
D4RL's names (``observations``, ``actions``, ``rewards``, ``terminals``,
``timeouts``, ``next_observations``) plus ``episode`` (the episode index of
each step), so that one function (:func:`transitions_to_tensordict`) builds
TorchRL's layout from either.

* D4RL: one ``.hdf5`` file with the six keys above, one row per transition;
  ``terminals`` is the MDP's termination, ``timeouts`` a truncation (time
  limit, or the end of the data). Our files also carry their metadata as a
  JSON string in the root attribute ``"torchrl_duq"``; they hold none of
  D4RL's ``infos/*`` (action log-probabilities, ``qpos``/``qvel``) or
  ``metadata/*`` policy groups.
* Minari (>= 0.5): ``<datasets_root>/<dataset_id>/data/main_data.hdf5`` holding
  ``episode_{i}`` groups (``observations`` of length ``T + 1``, ``actions``,
  ``rewards``, ``terminations``, ``truncations``, and ``infos``, which our
  files leave empty where Minari's ``DataCollector`` stores each step's
  info) and ``data/metadata.json`` with the serialised spaces and the env spec.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

__all__ = [
    "DatasetError",
    "MINARI_VERSION",
    "TRANSITION_KEYS",
    "count_timeouts",
    "episodes_to_transitions",
    "minari_data_file",
    "read_d4rl",
    "read_metadata",
    "read_minari",
    "transitions_to_tensordict",
    "validate_transitions",
    "write_d4rl",
    "write_minari",
]

#: The Minari dataset version our Minari files declare.
MINARI_VERSION = "0.5.0"
#: D4RL's keys, as returned by the readers (``episode`` is added).
TRANSITION_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")


class DatasetError(ValueError):
    """Raised for a dataset that is missing, unreadable or does not match its environment.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> bad = Path(tempfile.mkdtemp()) / "broken.hdf5"
        >>> _ = bad.write_bytes(b"not an HDF5 file")
        >>> try:
        ...     read_d4rl(bad)
        ... except DatasetError as err:
        ...     print("not a readable HDF5 file" in str(err))
        True
    """

    CORRUPT = "{path} is not a readable HDF5 file ({err}); it may be truncated or corrupt. Delete it and make it again."
    MISSING_KEYS = (
        "{path} lacks the D4RL keys {missing}; found {found}. A D4RL file holds observations, actions, "
        "rewards, terminals and timeouts (next_observations optional); write one with write_d4rl."
    )
    SHAPE = (
        "{path}: {what} has shape {shape}, but {env} ({gym_id}) has {expected}. "
        "Is this the dataset of another environment?"
    )
    LENGTHS = "{path}: the D4RL arrays have different lengths {lengths}; each needs one row per transition."
    NEXT_SHAPE = (
        "{path}: next_observations has rows of shape {next_shape} and observations of shape {shape}; "
        "each next state is a state of the same environment, of the same shape."
    )
    FLAG_VALUES = (
        "{path}: {name} holds {value!r} at row {row} ({count} rows hold values other than 0 and 1); a flag is "
        "true or false, and as a bool this {value!r} would read as {as_bool}."
    )
    NO_TIMEOUTS = (
        "{path} has no 'timeouts' (D4RL's v0 files record none), so where an episode was cut by its "
        "time limit is not in the file. Pass max_episode_steps=1000 (the MuJoCo tasks' limit) to "
        "read_d4rl, or load it with load_dataset(..., env='hopper') (or the file's domain), which "
        "takes the limit from the environment."
    )


def episodes_to_transitions(episodes: list[dict]) -> dict[str, np.ndarray]:
    """Flattens per-episode arrays (Minari's layout) into D4RL-style transitions.

    Args:
        episodes (list of dict): each with ``observations`` ``[T + 1, obs]``,
            ``actions`` ``[T, act]``, ``rewards``, ``terminations`` and
            ``truncations`` ``[T]``.

    An episode whose last step has neither flag (Minari's ``create_dataset_from_buffers``
    stores such episodes; its ``DataCollector`` truncates them) ends there all the same: its
    last transition is a timeout, as Minari's collector marks it, so that each episode ends
    with a done.

    Examples:
        >>> ep = dict(observations=np.arange(4.0)[:, None], actions=np.zeros((3, 1)),
        ...           rewards=np.ones(3), terminations=np.array([0, 0, 1], bool),
        ...           truncations=np.zeros(3, bool))
        >>> tr = episodes_to_transitions([ep, ep])
        >>> tr["next_observations"][:3, 0], tr["episode"]
        (array([1., 2., 3.]), array([0, 0, 0, 1, 1, 1]))
    """
    cat = np.concatenate
    terminals = _check_flag_values("the episodes", cat([e["terminations"] for e in episodes]), "terminations", "")
    timeouts = _check_flag_values("the episodes", cat([e["truncations"] for e in episodes]), "truncations", "")
    last = np.cumsum([len(e["rewards"]) for e in episodes]) - 1
    timeouts[last[~terminals[last]]] = True
    return {
        "observations": cat([e["observations"][:-1] for e in episodes]),
        "actions": cat([e["actions"] for e in episodes]),
        "rewards": cat([e["rewards"] for e in episodes]),
        "terminals": terminals,
        "timeouts": timeouts,
        "next_observations": cat([e["observations"][1:] for e in episodes]),
        "episode": cat([np.full(len(e["rewards"]), i, dtype=np.int64) for i, e in enumerate(episodes)]),
    }


def _open(path: Path):
    import h5py

    try:
        return h5py.File(path, "r")
    except FileNotFoundError:
        raise
    except OSError as err:
        raise DatasetError(DatasetError.CORRUPT.format(path=path, err=err)) from err


def _read(path: Path, dset):
    try:
        return dset[()]
    except OSError as err:  # a file cut short opens, then fails on the missing chunks
        raise DatasetError(DatasetError.CORRUPT.format(path=path, err=err)) from err


def write_d4rl(path: str | Path, transitions: dict[str, np.ndarray], metadata: dict | None = None) -> Path:
    """Writes transitions to a D4RL-style HDF5 file (observations and rewards as float32, as D4RL's).

    The observations are written as given: an ant dataset made here holds Gymnasium's
    ``Ant-v5`` states, 27 values without the contact forces, where D4RL's ``ant-*-v2``
    files hold gym's ``Ant-v2`` 111 (the last 84 zero), so D4RL's own ``get_dataset``,
    which checks the shape against its env, refuses such a file; :func:`read_d4rl`
    reads both (it cuts D4RL's to 27).

    Args:
        path (str or Path): the ``.hdf5`` file; its parent is created.
        transitions (dict): the arrays of :data:`TRANSITION_KEYS` (``episode`` is optional).
        metadata (dict, optional): stored as JSON in the root attribute ``"torchrl_duq"``.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_duq.data import make_actor, rollout, write_d4rl
        >>> from torchrl_duq.data.formats import episodes_to_transitions
        >>> episodes = rollout(make_actor(11, 3), "hopper", size=40, num_envs=2, progress=False)
        >>> path = write_d4rl(Path(tempfile.mkdtemp()) / "tiny.hdf5", episodes_to_transitions(episodes))
        >>> arrays, metadata = read_d4rl(path)
        >>> arrays["observations"].shape, arrays["next_observations"].shape
        ((40, 11), (40, 11))
    """
    import h5py

    path = Path(path)
    # checked before anything is written: a file its reader would refuse never replaces a good one
    missing = [k for k in TRANSITION_KEYS if k not in transitions]
    if missing:
        raise DatasetError(f"write_d4rl({path}): the transitions lack {missing}; D4RL's keys are {list(TRANSITION_KEYS)}.")
    arrays = {k: np.asarray(transitions[k]) for k in (*TRANSITION_KEYS, "episode") if k in transitions}
    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise DatasetError(DatasetError.LENGTHS.format(path=path, lengths=lengths) + " Nothing was written.")
    if not lengths["observations"]:
        raise DatasetError(f"write_d4rl({path}): no transitions to write.")
    _check_next_shape(f"write_d4rl({path})", arrays, " Nothing was written.")
    for flag in ("terminals", "timeouts"):
        _check_flag_values(f"write_d4rl({path})", arrays[flag], flag, " Nothing was written.")
    _check_episode_column(
        f"write_d4rl({path})", arrays, "; transitions joined from several files each numbered from 0?",
        "Drop the column (the reader numbers episodes from the flags) or renumber it. Nothing was written.",
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")  # (x.hdf5 and x.h5 apart)
    try:
        with h5py.File(tmp, "w") as f:
            for key in TRANSITION_KEYS:
                value = arrays[key]
                if key in ("terminals", "timeouts"):
                    value = value.astype(bool)  # D4RL's flags are bool
                elif value.dtype.kind == "f":
                    value = value.astype(np.float32)
                f.create_dataset(key, data=value)
            if "episode" in arrays:
                f.create_dataset("episode", data=arrays["episode"])
            if metadata is not None:
                f.attrs["torchrl_duq"] = json.dumps(metadata)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(path)  # a crash mid-write never leaves a half file under the real name
    return path


def _episodes_of(ends: np.ndarray) -> np.ndarray:
    """Episode ids from 0 of rows whose episode ``ends`` (a terminal or timeout) mark: each row after an end starts the next."""
    return np.concatenate([[0], np.cumsum(ends[:-1])]).astype(np.int64)


def _check_episode_column(where: str | Path, arrays: dict[str, np.ndarray], cause: str, fix: str) -> None:
    """An ``episode`` column, which read_d4rl trusts over the flags, must number the flags' episodes:
    it steps by one right after each terminal or timeout row, and nowhere else."""
    if "episode" not in arrays:
        return
    episode = np.asarray(arrays["episode"]).reshape(-1)
    if len(episode) == 0:
        return
    ends = np.asarray(arrays["terminals"]).reshape(-1).astype(bool) | np.asarray(arrays["timeouts"]).reshape(-1).astype(bool)
    expected = episode[0] + _episodes_of(ends)
    if np.array_equal(episode, expected):
        return
    row = int(np.flatnonzero(episode != expected)[0])
    raise DatasetError(
        f"{where}: the 'episode' column does not number the episodes its terminals and timeouts delimit "
        f"(row {row}: {int(episode[row])}, where the flags give {int(expected[row])}{cause}). {fix}"
    )


def _check_next_shape(path: str | Path, arrays: dict[str, np.ndarray], then: str) -> None:
    # before anything reads the two as one layout (the chaining check subtracts them)
    if "next_observations" in arrays and arrays["next_observations"].shape[1:] != arrays["observations"].shape[1:]:
        raise DatasetError(DatasetError.NEXT_SHAPE.format(
            path=path, next_shape=arrays["next_observations"].shape[1:], shape=arrays["observations"].shape[1:]) + then)


#: the rule by which read_d4rl derives the next states of a file that has none (recorded in the
#: metadata of such files' data): 2, a terminal transition's next state is its own
NEXT_STATES_RULE = 2


def read_d4rl(path: str | Path, max_episode_steps: int | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """Reads a D4RL HDF5 file (ours, or one of D4RL's own ``*-v0/v2.hdf5``).

    Files without ``next_observations`` (D4RL's v0 files) get them from the
    next row within an episode; each episode's last transition, whose next
    state is unknown, is dropped, as D4RL's ``qlearning_dataset`` does, and the
    row before it, now the episode's last, is marked as a timeout (truncated),
    so that the episode still ends in the data. A terminal transition is kept
    with its own state as its next one: the file holds no state after it, and
    ``qlearning_dataset``'s next row is the next episode's first state, whose
    region DUQ (``weight_on="next"``) would weigh the termination by.
    Files with them (v2, ours) keep every row: a timeout's transition keeps its
    true next state and comes out truncated, not terminated (TorchRL's losses
    bootstrap through it), where ``qlearning_dataset`` drops it and d3rlpy
    therefore trains on a few hundred fewer transitions per million. A row whose
    next row does not start from its next state ends its episode even where no
    flag says so (D4RL's medium-replay files, D4RL issue #162): it comes out
    truncated, with a warning, as IQL's ``split_into_trajectories`` splits there.

    Files without ``timeouts`` (some of D4RL's v0 files) need ``max_episode_steps``:
    an episode that has not terminated is cut at its ``max_episode_steps``-th step,
    counted from each episode's first row (:func:`count_timeouts`). Given it, a file
    without ``next_observations`` whose timeouts miss some cuts (a run of rows longer
    than the limit: some v1 files record no timeouts) is cut there too, with a warning. D4RL's
    ``qlearning_dataset`` counts the episode after a termination from 1, so it cuts
    that episode one row early and joins its last row to the next episode's first
    state; we do not copy that. The rule is D4RL's, and only as good as the file's
    layout (halfcheetah-medium-v0's rows at multiples of 1000 do not look like
    initial states, D4RL issue #40).

    Args:
        path (str or Path): the ``.hdf5`` file.
        max_episode_steps (int, optional): the time limit, for a file without
            ``timeouts``, or without ``next_observations`` whose timeouts miss some.

    Returns:
        ``(transitions, metadata)``; ``metadata`` is the ``"torchrl_duq"``
        attribute of our files; for D4RL's own, ``{"d4rl_metadata": {...}}``, the
        scalar entries of their ``metadata`` group (``algorithm``, ``iteration``;
        the policy's weights are left out); else ``{}``; with ``next_states_rule``
        (:data:`NEXT_STATES_RULE`) where the next states were derived.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_duq.data import make_actor, rollout, write_d4rl
        >>> from torchrl_duq.data.formats import episodes_to_transitions
        >>> episodes = rollout(make_actor(11, 3), "hopper", size=40, num_envs=2, progress=False)
        >>> path = write_d4rl(Path(tempfile.mkdtemp()) / "tiny.hdf5", episodes_to_transitions(episodes))
        >>> arrays, _ = read_d4rl(path)
        >>> sorted(arrays)[:4]
        ['actions', 'episode', 'next_observations', 'observations']
    """
    path = Path(path)
    with _open(path) as f:
        optional = ["next_observations"] + (["timeouts"] if max_episode_steps is not None else [])
        missing = [k for k in TRANSITION_KEYS if k not in optional and k not in f]
        if missing:
            found = sorted(f.keys())
            if found and all(k.startswith("episode_") for k in found):
                raise DatasetError(
                    f"{path} is a Minari data file (episode_* groups), not a D4RL one: pass its dataset "
                    f"directory, {path.parent.parent} (the folder that holds data/main_data.hdf5)."
                )
            if missing == ["timeouts"]:
                raise DatasetError(DatasetError.NO_TIMEOUTS.format(path=path))
            raise DatasetError(DatasetError.MISSING_KEYS.format(path=path, missing=missing, found=found))
        out = {k: _read(path, f[k]) for k in TRANSITION_KEYS if k in f}
        if "episode" in f:
            out["episode"] = _read(path, f["episode"])
        metadata = _d4rl_metadata(f)
    lengths = {k: len(v) for k, v in out.items()}
    if len(set(lengths.values())) != 1:
        raise DatasetError(DatasetError.LENGTHS.format(path=path, lengths=lengths)
                           + " Was the file cut while it was written? Make it again.")
    if not lengths["observations"]:
        raise DatasetError(f"{path} holds no transitions (its arrays are empty): make it again.")
    _check_next_shape(path, out, "")
    for flag in ("terminals", "timeouts"):
        if flag in out:
            out[flag] = _check_flag_values(path, _flat_flags(out[flag], flag, path), flag, f" Repair the file's {flag}.")
    if "timeouts" not in out:
        out["timeouts"] = count_timeouts(out["terminals"], max_episode_steps)
    # trusted, the column would join rows across an episode end (and, without next_observations,
    # take the next episode's first state for a timeout's next state)
    _check_episode_column(
        path, out, "", "It would join rows across an episode end: write the file again without the column (the "
        "reader then numbers episodes from the flags; write_d4rl refuses such a column) or renumber it.",
    )
    if "next_observations" not in out and max_episode_steps is not None:
        # timeouts recorded, but not every one (some of D4RL's v1 files record none, D4RL issue
        # #86): a run longer than the time limit holds several episodes, and the next row of its
        # cut step is the next episode's first state, not that step's next state
        missed = count_timeouts(out["terminals"] | out["timeouts"], max_episode_steps)
        if missed.any():
            import warnings

            warnings.warn(
                f"{path}: {int(missed.sum())} runs of rows reach the time limit of {max_episode_steps} steps "
                "without a terminal or timeout, so the file's timeouts miss some episodes' ends: they are cut "
                "at the limit, as a file without timeouts is.",
                RuntimeWarning,
                stacklevel=2,
            )
            out["timeouts"] = out["timeouts"] | missed
    if "episode" not in out and "next_observations" in out and len(out["observations"]) > 1:
        # an episode end no flag marks: the next row does not start from this row's next state
        # (D4RL's medium-replay files flag a timeout where 1000 steps were sampled, not where an
        # episode hit the limit, D4RL issue #162). It ends its episode there, truncated, as IQL's
        # split_into_trajectories splits it; else two episodes would be numbered as one
        unmarked = _unchained_rows(out["observations"], out["next_observations"]) & ~(out["terminals"] | out["timeouts"])
        if unmarked.any():
            import warnings

            n, rows = int(unmarked.sum()), len(unmarked)
            if n > _MAX_UNCHAINED_SHARE * rows:  # not episode ends: next states that do not chain at all
                warnings.warn(
                    f"{path}: the next row does not start from the next state in {n} of {rows} rows that no "
                    "terminal or timeout marks: the file's next_observations do not chain with its observations, "
                    "so its episodes are taken from the flags alone.",
                    RuntimeWarning,
                    stacklevel=2,
                )
            else:
                warnings.warn(
                    f"{path}: {n} rows end an episode that no terminal or timeout marks (the next row does not "
                    "start from their next state): each ends its episode there, marked truncated.",
                    RuntimeWarning,
                    stacklevel=2,
                )
                out["timeouts"] = out["timeouts"] | unmarked
    if "episode" not in out:
        ends = out["terminals"] | out["timeouts"]
        out["episode"] = _episodes_of(ends)
    if "next_observations" not in out:
        same_episode = np.append(out["episode"][1:] == out["episode"][:-1], False)
        nxt = np.append(out["observations"][1:], out["observations"][-1:], axis=0)
        # a terminal's next state is not in the file (the next row is the next episode's first
        # state): it takes its own state, the nearest known one. No loss bootstraps from it, but
        # DUQ weighs the transition by it (weight_on="next"), and a reset state would weigh a
        # fall as the densest region
        ends = out["terminals"] & ~same_episode
        nxt[ends] = out["observations"][ends]
        # which rule made the next states (2: a terminal's is its own state; the rule before
        # 2026-12-21 took the next row), so that a run resumed on the same file sees they changed
        metadata = {**metadata, "next_states_rule": NEXT_STATES_RULE}
        keep = same_episode | out["terminals"]
        out["next_observations"] = nxt
        out = {k: v[keep] for k, v in out.items()}
        # the kept rows that now end their episode (the dropped row was its last) are cut there
        ends_here = np.append(out["episode"][1:] != out["episode"][:-1], True)
        out["timeouts"] = out["timeouts"] | (ends_here & ~out["terminals"])
        if not len(out["observations"]):
            raise DatasetError(
                f"{path} has no next_observations, and each of its rows is the last of an episode that did not "
                "terminate (cut by a timeout or by the file's end), whose next state is not in the file (D4RL's "
                "qlearning_dataset drops those rows too): no transition is left to load."
            )
    return out, metadata


def _d4rl_metadata(f) -> dict:
    # an open D4RL file's metadata: our "torchrl_duq" attribute, or D4RL's own metadata group
    metadata = json.loads(f.attrs["torchrl_duq"]) if "torchrl_duq" in f.attrs else {}
    if not metadata and "metadata" in f and hasattr(f["metadata"], "visititems"):
        metadata = {"d4rl_metadata": _scalar_entries(f["metadata"])}
    return metadata


def read_metadata(path: str | Path) -> dict:
    """The metadata of a D4RL file or a Minari dataset folder, as :func:`read_d4rl` and
    :func:`read_minari` return it, without reading the data (the records of a file's name
    and environment, before a run is set up on it).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_duq.data import make_actor, rollout, write_d4rl
        >>> episodes = rollout(make_actor(11, 3), "hopper", size=20, num_envs=2, progress=False)
        >>> path = write_d4rl(Path(tempfile.mkdtemp()) / "tiny.hdf5", episodes_to_transitions(episodes), {"env": "hopper"})
        >>> read_metadata(path)
        {'env': 'hopper'}
    """
    path = Path(path)
    if path.is_dir():
        h5_path = minari_data_file(path)
        meta_path = h5_path.parent / "metadata.json"
        if meta_path.exists():
            return json.loads(meta_path.read_text())
        if not h5_path.exists():
            raise FileNotFoundError(f"No Minari data at {h5_path} (expected <dataset_dir>/data/main_data.hdf5).")
        with _open(h5_path) as f:
            return _minari_attrs(f)
    with _open(path) as f:
        return _d4rl_metadata(f)


def _minari_attrs(f) -> dict:
    # Minari 0.4 kept the metadata as the data file's root attributes
    return {k: _attr_value(v) for k, v in f.attrs.items()}


def _scalar_entries(group) -> dict:
    """``{path: value}`` of the scalar datasets under an HDF5 group (bytes as text)."""
    out = {}

    def visit(name, node):
        if getattr(node, "shape", None) == ():
            value = node[()]
            value = value.decode() if isinstance(value, bytes) else value.item() if hasattr(value, "item") else value
            out[name] = value

    group.visititems(visit)
    return out


#: above this share of unflagged rows whose next row does not chain, the next states are taken not to
#: chain at all rather than to mark episode ends (medium-replay files: about 0.5%; episodes of under
#: two steps on average are no dataset's)
_MAX_UNCHAINED_SHARE = 0.5


def _unchained_rows(obs: np.ndarray, nxt: np.ndarray, chunk: int = 1 << 16) -> np.ndarray:
    """Rows whose next row does not start from their next state (``[N]``; the last row: ``False``).

    Compared in float32, to a tolerance (files that store the two in other precisions round them
    apart); a NaN is no break, as in IQL's ``split_into_trajectories``. In chunks: an ant file's
    differences would be gigabytes at once.
    """
    out = np.zeros(len(obs), bool)
    for start in range(0, len(obs) - 1, chunk):
        stop = min(start + chunk, len(obs) - 1)
        a = nxt[start:stop].astype(np.float32).reshape(stop - start, -1)
        b = obs[start + 1 : stop + 1].astype(np.float32).reshape(stop - start, -1)
        with np.errstate(invalid="ignore"):
            out[start:stop] = (np.abs(a - b) > 1e-6 + 1e-5 * np.abs(b)).any(1)
    return out


def _flat_flags(values: np.ndarray, name: str, path: Path) -> np.ndarray:
    # one flag per row: [N], or a [N, 1] column (as rewards may be)
    if values.ndim == 2 and values.shape[1] == 1:
        return values[:, 0]
    if values.ndim != 1:
        raise DatasetError(
            f"{path}: {name} has shape {tuple(values.shape)}; D4RL stores one flag per transition, "
            f"[N] (or [N, 1]). Repair the file's {name}."
        )
    return values


def _check_flag_values(where: str | Path, values: np.ndarray, name: str, then: str) -> np.ndarray:
    # flags stored as numbers (some D4RL files keep float32 terminals) must be 0 or 1: bool() reads
    # a NaN or a 0.5 as true, an end of episode the data never had
    if values.dtype != bool:
        bad = np.flatnonzero(~np.isin(values, (0, 1)))
        if len(bad):
            value = values.reshape(-1)[bad[0]].item()
            raise DatasetError(DatasetError.FLAG_VALUES.format(
                path=where, name=name, value=value, row=int(bad[0]), count=len(bad), as_bool=bool(value)) + then)
    return values.astype(bool)


def count_timeouts(terminals: np.ndarray, max_episode_steps: int) -> np.ndarray:
    """The time-limit cuts of a file that records none (D4RL's v0 files).

    An episode starts after each terminal step (and at the first row); one that does
    not terminate is cut at its ``max_episode_steps``-th step, and the next starts at
    the row after, so a run of rows without a terminal is cut every
    ``max_episode_steps`` rows. A terminal step is never also a timeout.

    Args:
        terminals (np.ndarray): the file's ``terminals``, one flag per row.
        max_episode_steps (int): the environment's time limit (1000 for the MuJoCo tasks).

    Returns:
        A bool array, ``True`` on each episode's cut step.

    Examples:
        >>> # rows 0-2 hit the limit of 3; rows 3-4 terminate; rows 5-7 hit it again
        >>> count_timeouts(np.array([0, 0, 0, 0, 1, 0, 0, 0], bool), 3).astype(int).tolist()
        [0, 0, 1, 0, 0, 0, 0, 1]
    """
    if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, (int, np.integer)) or max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be a positive int, such as 1000; got {max_episode_steps!r}.")
    terminals = np.asarray(terminals, dtype=bool).reshape(-1)
    rows = np.arange(len(terminals))
    # the first row of each row's terminal-delimited run: one after the last terminal before it
    last_terminal = np.maximum.accumulate(np.where(terminals, rows, -1))
    start = np.concatenate([[0], last_terminal[:-1] + 1]) if len(rows) else rows
    return ((rows - start + 1) % max_episode_steps == 0) & ~terminals


def minari_data_file(dataset_dir: str | Path) -> Path:
    """``<dataset_dir>/data/main_data.hdf5``."""
    return Path(dataset_dir) / "data" / "main_data.hdf5"


def _box_json(low, high, dtype: str) -> str:
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    return json.dumps({"type": "Box", "dtype": dtype, "shape": list(low.shape), "low": low.tolist(), "high": high.tolist()})


def write_minari(
    dataset_dir: str | Path,
    episodes: list[dict],
    *,
    dataset_id: str,
    observation_space,
    action_space,
    env_spec_json: str | None = None,
    metadata: dict | None = None,
    author: str | list[str] | None = None,
    algorithm_name: str | None = None,
) -> Path:
    """Writes episodes in Minari's HDF5 layout, readable by ``minari.load_dataset``
    and by :class:`~torchrl.data.datasets.MinariExperienceReplay` with
    ``load_from_local_minari=True`` when ``dataset_dir`` is
    ``$MINARI_DATASETS_PATH/<dataset_id>``.

    Args:
        dataset_dir (str or Path): ``<datasets_root>/<dataset_id>``.
        episodes (list of dict): see :func:`episodes_to_transitions`; observations
            keep their dtype (Gymnasium's MuJoCo envs give float64).

    Keyword Args:
        dataset_id (str): the Minari id, e.g. ``"hopper-medium-v0"``.
        observation_space, action_space (gymnasium.spaces.Box): the env's spaces.
        env_spec_json (str, optional): ``env.spec.to_json()``, for ``recover_environment``.
        metadata (dict, optional): our metadata, stored under ``"torchrl_duq"``.
        author (str or list of str, optional), algorithm_name (str, optional): Minari's
            fields of the same names; left out when not given.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import gymnasium as gym
        >>> from torchrl_duq.data import make_actor, rollout
        >>> episodes = rollout(make_actor(11, 3), "hopper", size=40, num_envs=2, progress=False)
        >>> env = gym.make("Hopper-v5")
        >>> folder = write_minari(Path(tempfile.mkdtemp()) / "hopper-tiny-v0", episodes,
        ...     dataset_id="hopper-tiny-v0", observation_space=env.observation_space,
        ...     action_space=env.action_space)
        >>> arrays, metadata = read_minari(folder)
        >>> arrays["observations"].shape, metadata["dataset_id"]
        ((40, 11), 'hopper-tiny-v0')
    """
    import h5py

    data_dir = Path(dataset_dir) / "data"
    # Minari finds a dataset by its id's path under its root and parses "(namespace/)name-vN" from
    # it with its DATASET_ID_RE (letters, digits, "_" and "-"; an id without a version breaks
    # MinariDataset.spec, which TorchRL's reader calls)
    versioned = r"(?:[-_\w][-_\w/]*[-_\w]/)?[-_\w]+-v\d+"
    parts = dataset_id.split("/")
    folder = Path(dataset_dir).parts[-len(parts):]
    if re.fullmatch(versioned, dataset_id) is None or tuple(parts) != tuple(folder):
        where = dataset_id if re.fullmatch(versioned, dataset_id) else "NAME-v0"
        raise DatasetError(
            f"write_minari({dataset_dir}): dataset_id={dataset_id!r} must be Minari's "
            f"'(NAMESPACE/)NAME-vN' (letters, digits, '_' and '-', e.g. 'hopper-medium-v0' or "
            f"'mujoco/hopper/medium-v0') and name the folders it is written to: write it to "
            f"<root>/{where}, as minari.load_dataset and TorchRL look for it there. Nothing was written."
        )
    for i, ep in enumerate(episodes):  # before anything is written
        _check_episode(ep, f"write_minari({dataset_dir}): episode {i}", " Nothing was written.")
    if not episodes:
        raise DatasetError(f"write_minari({dataset_dir}): no episodes to write.")
    data_dir.mkdir(parents=True, exist_ok=True)
    h5_path = data_dir / "main_data.hdf5"
    tmp = h5_path.with_suffix(".tmp")
    try:
        with h5py.File(tmp, "w", track_order=True) as f:
            for i, ep in enumerate(episodes):
                g = f.create_group(f"episode_{i}")
                g.attrs["id"] = i
                g.attrs["total_steps"] = len(ep["rewards"])
                if ep.get("seed") is not None:
                    g.attrs["seed"] = ep["seed"]
                g.create_dataset("observations", data=ep["observations"])
                g.create_dataset("actions", data=ep["actions"])
                g.create_dataset("rewards", data=ep["rewards"])
                g.create_dataset("terminations", data=np.asarray(ep["terminations"], dtype=bool))
                g.create_dataset("truncations", data=np.asarray(ep["truncations"], dtype=bool))
                g.create_group("infos")
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    meta = {
        "dataset_id": dataset_id,
        "total_episodes": len(episodes),
        "total_steps": int(sum(len(e["rewards"]) for e in episodes)),
        "data_format": "hdf5",
        "observation_space": _box_json(
            observation_space.low, observation_space.high, str(observation_space.dtype)
        ),
        "action_space": _box_json(action_space.low, action_space.high, str(action_space.dtype)),
        "minari_version": MINARI_VERSION,
        "dataset_size": round(tmp.stat().st_size / 1e6, 1),
    }
    if author is not None:
        meta["author"] = [author] if isinstance(author, str) else list(author)
    if algorithm_name is not None:
        meta["algorithm_name"] = algorithm_name
    if env_spec_json is not None:
        meta["env_spec"] = env_spec_json
    if metadata is not None:
        meta["torchrl_duq"] = metadata
        for key in ("ref_min_score", "ref_max_score"):
            if key in metadata:
                meta[key] = metadata[key]
    # both files are complete on disk before either replaces an older dataset's, so an
    # interrupted write leaves the old pair or (between two renames) the new data file
    meta_path = data_dir / "metadata.json"
    meta_tmp = meta_path.with_suffix(".tmp")
    try:
        meta_tmp.write_text(json.dumps(meta))
    except BaseException:
        tmp.unlink(missing_ok=True)
        meta_tmp.unlink(missing_ok=True)
        raise
    tmp.replace(h5_path)
    meta_tmp.replace(meta_path)
    return Path(dataset_dir)


def read_minari(dataset_dir: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """Reads a local Minari dataset directory (the one holding ``data/``).

    Returns:
        ``(transitions, metadata)``: see :func:`episodes_to_transitions`;
        ``metadata`` is ``data/metadata.json`` (Minari 0.5 on), or the data file's root
        attributes where there is none (Minari 0.4's layout).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import gymnasium as gym
        >>> from torchrl_duq.data import make_actor, rollout
        >>> episodes = rollout(make_actor(11, 3), "hopper", size=40, num_envs=2, progress=False)
        >>> env = gym.make("Hopper-v5")
        >>> folder = write_minari(Path(tempfile.mkdtemp()) / "hopper-tiny-v0", episodes,
        ...     dataset_id="hopper-tiny-v0", observation_space=env.observation_space,
        ...     action_space=env.action_space)
        >>> arrays, metadata = read_minari(folder)
        >>> arrays["observations"].shape, metadata["dataset_id"]
        ((40, 11), 'hopper-tiny-v0')
    """
    h5_path = minari_data_file(dataset_dir)
    if not h5_path.exists():
        raise FileNotFoundError(f"No Minari data at {h5_path} (expected <dataset_dir>/data/main_data.hdf5).")
    meta_path = h5_path.parent / "metadata.json"
    metadata = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    with _open(h5_path) as f:
        if not meta_path.exists():
            metadata = _minari_attrs(f)
        names = list(f.keys())
        if names and set(TRANSITION_KEYS[:5]) <= set(names):
            raise DatasetError(
                f"{h5_path} is a D4RL file (observations, actions, ... at its root), not a Minari one: "
                "read it with read_d4rl, or pass the file itself to load_dataset."
            )
        other = [k for k in names if not re.fullmatch(r"episode_\d+", k)]
        if other:
            raise DatasetError(f"{h5_path}: Minari's data file holds episode_<N> groups only; found {sorted(other)[:5]}.")
        keys = sorted(names, key=lambda k: int(k.split("_")[-1]))
        episodes = []
        for k in keys:
            g = f[k]
            nested = [n for n in ("observations", "actions") if n in g and not hasattr(g[n], "shape")]
            if nested:
                raise DatasetError(
                    f"{h5_path}: {k}/{nested[0]} is a group (a dict or tuple space); torchrl_duq reads "
                    "Box observations and actions only: flatten the space into one array first."
                )
            absent = [n for n in _EPISODE_KEYS if n not in g]
            if absent:
                raise DatasetError(f"{h5_path}: {k} lacks {absent}; a Minari episode holds {list(_EPISODE_KEYS)}.")
            ep = {n: _read(h5_path, g[n]) for n in _EPISODE_KEYS}
            _check_episode(ep, f"{h5_path}: {k}", " Repair the file's {name}.")
            episodes.append(ep)
    if not episodes:
        raise DatasetError(f"{h5_path} holds no episode_* groups.")
    ids = [int(k.split("_")[-1]) for k in keys]
    found = {"total_episodes": len(episodes), "total_steps": int(sum(len(e["rewards"]) for e in episodes))}
    recorded = {k: metadata[k] for k in found if k in metadata}
    if ids != list(range(len(ids))) or any(recorded[k] != found[k] for k in recorded):
        # Minari reads episodes by id, 0 to total_episodes - 1: it would miss or fail on some
        raise DatasetError(
            f"{h5_path} does not match its metadata.json: it holds episodes {_id_ranges(ids)} "
            f"({found['total_episodes']} episodes, {found['total_steps']} steps), the metadata records "
            f"{recorded or 'no totals'}; Minari numbers a dataset's episodes 0 to total_episodes - 1. "
            "Was one of the two files replaced or cut? Write the dataset again (write_minari)."
        )
    return episodes_to_transitions(episodes), metadata


def _attr_value(value):
    # an HDF5 attribute as JSON's types: bytes decoded, numpy scalars and arrays as Python's
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.ndarray):
        return [_attr_value(v) for v in value.tolist()]
    return value.item() if isinstance(value, np.generic) else value


def _id_ranges(ids: list[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"0-2, 5"``."""
    out, start = [], None
    for i, n in enumerate(ids):
        if start is None:
            start = n
        if i + 1 == len(ids) or ids[i + 1] != n + 1:
            out.append(f"{start}" if start == n else f"{start}-{n}")
            start = None
    return ", ".join(out)


_EPISODE_KEYS = ("observations", "actions", "rewards", "terminations", "truncations")


def _check_episode(ep: dict, where: str, fix: str) -> None:
    # Minari's layout: T + 1 observations, T of everything else. Every length is said: a short
    # rewards array would otherwise read as wrong observations
    names = ("observations", "actions", "rewards", "terminations", "truncations")
    lengths = {n: len(ep[n]) for n in names}
    steps = lengths["actions"]
    if lengths["observations"] != steps + 1 or any(lengths[n] != steps for n in names[2:]):
        said = ", ".join(f"{lengths[n]} {n}" for n in names[:-1]) + f" and {lengths[names[-1]]} {names[-1]}"
        raise DatasetError(
            f"{where} has {said}; Minari stores T + 1 observations and T of each other array per episode."
        )
    for name in ("terminations", "truncations"):
        _check_flag_values(where, np.asarray(ep[name]), name, fix.format(name=name))


def validate_transitions(transitions: dict[str, np.ndarray], env: str, source: str | Path) -> dict[str, np.ndarray]:
    """Checks the arrays' shapes against the environment's.

    D4RL's Ant files hold 111-dim observations (27 + 84 contact forces, all
    zero under MuJoCo >= 2), Minari's (Gymnasium's Ant-v5) 105 (27 + 78 contact
    forces); both are cut to the paper's 27 dims, which lead both layouts
    (qpos without x, y, then qvel).

    Returns:
        a new dict of the checked (cut, squeezed) arrays; ``transitions`` itself is left as it was.
    """
    from torchrl_duq.envs import env_info

    info = env_info(env)
    transitions = dict(transitions)  # the caller's dict keeps its arrays, whether the check passes or not
    if transitions["rewards"].ndim == 2 and transitions["rewards"].shape[1] == 1:
        transitions["rewards"] = transitions["rewards"][:, 0]  # as D4RL's get_dataset squeezes [N, 1] rewards
    obs = transitions["observations"]
    if info.name == "ant" and obs.ndim == 2 and obs.shape[1] in (105, 111):
        for k in ("observations", "next_observations"):
            transitions[k] = transitions[k][:, : info.obs_dim]
        obs = transitions["observations"]
    checks = [
        ("observations", obs.shape[1:], (info.obs_dim,)),
        ("next_observations", transitions["next_observations"].shape[1:], (info.obs_dim,)),
        ("actions", transitions["actions"].shape[1:], (info.action_dim,)),
        ("rewards", transitions["rewards"].shape[1:], ()),
    ]
    for what, shape, expected in checks:
        if tuple(shape) != expected:
            raise DatasetError(
                DatasetError.SHAPE.format(
                    path=source, what=what, shape=tuple(transitions[what].shape), env=info.name,
                    gym_id=info.gym_id, expected=f"[N, {', '.join(map(str, expected))}]" if expected else "[N]",
                )
            )
    return transitions


def transitions_to_tensordict(transitions: dict[str, np.ndarray]):
    """TorchRL's offline layout of the transitions, all floats float32.

    Root ``done``/``terminated``/``truncated`` are all ``False``: no state in a
    dataset is reached after a done, and each row's own episode end is under
    ``"next"`` (TorchRL's Minari buffers do the same; its D4RL buffers copy the
    previous row's flags to the root, which no loss reads).

    Examples:
        >>> n = 4
        >>> tr = dict(observations=np.zeros((n, 2)), actions=np.zeros((n, 1)), rewards=np.arange(n, dtype=np.float64),
        ...           terminals=np.array([0, 0, 0, 1], bool), timeouts=np.array([0, 1, 0, 0], bool),
        ...           next_observations=np.ones((n, 2)), episode=np.array([0, 0, 1, 1]))
        >>> td = transitions_to_tensordict(tr)
        >>> td["next", "reward"].dtype, td["next", "done"].squeeze(-1).tolist()
        (torch.float32, [False, True, False, True])
    """
    import torch
    from tensordict import TensorDict

    def f32(x):  # (numpy's cast also brings another byte order's arrays to the machine's)
        return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))

    n = len(transitions["rewards"])
    term = torch.from_numpy(transitions["terminals"].astype(bool)).reshape(n, 1)
    trunc = torch.from_numpy(transitions["timeouts"].astype(bool)).reshape(n, 1)
    false = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict(
        {
            "observation": f32(transitions["observations"]),
            "action": f32(transitions["actions"]),
            "episode": torch.from_numpy(transitions["episode"].astype(np.int64)),
            "done": false,
            "terminated": false.clone(),
            "truncated": false.clone(),
            "next": {
                "observation": f32(transitions["next_observations"]),
                "reward": f32(transitions["rewards"]).reshape(n, 1),
                "done": term | trunc,
                "terminated": term,
                "truncated": trunc,
            },
        },
        batch_size=[n],
    )
