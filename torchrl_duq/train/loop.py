"""The offline training loop: sample, update, log, evaluate, checkpoint.

A run lives in one directory (see :meth:`TrainConfig.run_dir`)::

    config.json      the full TrainConfig, written when the run starts, with the
                     dataset's size and provenance (load_dataset's metadata: file,
                     policy hash, seed, score) and the code version (git commit)
    evals.jsonl      one JSON row per evaluation (rewritten atomically each time)
    checkpoint.pt    networks, optimisers, RNG (and the buffer's sampler and generator),
                     evaluation history (atomic), at every
                     evaluation and every ``checkpoint_interval`` steps between them
    evals.previous.jsonl
                     a run restarted without its checkpoint (a directory copied or
                     committed without it) keeps its earlier rows here until the
                     restart has re-done them all, each compared as it comes
    config.previous.json
                     the config that made those earlier rows, kept beside them
    evals.previous.N.jsonl, config.previous.N.json
                     the rows (and config) of a restart itself cut off without its
                     checkpoint, where they did not reproduce evals.previous.jsonl
                     (where they did, the rows beyond it join evals.previous.jsonl)
    result.json      the final summary, written when the run finishes
    result.previous.json, result.previous.N.json
                     an earlier training's result.json, moved aside by a restart from
                     step 0 (gone once the restart has reproduced its rows; back as
                     result.json once it has reproduced those to the result's step)
    logs/            the TorchRL logger's output (CSV by default)
    logs.previous/, logs.previous.N/
                     an earlier training's logs/, moved aside by a restart from step 0

A run with a ``result.json`` for at least its ``steps``, beside its evaluation row at
the result's step, is finished and is not run again; a run with a ``checkpoint.pt`` resumes from it. The checkpoint is
saved before the evaluation rows are rewritten from it, so a run killed at any
point keeps every finished evaluation; a checkpoint older than the rows (restored from a
backup) keeps the rows it lacks in ``evals.previous.jsonl`` and re-does them. A run with evaluation rows but no checkpoint
trains again from step 0: training is deterministic for a seed on one machine, so the
restart reproduces the rows it re-does; one that differs (another torch build, BLAS or
thread count) raises a warning, and the earlier rows then stay in ``evals.previous.jsonl``.
"""
from __future__ import annotations

import contextlib
import fcntl
import functools
import itertools
import json
import math
import os
import shutil
import socket
import subprocess
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_duq._machine import cpu_model
from torchrl_duq.exceptions import RunLockedError  # defined there: the console script catches it without torch
from torchrl_duq.envs import EnvInfo, env_info, make_env, normalized_score
from torchrl_duq.train.config import (
    RESUMABLE_LOGGERS,
    ConfigMismatchError,
    TrainConfig,
    check_device_available,
    check_logger_available,
)
from torchrl_duq.train.factories import Agent, make_agent, settings_for
from torchrl_duq.train.preprocessing import (
    batch_transform,
    env_transform,
    episode_returns,
    return_scale,
    sampled_dataset,
    state_stats,
)

__all__ = [
    "DatasetMismatchError",
    "RunFiles",
    "RunLockedError",
    "check_dataset",
    "code_version",
    "evaluate",
    "make_update",
    "run_lock",
    "train",
]


@contextlib.contextmanager
def run_lock(run_dir: str | Path):
    """Holds ``<run_dir>/.lock`` while a run trains, so that two sweeps over one
    grid, or a sweep and a hand-started ``train``, never train the same run at once.

    The lock is the kernel's (``flock`` on the file, which names its holder's pid
    and host): it goes with its process, so a killed run leaves no lock to clear
    and a reused pid cannot keep one alive. On a shared filesystem it needs
    ``flock`` support (local disks, NFSv4).

    Raises:
        RunLockedError: another process (or another open of the file in this one) holds it.

    Examples:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> with run_lock(d):
        ...     try:
        ...         with run_lock(d):
        ...             pass
        ...     except RunLockedError as err:
        ...         print("locked:", "is being trained by pid" in str(err))
        locked: True
    """
    path = Path(run_dir).absolute() / ".lock"  # (absolute: removed at the end wherever the cwd is then)
    # the folders this lock makes, removed again if the run leaves nothing in them (a run that
    # failed before its first file, a bad dataset or setting, leaves no empty run folder behind)
    made = [p for p in (path.parent, *path.parent.parents) if not p.exists()]
    for _ in range(3):
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
        except FileNotFoundError:  # another run's lock removed a folder we were making: make it again
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = json.loads(os.read(fd, 4096) or b"{}")
            except ValueError:  # its holder is writing it
                holder = {}
            os.close(fd)
            raise RunLockedError(
                f"{run_dir} is being trained by pid {holder.get('pid', '?')} on {holder.get('host', '?')} "
                f"(it holds {path}); wait for it: the lock is released when that process ends."
            ) from None
        # Between our open and our lock the last holder may have finished and
        # unlinked this file: then the path names another file (or none); retry.
        try:
            current = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            current = False
        if current:
            break
        os.close(fd)
    else:
        raise RunLockedError(f"Could not take {path}: other processes kept replacing it.")
    try:
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), **_process_identity(os.getpid())}).encode())
        yield
    finally:
        # unlinked while still held: whoever opened it meanwhile sees another file and retries
        path.unlink(missing_ok=True)
        os.close(fd)
        for folder in made:  # innermost first; one that holds anything stays, and so do those above it
            try:
                folder.rmdir()
            except OSError:
                break


def lock_holder(run_dir: str | Path) -> dict | None:
    """``{"pid": ..., "host": ...}`` of the process of this host training ``run_dir`` now, else
    ``None``: read from its :func:`run_lock` file without taking the lock (a look never makes a
    starting run fail as locked). A file a killed process left (its pid gone) names no one; one
    of another host's process cannot be checked from here and gives ``None`` too.

    Examples:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> lock_holder(d) is None
        True
        >>> with run_lock(d):
        ...     lock_holder(d)["pid"] == os.getpid()
        True
    """
    try:
        holder = json.loads((Path(run_dir) / ".lock").read_text() or "{}")
        pid = int(holder["pid"])
    except (OSError, ValueError, KeyError, TypeError):  # none, or its holder is writing it
        return None
    if holder.get("host") != socket.gethostname():
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:  # alive, another user's
        pass
    # a file a killed process left, its pid taken since by another process (or the machine booted
    # again, or another machine of the same host name, on a shared disk): where both are known,
    # the boot and the process's start time tell
    now = _process_identity(pid)
    if any(key in holder and key in now and holder[key] != now[key] for key in ("boot", "start")):
        return None
    return holder


def _process_identity(pid: int) -> dict:
    # {"boot": this boot's id, "start": the process's start time in clock ticks since boot}, from
    # Linux's /proc; what cannot be read is left out
    out = {}
    with contextlib.suppress(OSError):
        out["boot"] = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    with contextlib.suppress(OSError, ValueError, IndexError):
        # the fields after the command name, which may hold spaces and brackets: starttime is field 22
        out["start"] = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
    return out


#: What ``git_dirty`` looks at: the code a run executes, not the run files a sweep keeps writing.
CODE_PATHS = ("torchrl_duq", "pyproject.toml")


@functools.lru_cache(maxsize=8)  # per process: the code it imported does not change under it
def code_version(root: str | Path | None = None, paths: tuple[str, ...] = CODE_PATHS) -> dict[str, Any]:
    """The code a run was made with: the package version and, in a git checkout, the commit.

    ``git_dirty`` is True when the package's files (:data:`CODE_PATHS`) differ from
    that commit or new ones are not committed yet; changes elsewhere (the run files
    under ``results/`` that a sweep writes, docs) do not count. Both git fields are
    None outside a checkout (an installed wheel).

    Args:
        root (path, optional): the checkout; default: the one this package is imported from.
        paths (tuple of str, optional): what counts as the code for ``git_dirty``;
            default: :data:`CODE_PATHS`.

    Examples:
        >>> sorted(code_version())
        ['git_commit', 'git_dirty', 'torchrl_duq']
    """
    from torchrl_duq import __version__

    root = Path(root).resolve() if root is not None else Path(__file__).resolve().parents[2]

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    # only the checkout this package is imported from (not a repo around a site-packages)
    top = git("rev-parse", "--show-toplevel")
    commit = git("rev-parse", "HEAD") if top and Path(top).resolve() == root else None
    dirty = None if commit is None else bool(git("status", "--porcelain", "--", *paths))
    return {"torchrl_duq": __version__, "git_commit": commit, "git_dirty": dirty}


class DatasetMismatchError(ValueError):
    """Raised when a dataset does not fit the evaluation environment (keys, shapes) or holds
    values a run cannot train on (an empty buffer, NaN or infinite states or rewards, all-zero
    states, zeroed next states at episode ends): see :func:`check_dataset`.

    Examples:
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_duq.envs import env_info, make_env
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(5))
        >>> _ = rb.extend(make_env("hopper", seed=0).rollout(5))
        >>> try:
        ...     check_dataset(rb, env_info("walker2d"))
        ... except DatasetMismatchError as err:
        ...     print(str(err)[:50])
        The dataset's 'observation' has shape (11,) per tr
    """


def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    # written aside, flushed to disk, then renamed: a process killed, or a machine that goes
    # down, leaves the old file or the new one, never a part of either
    tmp = path.with_name(f".{path.name}.tmp")  # a kill mid-write leaves it: the next write replaces it
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:  # a failed or interrupted write (a full disk, Ctrl-C) leaves no part file behind
        tmp.unlink(missing_ok=True)
        raise
    with contextlib.suppress(OSError):  # the rename itself (not every file system lets a folder be opened)
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


class RunFileError(ValueError):
    """Raised when a run's file cannot be read (a line cut by an edit or a merge, a damaged
    checkpoint); the message names the file and what to do. Nothing has been changed.

    Examples:
        >>> import tempfile
        >>> files = RunFiles(tempfile.mkdtemp())
        >>> _ = files.evals.write_text('{"step": 10}\\n<<<<<<< HEAD\\n')
        >>> try:
        ...     files.read_evals()
        ... except RunFileError as err:
        ...     print(type(err).__name__, "evals.jsonl line 2:" in str(err))
        RunFileError True
    """


class RunFiles:
    """Reads and writes the files of one run directory.

    Examples:
        >>> import tempfile
        >>> files = RunFiles(tempfile.mkdtemp())
        >>> files.write_evals([{"step": 10, "score_mean": 1.0}])
        >>> files.read_evals()
        [{'step': 10, 'score_mean': 1.0}]
        >>> files.status()  # rows but no checkpoint: trains again from step 0
        'restart'
    """

    def __init__(self, run_dir: str | Path) -> None:
        self.dir = Path(run_dir)
        self.config = self.dir / "config.json"
        self.evals = self.dir / "evals.jsonl"
        self.checkpoint = self.dir / "checkpoint.pt"
        self.result = self.dir / "result.json"
        self.previous = self.dir / "evals.previous.jsonl"
        self.previous_config = self.dir / "config.previous.json"
        self.previous_result = self.dir / "result.previous.json"

    @staticmethod
    def _read_json(path: Path) -> dict | None:
        if not path.exists():
            return None
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise RunFileError(
                f"{path}: not JSON ({err.msg} at line {err.lineno}): an edit or a merge cut it. Restore it "
                f"(git checkout -- {path}, if it is committed) or mend it; nothing was changed."
            ) from None

    def read_config(self) -> dict | None:
        return self._read_json(self.config)

    def read_result(self) -> dict | None:
        return self._read_json(self.result)

    def finished_result(self, steps: int) -> dict | None:
        """The ``result.json`` of a run finished at ``steps`` or more, with its last evaluation
        (a row at the result's step); None otherwise: a run finished at a smaller budget
        continues from its checkpoint, and a result without its row (a copy of the folder taken
        while the run wrote its end: ``git add`` read ``evals.jsonl`` first) is made again from
        it. A run extended past ``steps`` since, with rows beyond its result, is still finished
        at ``steps``. The sweep, ``train`` and the report count a run by this (the report also
        asks that no row came after it)."""
        result = self.read_result()
        if result is None or result.get("steps", 0) < steps:
            return None
        return result if any(row["step"] == result["steps"] for row in self.read_evals()) else None

    @staticmethod
    def _read_rows(path: Path) -> list[dict]:
        if not path.exists():
            return []
        rows = []
        for number, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as err:
                raise RunFileError(
                    f"{path} line {number}: not an evaluation row ({err.msg}): {line[:60]!r}. An edit or "
                    f"a merge cut it: restore the file (git checkout -- {path}, if it is committed) or mend "
                    "that line; nothing was changed."
                ) from None
        return rows

    def read_evals(self) -> list[dict]:
        return self._read_rows(self.evals)

    def read_previous(self) -> list[dict]:
        """The rows of an earlier training of this run that a restart has not re-done yet (see :meth:`status`)."""
        return self._read_rows(self.previous)

    def write_json(self, path: Path, data: dict) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        _atomic_write(path, lambda tmp: tmp.write_text(json.dumps(data, indent=2) + "\n"))

    def write_evals(self, rows: list[dict], path: Path | None = None) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        text = "".join(json.dumps(row) + "\n" for row in rows)
        _atomic_write(path or self.evals, lambda tmp: tmp.write_text(text))

    def save_checkpoint(self, state: dict) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        try:
            _atomic_write(self.checkpoint, lambda tmp: torch.save(state, tmp))
        except RuntimeError as err:  # torch.save's writer reports a short write so ("unexpected pos")
            if not any(words in str(err) for words in ("unexpected pos", "write")):
                raise  # another error of torch's (a CUDA tensor's copy, say): its own message
            free = shutil.disk_usage(self.dir).free
            raise OSError(
                f"{self.checkpoint} could not be written ({err}); {free / 2**20:.0f} MiB are free on its disk, "
                "and a full disk gives this error. The previous checkpoint is as it was: free space and run "
                "the same command to resume from it."
            ) from err

    def status(self) -> str:
        """``"finished"`` (a ``result.json`` with its last row: :meth:`finished_result`), ``"interrupted"`` (a checkpoint),
        ``"restart"`` (evaluation rows but no checkpoint) or ``"new"``.

        A sweep runner skips finished runs and calls :func:`train` again on the
        others: an interrupted run resumes from its checkpoint; a restarted one
        (its directory copied without the checkpoint) trains again from step 0,
        keeping its earlier rows in ``evals.previous.jsonl`` until it has re-done them.
        """
        if self.finished_result(0) is not None:
            return "finished"
        if self.checkpoint.exists():
            return "interrupted"
        return "restart" if self.read_evals() or self.read_previous() else "new"

    def load_checkpoint(self) -> dict | None:
        if not self.checkpoint.exists():
            return None
        try:
            return torch.load(self.checkpoint, map_location="cpu", weights_only=False)
        except Exception as err:  # torch.load raises RuntimeError, EOFError or an unpickling error
            raise RunFileError(
                f"{self.checkpoint} cannot be read ({type(err).__name__}: {err}): it is damaged or was cut "
                f"short. Move it aside (e.g. to {self.checkpoint.name}.bad) to train the run again from step 0: "
                f"the rows of {self.evals.name} are then kept in {self.previous.name} and compared as they "
                "are re-done. Nothing was changed."
            ) from err


def check_dataset(replay_buffer, info: EnvInfo) -> int:
    """Checks that a replay buffer holds transitions of ``info``'s domain; returns its size.

    Raises:
        DatasetMismatchError: a key is missing or a shape differs from the env's; the states or
            rewards hold NaN or inf; every state is 0, or every truncated step's next state is
            (values a reader got wrong, as TorchRL 0.15's Minari and D4RL buffers do).

    Examples:
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_duq.envs import env_info, make_env
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(5))
        >>> _ = rb.extend(make_env("hopper", seed=0).rollout(5))
        >>> check_dataset(rb, env_info("hopper"))
        5
    """
    if len(replay_buffer) == 0:
        raise DatasetMismatchError(
            "The replay buffer is empty: extend it with the offline dataset's transitions first, or "
            "pass none and let the config's dataset (a name or a file) be loaded."
        )
    sample = replay_buffer[:2]
    expected = {
        "observation": info.obs_dim,
        ("next", "observation"): info.obs_dim,
        "action": info.action_dim,
        ("next", "reward"): 1,
        ("next", "done"): 1,
        ("next", "terminated"): 1,
    }
    keys = set(sample.keys(True, True))
    for key, dim in expected.items():
        if key not in keys:
            raise DatasetMismatchError(
                f"The dataset has no {key!r} entry (it has {sorted(map(str, keys))}); "
                f"TorchRL's offline layout is expected."
            )
        shape = tuple(sample.get(key).shape[1:])
        if shape != (dim,):
            raise DatasetMismatchError(
                f"The dataset's {key!r} has shape {shape} per transition but {info.gym_id} needs "
                f"({dim},): is the dataset of another environment?"
            )
    _check_values(replay_buffer)
    return len(replay_buffer)


def _check_values(replay_buffer) -> None:
    # The stored values, where the buffer holds a TensorDict storage (a buffer built by hand, or
    # by one of TorchRL's dataset readers): what a key and shape check cannot see
    from torchrl.data.replay_buffers.storages import TensorStorage

    storage = replay_buffer.storage
    if not isinstance(storage, TensorStorage) or not isinstance(storage._storage, TensorDictBase):
        return
    stored = storage._storage[: len(storage)]
    for key in ("observation", ("next", "observation"), ("next", "reward")):
        value = stored.get(key)
        if not value.is_floating_point():
            continue
        bad = int((~torch.isfinite(value)).flatten(1).any(1).sum())
        if bad:
            raise DatasetMismatchError(
                f"The dataset's {key!r} is NaN or infinite in {bad:,} of {len(stored):,} transitions: "
                "clean or drop those rows before training."
            )
    states = stored.get("observation")
    if not bool(states.any()):
        raise DatasetMismatchError(
            "Every 'observation' of the dataset is 0: the data were not read (TorchRL 0.15's "
            "MinariExperienceReplay writes all-zero data when it converts a local dataset). Load the "
            "file with torchrl_duq.data.load_dataset(path) instead."
        )
    flags = [stored.get(("next", k), None) for k in ("terminated", "truncated")]
    flags = [f.reshape(len(stored), -1).any(1) for f in flags if f is not None]
    if flags:
        ends = torch.stack(flags).any(0)  # each episode's last transition
        zero = ~stored.get(("next", "observation")).flatten(1).any(1)
        if bool(ends.any()) and bool(zero[ends].all()):
            raise DatasetMismatchError(
                f"The next state of every episode's last transition ({int(ends.sum()):,}, terminated or "
                "truncated) is all zeros (TorchRL's D4RLExperienceReplay stores them so): training "
                "bootstraps from the truncated ones, and DUQ weighs them all by the zero state's region. "
                "Load the file with torchrl_duq.data.load_dataset(path), which keeps D4RL's next_observations."
            )


def make_update(
    agent: Agent, *, bf16: bool = False, keep_priority: bool = False
) -> Callable[[TensorDictBase, bool], TensorDictBase]:
    """One gradient step on a batch: ``update(batch, update_actor) -> losses``.

    The losses of all optimisers are summed and back-propagated once (TorchRL's
    losses detach what each optimiser must not move), then every optimiser steps.
    On steps with ``update_actor=False`` the actor's loss and optimiser are left out:
    the agent's ``critic_loss`` runs instead of its loss where it has one (TD3+BC's
    delayed steps then compute no actor loss), and ``losses`` lack the actor's terms.
    With ``bf16`` the loss's forward runs under bfloat16 autocast on the loss's
    device (weights, gradients and optimiser state stay float32). A batch on
    another device than the loss's (a CPU buffer, a GPU run) is moved to it. With
    ``keep_priority`` the TD errors the loss writes (its ``priority`` key) are left on
    ``batch`` in float32, for a prioritized buffer to read (from a GPU batch that is a
    copy to the buffer's device at every step, so only a prioritized run asks for it).

    Examples:
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_duq.envs import make_env
        >>> from torchrl_duq.train import TrainConfig, make_agent
        >>> env = make_env("hopper", seed=0)
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(64), batch_size=16)
        >>> _ = rb.extend(env.rollout(64, break_when_any_done=False))
        >>> agent = make_agent(TrainConfig(algo="td3bc", hidden=(16,)), env.action_spec, 11)
        >>> update = make_update(agent)
        >>> losses = update(rb.sample(), True)
        >>> sorted(losses.keys())
        ['loss_actor', 'loss_qvalue']
    """
    groups = {True: list(agent.optimizers), False: [n for n in agent.optimizers if n != "actor"]}
    loss_names = sorted({k for keys in agent.loss_keys.values() for k in keys})
    critic_names = sorted({k for n in groups[False] for k in agent.loss_keys[n]})
    device = next(agent.loss.parameters()).device

    def update(batch: TensorDictBase, update_actor: bool) -> TensorDictBase:
        data = batch
        if device.type != "cpu" and batch.device != device:  # a CPU buffer feeding a GPU run
            data = batch.to(device, non_blocking=True)
        critic_only = not update_actor and agent.critic_loss is not None
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            out = agent.critic_loss(data) if critic_only else agent.loss(data)
        if keep_priority:  # the TD errors a prioritized buffer reads back from the batch it gave
            priority = data.get(agent.loss.tensor_keys.priority)
            if data is not batch or priority.dtype != torch.float32:
                batch.set(agent.loss.tensor_keys.priority, priority.to(batch.device, torch.float32))
        names = groups[update_actor]
        total = sum(out.get(k).float() for n in names for k in agent.loss_keys[n])
        for n in names:
            agent.optimizers[n].zero_grad(set_to_none=True)
        total.backward()
        for n in names:
            agent.optimizers[n].step()
        return out.select(*(critic_names if critic_only else loss_names)).detach()

    return update


def evaluate(policy, env, *, episodes: int, max_steps: int, seed: int) -> list[float]:
    """Undiscounted returns of ``episodes`` deterministic episodes, seeded by ``seed``.

    The env and the policy's own draws (BCQ's candidate actions) are seeded by ``seed``, on a
    fork of torch's generators: the same episodes at every call, and the training around it
    draws on as if there had been no evaluation (the same batches whatever the evaluation
    settings).

    Examples:
        >>> from torchrl.envs.utils import RandomPolicy
        >>> from torchrl_duq.envs import make_env
        >>> env = make_env("hopper")
        >>> returns = evaluate(RandomPolicy(env.action_spec), env, episodes=2, max_steps=5, seed=0)
        >>> len(returns), returns == evaluate(RandomPolicy(env.action_spec), env, episodes=2, max_steps=5, seed=0)
        (2, True)
    """
    devices = list(range(torch.cuda.device_count())) if torch.cuda.is_initialized() else []
    with torch.random.fork_rng(devices=devices):
        # only the generators the fork restores (torch.manual_seed would also queue a seed for
        # CUDA not yet initialised, which would outlive the fork)
        torch.random.default_generator.manual_seed(seed)
        if devices:
            torch.cuda.manual_seed_all(seed)
        env.set_seed(seed)
        returns = []
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for _ in range(episodes):
                td = env.rollout(max_steps, policy, break_when_any_done=True)
                returns.append(float(td["next", "reward"].sum()))
    return returns


def _resolve_dataset(cfg: TrainConfig, replay_buffer):
    if replay_buffer is not None:
        return replay_buffer
    from torchrl_duq.data import load_dataset

    return load_dataset(cfg.dataset, batch_size=cfg.batch_size, env=cfg.env)


#: the dataset provenance a run records (from load_dataset's ``metadata``, when there is one)
_DATASET_FIELDS = (
    "name", "path", "format", "gym_id", "policy_sha256", "seed", "size", "return_mean", "normalized_score",
    "generator_version", "cpu", "mujoco_version", "torch_version", "next_states_rule",
    # the rollouts' layout (each worker rolls out its own seeded share): other workers, other data
    "workers", "num_envs",
)


def _dataset_metadata(replay_buffer) -> dict[str, Any] | None:
    metadata = getattr(replay_buffer, "metadata", None)
    if not isinstance(metadata, dict):
        return None
    return {k: _jsonable(metadata[k]) for k in _DATASET_FIELDS if k in metadata}


def _jsonable(value):
    return value if isinstance(value, (str, int, float, bool, type(None))) else str(value)


#: what identifies a run's data (not where the file lies: the path differs from machine to machine)
_DATA_IDENTITY = ("name", "format", "gym_id", "policy_sha256", "seed", "size", "return_mean", "generator_version",
                  "next_states_rule")


def _data_differences(saved: dict, replay_buffer, dataset_size: int) -> dict[str, tuple]:
    """``{what: (then, now)}`` where the data of the run whose config.json is ``saved`` are not
    those of ``replay_buffer`` (empty when they are, or when ``saved`` recorded nothing to tell)."""
    before, now = saved.get("dataset_metadata"), _dataset_metadata(replay_buffer)
    diff = {}
    if saved.get("dataset_size") not in (None, dataset_size):
        diff["transitions"] = (saved["dataset_size"], dataset_size)
    if before is not None and now is not None:
        diff.update({k: (before.get(k), now.get(k)) for k in _DATA_IDENTITY if before.get(k) != now.get(k)})
    return diff


def _check_same_data(files: RunFiles, saved: dict, replay_buffer, dataset_size: int, *, finished: bool = False) -> None:
    """A resumed run goes on with the data it started on (a regenerated dataset is other data),
    and a ``finished`` run's result is only that data's.

    ``saved`` is the run's config.json (``{}`` when it has none).
    """
    diff = _data_differences(saved, replay_buffer, dataset_size)
    if diff:
        raise ConfigMismatchError(
            f"{files.dir} {'finished' if finished else 'started'} on other data than this buffer holds ("
            + ", ".join(f"{k}: then {a!r}, now {b!r}" for k, (a, b) in diff.items())
            + (
                "): its result is not this data's. Give it another out_dir, or delete its result.json and "
                "checkpoint.pt to train it again on these data" if finished else
                "): resume it on the dataset it started on, or delete its checkpoint.pt to train it "
                "again from step 0 on this one"
            )
            + " (its evaluations are kept and compared)."
        )


def _all_transforms(transform):
    # Compose nests: a DUQ inside a user's Compose counts too (else rewards would be shaped twice)
    from torchrl.envs.transforms import Compose

    for t in transform:
        yield t
        if isinstance(t, Compose):
            yield from _all_transforms(t)


def _buffer_duq(cfg: TrainConfig, replay_buffer):
    """The buffer's :class:`~torchrl_duq.DUQTransform` (``None`` without one), refused when the
    run's config would not describe it: the run files record the config as the run's DUQ.

    Raises:
        ValueError: a DUQ in a ``duq=False`` run (it would train on the reshaped reward, filed as
            the original's), or one of other ``n_clusters``, ``sigmoid_range``, ``weight_on`` or
            ``seed`` (a transform made without a seed passes; a fitted one is used as it is, so a
            second seed on the same buffer would reuse the first seed's clusters), one not fitted, or
            one of other features, standardisation or keys than the config's DUQ.
    """
    from torchrl_duq.transform import DUQTransform

    if replay_buffer is None:
        return None
    existing = [t for t in _all_transforms(replay_buffer.transform) if isinstance(t, DUQTransform)]
    if not existing:
        return None
    transform = existing[0]
    if not cfg.duq:
        raise ValueError(
            "The replay buffer holds a DUQTransform but the run's config has duq=False: the run would train "
            "on DUQ's reshaped reward and be filed as the original reward's. Pass a buffer without it (load the "
            "dataset again, e.g. with torchrl_duq.data.load_dataset), or set duq=True with the transform's settings."
        )
    mine = (transform.n_clusters, tuple(transform.sigmoid_range), transform.weight_on)
    if mine != (cfg.n_clusters, tuple(cfg.sigmoid_range), cfg.weight_on):
        raise ValueError(
            f"The replay buffer's DUQTransform has n_clusters={mine[0]}, sigmoid_range={mine[1]}, "
            f"weight_on={mine[2]!r} but the run's config says n_clusters={cfg.n_clusters}, "
            f"sigmoid_range={tuple(cfg.sigmoid_range)}, weight_on={cfg.weight_on!r}; "
            "set the config to the transform's settings (the run files record the config)."
        )
    if not transform.is_fitted:  # the run reads its data through the buffer's transforms
        raise ValueError(
            "The replay buffer's DUQTransform is not fitted: fit it first (duq.fit(replay_buffer)), or leave it "
            "out of the buffer's transforms and set duq=True: the run then fits its own."
        )
    if transform.seed is not None and transform.seed != cfg.seed:
        raise ValueError(
            f"The replay buffer's DUQTransform has seed={transform.seed} but the run's seed is {cfg.seed}: "
            "a run uses a buffer's DUQ as it is (fitted once), so this seed would train on another seed's "
            "clusters and the seeds' spread would leave out k-means'. Load the dataset again for each seed (e.g. "
            f"with torchrl_duq.data.load_dataset), give the run seed={transform.seed}, or, to share one fit "
            "between seeds, make the transform with seed=None."
        )
    # what TrainConfig cannot say: a run with them would be filed as the paper's DUQ (the solver's
    # options, backend, algorithm and kmeans_kwargs, fit the same clusters' method and pass; the
    # run's fit summary records them)
    method = {"features": "state", "normalize": True, "state_key": "observation", "reward_key": ("next", "reward")}
    other = {k: getattr(transform, k) for k, v in method.items() if getattr(transform, k) != v}
    if other:
        raise ValueError(
            "The replay buffer's DUQTransform has "
            + ", ".join(f"{k}={v!r}" for k, v in other.items())
            + ", which a TrainConfig cannot record (its runs are DUQ on standardised states, weighing the reward "
            f"at ('next', 'reward')): make it with {', '.join(f'{k}={method[k]!r}' for k in other)}, or train it "
            "in a loop of your own (see tutorials/train_cql_with_duq.py)."
        )
    return transform


def _is_prioritized(replay_buffer) -> bool:
    """Whether a buffer samples by priority; refuses one whose priorities training cannot update.

    Raises:
        TypeError: a prioritized sampler in a buffer without ``update_tensordict_priority`` (a plain
            ``ReplayBuffer``).
        ValueError: a prioritized buffer made with ``sync=False``, whose sampler is a
            ``RandomSampler`` and whose priorities live apart.
    """
    from torchrl.data import PrioritizedSampler

    sampler = getattr(replay_buffer, "sampler", None)
    if getattr(type(replay_buffer), "prioritized_sampler", None) is not None and (
        replay_buffer.prioritized_sampler is not sampler
    ):
        raise ValueError(
            f"The replay buffer ({type(replay_buffer).__name__}) keeps its priorities apart from its sampler "
            "(sync=False), so a run's checkpoint could not restore them: make it with sync=True (the "
            "default); an offline run writes nothing to the buffer while it trains."
        )
    if not isinstance(sampler, PrioritizedSampler):
        return False
    if not hasattr(replay_buffer, "update_tensordict_priority"):
        raise TypeError(
            f"The replay buffer ({type(replay_buffer).__name__}) samples with a PrioritizedSampler but has no "
            "update_tensordict_priority, so training could not update its priorities: make it a "
            "TensorDictReplayBuffer (or TensorDictPrioritizedReplayBuffer) with the same sampler."
        )
    return True


def _priority_updater(replay_buffer, loss) -> Callable[[TensorDictBase], None] | None:
    """How the loop hands a prioritized buffer the TD errors of the batch it just trained on:
    ``replay_buffer.update_tensordict_priority``, as TorchRL's own training scripts call it after
    each loss, with the loss writing its errors where the buffer reads them (its
    ``priority_key``). None for a buffer that samples otherwise.
    """
    if not _is_prioritized(replay_buffer):
        return None
    key = getattr(replay_buffer, "priority_key", "td_error")
    if loss.tensor_keys.priority != key:
        loss.set_keys(priority=key)
    return replay_buffer.update_tensordict_priority


def _sampling_state(replay_buffer) -> dict[str, Any]:
    """What a buffer's next draws depend on besides torch's global RNG: its sampler's state (a
    ``SamplerWithoutReplacement``'s permutation, a prioritized sampler's trees; empty for
    ``RandomSampler``), with the device of each of its tensors (a checkpoint loads on the CPU),
    and the state of the generator it was given (``generator=``), if any.

    A prefetching buffer (``prefetch=``) has drawn its queued batches already: resumed, it goes on
    from after them, so its run does not draw as an uninterrupted one would.
    """
    rng = getattr(replay_buffer, "_rng", None)  # TorchRL has no public getter; its state_dict reads it so
    sampler = replay_buffer.sampler
    state = sampler.state_dict()
    return {"sampler_type": type(sampler).__name__, "sampler": state,
            "devices": {k: str(v.device) for k, v in state.items() if isinstance(v, torch.Tensor)},
            "generator": None if rng is None else rng.get_state(),
            "numpy_rng": np.random.get_state() if _draws_from_numpy(replay_buffer) else None}


def _draws_from_numpy(replay_buffer) -> bool:
    """Whether the buffer's sampler draws from numpy's global RNG: TorchRL's ``PrioritizedSampler``
    on CPU trees without a generator (``np.random.uniform``), which the run then seeds and
    checkpoints as it does torch's."""
    from torchrl.data import PrioritizedSampler

    sampler = replay_buffer.sampler
    return isinstance(sampler, PrioritizedSampler) and getattr(sampler, "_rng", None) is None


def _check_sampling(replay_buffer, state: dict | None) -> None:
    """Refuses to resume a checkpoint's :func:`_sampling_state` with a buffer that samples otherwise
    (None: a checkpoint saved before it was recorded, whose runs sampled with ``RandomSampler``).

    Raises:
        ConfigMismatchError: a buffer of another sampler type, or with(out) a generator where the
            checkpoint's had none (one): the run would not draw on as it did.
    """
    if state is None:
        return
    now = {"sampler_type": type(replay_buffer.sampler).__name__, "generator": getattr(replay_buffer, "_rng", None) is not None}
    was = {"sampler_type": state["sampler_type"], "generator": state["generator"] is not None}
    if now != was:
        diff = ", ".join(f"{k}: saved {was[k]!r} vs now {now[k]!r}" for k in now if now[k] != was[k])
        raise ConfigMismatchError(
            f"The run's checkpoint was saved with a replay buffer that sampled otherwise ({diff}): resume it "
            "with a buffer made as the first one was (the same sampler, and a generator if it had one)."
        )


def _restore_sampling(replay_buffer, state: dict | None) -> None:
    """Sets a buffer's sampling back to a checkpoint's :func:`_sampling_state` (checked by
    :func:`_check_sampling`), each sampler tensor on the device it was saved from."""
    if state is None:
        return
    devices = state["devices"]
    replay_buffer.sampler.load_state_dict(
        {k: v.to(devices[k]) if k in devices else v for k, v in state["sampler"].items()}
    )
    if state["generator"] is not None:
        replay_buffer._rng.set_state(state["generator"])
    if state.get("numpy_rng") is not None:  # (checkpoints before it have none)
        np.random.set_state(state["numpy_rng"])


#: the parts of a DUQ fit that make its weights
_FIT_PARTS = ("loc_", "scale_", "cluster_centers_", "counts_", "weights_")


def _check_same_fit(files: RunFiles, replay_buffer, cfg: TrainConfig, saved: dict | None) -> None:
    """Refuses to resume a DUQ run on a caller's fitted DUQTransform other than the fit the run
    trained with (``saved``, its checkpoint's): every weight would change mid-run, and the run
    files would describe the new fit. A seedless DUQ fitted in a new process clusters anew."""
    transform = _buffer_duq(cfg, replay_buffer)
    if transform is None or saved is None:
        return  # the run loads its own fit into a DUQ of its own (_apply_duq)
    state = saved["state"]
    differ = [name for name in _FIT_PARTS if not torch.equal(
        transform._buffers[name].detach().cpu().double(), state[name].cpu().double())]
    if differ:
        raise ConfigMismatchError(
            f"{files.checkpoint} trained with its own DUQ fit, but the replay buffer's DUQTransform holds "
            f"another ({', '.join(differ)} differ): resumed on it, the run would change its weights mid-run. "
            "Pass the buffer without a fitted DUQ (the run loads its own fit), or load the run's fit into "
            "the transform first (duq.load_state_dict(torch.load(checkpoint, weights_only=False)['duq']"
            "['state']), then duq.label(rb) to write its cluster column), or give another out_dir to train "
            "on this fit from step 0; nothing was changed."
        )


def _apply_duq(cfg: TrainConfig, replay_buffer, saved: dict | None = None):
    """Fits DUQ on the dataset and appends it to the buffer's transforms, as a user would.

    ``saved`` is a checkpoint's ``{"state": state_dict, "summary": ...}``: a resumed
    run loads its own fit instead of clustering again (the same weights whatever
    the threads) and writes its cluster column into the buffer (searching each
    batch instead cost 1.4 ms per 256 states with 1024 clusters, 12 ms with 4096, measured
    here beside two busy trainers).

    Returns the transform and its fit's summary (:meth:`DUQTransform.fit_summary`)
    with ``fit_seconds`` (``None`` when the caller's buffer came with a fitted transform)
    and ``solver`` (:func:`_solver`).
    """
    from torchrl_duq.transform import DUQTransform

    transform = _buffer_duq(cfg, replay_buffer)
    if transform is not None:  # the caller's, fitted (_buffer_duq refuses it otherwise)
        return transform, {**transform.fit_summary(), "fit_seconds": None, "solver": _solver(transform)}
    transform = DUQTransform(
        n_clusters=cfg.n_clusters, sigmoid_range=cfg.sigmoid_range, weight_on=cfg.weight_on, seed=cfg.seed
    )
    if saved is not None:
        transform.load_state_dict(saved["state"])
        transform.label(replay_buffer)
        summary = saved["summary"]
    else:
        tic = time.perf_counter()
        transform.fit(replay_buffer)
        summary = {**transform.fit_summary(), "fit_seconds": time.perf_counter() - tic}
    replay_buffer.append_transform(transform)
    # (a checkpoint from before the solver was recorded: the run's own fit, made as this one)
    return transform, {**summary, "solver": summary.get("solver", _solver(transform))}


def _solver(transform) -> dict[str, Any]:
    """How a DUQ transform clusters, for the run files: its ``backend`` (an estimator by its class
    name), ``algorithm`` and ``kmeans_kwargs`` (values JSON cannot hold by their ``repr``).

    Examples:
        >>> from torchrl_duq import DUQTransform
        >>> _solver(DUQTransform(backend="sklearn", kmeans_kwargs={"n_init": 3}))
        {'backend': 'sklearn', 'algorithm': 'lloyd', 'kmeans_kwargs': {'n_init': 3}}
    """
    backend = transform.backend if isinstance(transform.backend, str) else type(transform.backend).__name__
    kwargs = json.loads(json.dumps(transform.kmeans_kwargs, default=repr))
    return {"backend": backend, "algorithm": transform.algorithm, "kmeans_kwargs": kwargs}


def _fit_preprocessing(cfg: TrainConfig, replay_buffer, saved: dict | None = None) -> dict[str, Any]:
    """The run's state standardisation and reward scale, fitted on the dataset as sampling gives it
    (after DUQ), or ``saved`` (a checkpoint's) when resuming: ``{}`` when the run uses neither.

    Keys: ``state_loc`` and ``state_scale`` (tensors), ``reward_scale`` with the
    ``return_min``, ``return_max`` and ``episodes`` it came from.
    """
    if not (cfg.uses("state_norm") or cfg.uses("reward_scale")):
        return {}
    if saved is not None:
        return saved
    reward_key = ("next", "reward")
    if cfg.duq and cfg.reward_scale_on == "original" and cfg.uses("reward_scale"):
        reward_key = _original_reward_key(replay_buffer)
    keys = ["observation", ("next", "observation"), ("next", "reward"), ("next", "done")]
    data = sampled_dataset(replay_buffer, list(dict.fromkeys([*keys, reward_key])))
    out: dict[str, Any] = {}
    if cfg.uses("state_norm"):
        # on the CPU, as a checkpoint loads them; the loop moves them to the batches' device
        out["state_loc"], out["state_scale"] = (t.cpu() for t in state_stats(data["observation"]))
    if cfg.uses("reward_scale"):
        returns = episode_returns(data, reward_key)
        out["reward_scale"] = return_scale(returns)
        out.update(return_min=float(returns.min()), return_max=float(returns.max()), episodes=returns.numel())
    return out


def _original_reward_key(replay_buffer):
    # where the buffer's DUQTransform keeps the reward it shapes, for a scale fitted on it
    from torchrl_duq.transform import DUQTransform

    duq = next((t for t in replay_buffer.transform if isinstance(t, DUQTransform)), None)
    if duq is None or duq.original_reward_key is None:
        raise ValueError(
            "reward_scale_on='original' fits the reward scale on the reward DUQ shapes, which the buffer's "
            "DUQTransform keeps under its original_reward_key; "
            + ("the buffer has no DUQTransform." if duq is None else "this one keeps none (original_reward_key=None).")
            + " Give it an original_reward_key, or use reward_scale_on='shaped'."
        )
    from tensordict.utils import unravel_key

    return unravel_key(duq.original_reward_key)


def settings_differences(saved: dict, settings: dict) -> dict[str, tuple]:
    """``{setting: (recorded, now)}`` for the algorithm settings a run's ``config.json`` recorded
    (``loss_settings``) other than ``settings``; empty when they agree or none were recorded
    (a run saved before the settings were: nothing to compare)."""
    recorded = saved.get("loss_settings")
    if recorded is None or recorded == settings:
        return {}
    keys = sorted(set(recorded) | set(settings))
    return {k: (recorded.get(k), settings.get(k)) for k in keys if recorded.get(k) != settings.get(k)}


def check_same_settings(saved: dict, settings: dict, run_dir) -> None:
    """Refuses a run directory whose ``config.json`` recorded other algorithm settings (``loss_settings``).

    A run saved before the settings were recorded passes (nothing to compare).

    Raises:
        ConfigMismatchError: naming each setting that differs.
    """
    differences = settings_differences(saved, settings)
    if not differences:
        return
    diff = ", ".join(f"{k}: saved {was!r} vs now {now!r}" for k, (was, now) in differences.items())
    raise ConfigMismatchError(
        f"{run_dir} was trained with other algorithm settings than this code's ({diff}): the "
        "defaults changed since it started. Finish it with the code it started with "
        "(config.json's code_version), or move the run directory away to train it anew."
    )


def train(config: TrainConfig, replay_buffer=None) -> dict[str, Any]:
    """Trains one offline run and returns its ``result.json`` content.

    Everything that can be wrong (algorithm, environment, dataset shapes, a
    run directory of another configuration) raises before training starts.

    Args:
        config (TrainConfig): the run.
        replay_buffer (TensorDictReplayBuffer, optional): the dataset; loaded
            with :func:`torchrl_duq.data.load_dataset` from ``config.dataset``
            when not given. With ``config.duq`` a fitted
            :class:`~torchrl_duq.DUQTransform` is appended to its transforms; a fitted one
            already there is used as it is, and must have the config's ``n_clusters``,
            ``sigmoid_range``, ``weight_on`` and ``seed`` (or no seed). Load the dataset again
            for each seed's run. Without ``config.duq``, a buffer holding a DUQ is refused.
            A buffer with a ``PrioritizedSampler`` gets the loss's TD errors as the
            priorities of each batch after its update (``update_tensordict_priority``, as
            TorchRL's training scripts do; the loss writes them under the buffer's
            ``priority_key``; one made with ``sync=False`` is refused). Without a
            ``generator=``, TorchRL's sampler draws from numpy's global RNG: the run seeds
            it with its seed and checkpoints it, so that a resumed run draws on as it did.

    Examples:
        >>> import tempfile
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_duq import make_env
        >>> data = make_env("hopper", seed=0).rollout(200, break_when_any_done=False)
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200))
        >>> _ = rb.extend(data)
        >>> cfg = TrainConfig(algo="td3bc", dataset="hopper-random", steps=20, batch_size=32,
        ...     hidden=(16,), eval_interval=10, eval_episodes=1, eval_max_steps=20,
        ...     out_dir=tempfile.mkdtemp(), progress=False)
        >>> result = train(cfg, rb)
        >>> result["steps"], len(RunFiles(cfg.run_dir()).read_evals())
        (20, 2)
    """
    cfg = config.validate()
    env_info(cfg.env)  # an unknown environment errors here, before anything is written
    check_device_available(cfg.device)  # and a GPU run on a machine without one
    check_logger_available(cfg.logger)  # and a logger whose package is not installed
    _buffer_duq(cfg, replay_buffer)  # and a caller's DUQ that the config does not describe
    _is_prioritized(replay_buffer)  # and a prioritized buffer whose priorities cannot be updated
    files = RunFiles(cfg.run_dir())
    saved = files.read_config()
    if saved is not None:
        cfg.check_same_run(saved, files.dir)
    result = files.finished_result(cfg.steps)
    if result is not None:
        # a run finished under other algorithm settings is not this code's result, nor one
        # finished on other data than those given (a buffer of the caller's, or a file made anew)
        check_same_settings(saved or {}, settings_for(cfg), files.dir)
        if saved is not None and (saved.get("dataset_metadata") is not None or saved.get("dataset_size") is not None):
            replay_buffer = _resolve_dataset(cfg, replay_buffer)
            _check_same_data(files, saved, replay_buffer, check_dataset(replay_buffer, env_info(cfg.env)), finished=True)
        return result
    with run_lock(files.dir):
        return _train(cfg, files, replay_buffer)


def _train(cfg: TrainConfig, files: RunFiles, replay_buffer) -> dict[str, Any]:
    info = env_info(cfg.env)
    result = files.finished_result(cfg.steps)  # again, under the lock: another process may have just finished it
    if result is not None:
        return result
    ckpt = files.load_checkpoint()
    saved = files.read_config() or {}  # read under the lock, as the checkpoint
    if ckpt is not None and not cfg.resume:
        raise FileExistsError(f"{files.checkpoint} exists and resume=False; use another out_dir or delete it.")
    if ckpt is not None and ckpt["step"] > cfg.steps:
        raise ConfigMismatchError(
            f"{files.checkpoint} is at step {ckpt['step']:,}, beyond this run's steps={cfg.steps:,}: give "
            f"steps >= {ckpt['step']:,} to finish it, or another out_dir to train {cfg.steps:,} steps anew."
        )
    if ckpt is not None and not saved:  # config.json lost beside its checkpoint: the checkpoint's own
        cfg.check_same_run(ckpt["config"], files.dir)

    replay_buffer = _resolve_dataset(cfg, replay_buffer)
    dataset_size = check_dataset(replay_buffer, info)
    if ckpt is not None:
        _check_same_data(files, saved, replay_buffer, dataset_size)
        _check_sampling(replay_buffer, ckpt.get("sampling"))
        _check_same_fit(files, replay_buffer, cfg, ckpt.get("duq"))
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    if _draws_from_numpy(replay_buffer):  # its draws repeat with the run's seed, as torch's do
        np.random.seed(cfg.seed)
    env = make_env(cfg.env, device=cfg.device)
    agent = make_agent(cfg, env.action_spec, info.obs_dim)
    settings = json.loads(json.dumps(agent.settings))
    if ckpt is not None:
        check_same_settings(saved, settings, files.dir)
    update_priority = _priority_updater(replay_buffer, agent.loss)
    update = make_update(agent, bf16=cfg.bf16, keep_priority=update_priority is not None)
    duq, duq_fit = _apply_duq(cfg, replay_buffer, ckpt and ckpt.get("duq")) if cfg.duq else (None, None)
    preprocess = _fit_preprocessing(cfg, replay_buffer, ckpt and ckpt.get("preprocess"))
    prepare = batch_transform(preprocess.get("state_loc"), preprocess.get("state_scale"), preprocess.get("reward_scale"))
    if "state_loc" in preprocess:
        env = env.append_transform(env_transform(preprocess["state_loc"].to(cfg.device), preprocess["state_scale"].to(cfg.device)))
    prepare_device = torch.device("cpu")  # where the statistics are (the CPU, as checkpoints keep them)

    step, evals, logger_state = 0, [], None
    cpu = cpu_model()
    # running loss sums since the last evaluation and the updates each was summed over (TD3+BC's
    # actor loss: its own steps only), the updates, and the training seconds they took
    sums, terms, count, interval_s = {}, {}, 0, 0.0
    if ckpt is not None:
        agent.loss.load_state_dict(ckpt["loss"])
        for name, opt in agent.optimizers.items():
            opt.load_state_dict(ckpt["optimizers"][name])
        agent.updater.load_state_dict(ckpt["updater"])
        torch.set_rng_state(ckpt["rng"])
        if ckpt.get("cuda_rng") is not None and torch.device(cfg.device).type == "cuda":
            torch.cuda.set_rng_state(ckpt["cuda_rng"], cfg.device)  # CQL's and BCQ's draws on the GPU
        _restore_sampling(replay_buffer, ckpt.get("sampling"))
        step, evals, logger_state = ckpt["step"], ckpt["evals"], ckpt["logger"]
        if cfg.logger not in RESUMABLE_LOGGERS or ckpt.get("logger_type", cfg.logger) != cfg.logger:
            logger_state = None  # TorchRL resumes only these loggers, each from its own state
        count, interval_s = ckpt.get("count", 0), ckpt.get("interval_s", 0.0)
        sums = {} if ckpt.get("sums") is None else dict(ckpt["sums"].items())  # a TensorDict before "terms"
        terms = ckpt.get("terms", dict.fromkeys(sums, count))  # before "terms": every term on every update
        _keep_rows_the_checkpoint_lacks(files, evals, saved)
        files.write_evals(evals)
    else:
        earlier = files.read_evals()
        if earlier:
            # restarted without a checkpoint: keep the earlier training's rows (and the config
            # that made them) until re-done; evals.jsonl holds this training's rows only
            _keep_to_redo(files, earlier, saved)
            files.write_evals([])
        _keep_earlier_logs(files)  # and logs/ this training's lines only (TorchRL's CSVs append)
        _keep_earlier_result(files)  # and result.json none but this training's
    # a restart on another file of its dataset (made again, on another machine, say) cannot
    # reproduce the earlier training's rows: they are kept, not compared
    other_data = {}
    if files.previous.exists():
        other_data = _data_differences(files._read_json(files.previous_config) or {}, replay_buffer, dataset_size)
        if other_data:
            import warnings

            warnings.warn(
                f"{files.dir}: the earlier training, whose rows a restart without checkpoint re-does, ran on "
                "other data (" + ", ".join(f"{k}: then {a!r}, now {b!r}" for k, (a, b) in other_data.items())
                + f"): its rows stay in {files.previous.name} and are not compared with this training's.",
                RuntimeWarning,
                stacklevel=2,
            )
    if ckpt is not None and saved and saved.get("steps") != cfg.steps:
        # resumed to another budget (a finished run extended): config.json says the budget it now
        # trains to, so that the old budget's result.json no longer reads as the run's end
        files.write_json(files.config, {**saved, "steps": cfg.steps})
    if ckpt is None or not saved:
        files.write_json(
            files.config,
            {
                **cfg.to_dict(),
                "dataset_size": dataset_size,
                "dataset_metadata": _dataset_metadata(replay_buffer),
                "loss_settings": settings,
                "code_version": code_version(),
            },
        )
    logger = _make_logger(cfg, files, logger_state)

    def checkpoint() -> None:
        files.save_checkpoint(
            {
                "step": step,
                "config": cfg.to_dict(),
                "loss": agent.loss.state_dict(),
                "optimizers": {n: o.state_dict() for n, o in agent.optimizers.items()},
                "updater": agent.updater.state_dict(),
                "rng": torch.get_rng_state(),
                "cuda_rng": torch.cuda.get_rng_state(cfg.device) if torch.device(cfg.device).type == "cuda" else None,
                "sampling": _sampling_state(replay_buffer),
                "evals": evals,
                "logger": None if logger is None else logger.state_dict(),
                "logger_type": cfg.logger,
                "sums": sums,
                "terms": terms,
                "count": count,
                "interval_s": interval_s + time.perf_counter() - tic,
                "duq": None if duq is None else {"state": duq.state_dict(), "summary": duq_fit},
                "preprocess": preprocess,
            }
        )

    def evaluate_here() -> None:  # the evaluation row of ``step``, then a checkpoint and the rows
        nonlocal sums, terms, count, interval_s, tic
        train_time = interval_s + time.perf_counter() - tic
        returns = evaluate(
            agent.policy,
            env,
            episodes=cfg.eval_episodes,
            max_steps=cfg.eval_max_steps,
            # by the step's evaluation slot (the k-th multiple of eval_interval, or the one a last
            # step between multiples ends): what the k-th row of a fresh run always had, and a run
            # extended from a budget between multiples keeps every later row's episodes
            seed=cfg.seed + 1000 * -(-step // cfg.eval_interval),
        )
        scores = normalized_score(cfg.env, returns)
        row = {
            "step": step,
            "epoch": step * cfg.batch_size / dataset_size,
            "return_mean": float(torch.tensor(returns).mean()),
            "return_std": float(torch.tensor(returns).std(unbiased=False)),
            "score_mean": float(scores.mean()),
            "score_std": float(scores.std(unbiased=False)),
            "returns": returns,
            "updates_per_s": count / train_time,
            # what the speed was measured on: the CPU, its torch threads, the device trained on
            "cpu": cpu,
            "threads": torch.get_num_threads(),
            "device": torch.device(cfg.device).type,
            **{k: float(v) / terms[k] for k, v in sums.items()},
        }
        evals.append(row)
        if not other_data:
            _compare_with_previous(files, row)
        sums, terms, count, interval_s, tic = {}, {}, 0, 0.0, time.perf_counter()
        checkpoint()
        files.write_evals(evals)
        if not other_data:
            _restore_earlier_result(files, evals)
        if logger is not None:
            # after the checkpoint: a run resumed from it logs each step at most once (killed
            # between the two, the evaluation's log line is lost; evals.jsonl keeps its row)
            for key, value in row.items():
                if key not in ("step", "returns", *_TIMED_ON_KEYS):
                    logger.log_scalar(key, value, step=step)
        bar.set_postfix(score=f"{row['score_mean']:.1f}", **{k: f"{v:.3g}" for k, v in row.items() if k.startswith("loss_")})

    from tqdm.auto import tqdm

    bar = tqdm(total=cfg.steps, initial=step, disable=not cfg.progress, desc=f"{cfg.algo} {cfg.env}")
    if evals:
        bar.set_postfix(score=f"{evals[-1]['score_mean']:.1f}")
    tic = started = time.perf_counter()
    while step < cfg.steps:
        batch = replay_buffer.sample(cfg.batch_size)
        if prepare is not None:
            # a buffer on a GPU: the statistics go where its batches' states are (a batch's own
            # device is None where its storage was given none)
            where = batch.get("observation").device
            if where != prepare_device:
                prepare, prepare_device = prepare.to(where), where
            batch = prepare(batch)
        update_actor = step % agent.actor_every == 0
        losses = update(batch, update_actor)
        if update_priority is not None:
            update_priority(batch)
        if update_actor:
            agent.updater.step()
        for key, value in losses.items():
            sums[key] = sums[key] + value if key in sums else value
            terms[key] = terms.get(key, 0) + 1
        count += 1
        step += 1
        bar.update(1)
        if step % cfg.eval_interval == 0 or step == cfg.steps:
            evaluate_here()
        elif cfg.checkpoint_interval and step % cfg.checkpoint_interval == 0:
            checkpoint()
    if not evals or evals[-1]["step"] != step:
        # resumed from a checkpoint between evaluations at exactly this run's steps (a budget
        # lowered to it): the loop ran no step, and the final evaluation is still to make
        evaluate_here()
    bar.close()

    last = evals[-1]
    result = {
        "algo": cfg.algo,
        "env": cfg.env,
        "dataset": cfg.dataset,
        "duq": cfg.duq,
        "seed": cfg.seed,
        "n_clusters": cfg.n_clusters if cfg.duq else None,
        "sigmoid_range": list(cfg.sigmoid_range) if cfg.duq else None,
        "weight_on": cfg.weight_on if cfg.duq else None,
        "steps": step,
        "epochs": last["epoch"],
        "final_score": last["score_mean"],
        "final_score_std": last["score_std"],
        "final_return": last["return_mean"],
        "best_score": max(row["score_mean"] for row in evals),
        "n_evals": len(evals),
        "all_finite": all(math.isfinite(v) for row in evals for k, v in row.items() if k.startswith("loss_")),
        "train_wall_s_this_session": time.perf_counter() - started,
        # the loss's learnt coefficients at the end: SAC's and CQL's temperature alpha, CQL's
        # Lagrange multiplier alpha_prime (its penalty's weight; it shrinks while the penalty's
        # gap stays under the threshold); None for losses that learn none
        "final_coefficients": _learnt_coefficients(agent.loss),
        # the run's DUQ fit (state_weight_mean: the share of the reward it keeps)
        "duq_fit": duq_fit,
        # the fitted state standardisation and reward scale (TrainConfig.state_norm, reward_scale)
        "preprocess": {k: v.tolist() if isinstance(v, torch.Tensor) else v for k, v in preprocess.items()} or None,
        "code_version": code_version(),
    }
    previous = files.read_previous()
    if previous:
        redone = {row["step"]: row for row in evals}
        same = [p["step"] in redone and _same_row(p, redone[p["step"]]) for p in previous]
        # a restart without checkpoint: how many of the earlier training's rows it reproduced
        result["previous_evals"] = {"rows": len(previous), "reproduced": sum(same)}
        if other_data:
            result["previous_evals"]["other_data"] = {k: list(v) for k, v in other_data.items()}
    files.write_json(files.result, result)
    if previous and not other_data and all(same):  # re-done and reproduced: the result records it
        files.previous.unlink()
        files.previous_config.unlink(missing_ok=True)
        files.previous_result.unlink(missing_ok=True)
    return result


def _learnt_coefficients(loss) -> dict[str, float] | None:
    """``{"alpha": ..., "alpha_prime": ...}``: the exp of each learnt scalar ``log_*`` parameter of ``loss``."""
    out = {name[len("log_"):]: float(p.detach().exp()) for name, p in loss.named_parameters()
           if name.startswith("log_") and p.numel() == 1}
    return out or None


#: evaluation-row entries that differ between two trainings of the same run (timing, and the
#: machine, torch threads and device it was timed on)
_TIMED_ON_KEYS = ("cpu", "threads", "device")  # (not numbers to log)
_TIMING_KEYS = ("updates_per_s", *_TIMED_ON_KEYS)


def _same_row(a: dict, b: dict) -> bool:
    strip = lambda row: {k: v for k, v in json.loads(json.dumps(row)).items() if k not in _TIMING_KEYS}  # noqa: E731
    return strip(a) == strip(b)


def _keep_to_redo(files: RunFiles, rows: list[dict], config: dict | None) -> Path:
    """Keeps ``rows``, made by ``config``, in ``evals.previous.jsonl`` (and ``config.previous.json``)
    until training re-does them; where earlier rows already wait there,
    :func:`_keep_rows_of_an_earlier_restart` joins or sets them apart. Returns the file that keeps them."""
    if files.previous.exists():  # a restart itself cut off without checkpoint: its rows are kept too
        return _keep_rows_of_an_earlier_restart(files, rows, config)
    if config:  # first: the rows, once there, mark them kept, and a kill between would lose it
        files.write_json(files.previous_config, config)
    files.write_evals(rows, files.previous)
    return files.previous


def _keep_rows_of_an_earlier_restart(files: RunFiles, rows: list[dict], config: dict | None) -> Path:
    """Keeps ``rows``, those of a restart that was itself cut off without its checkpoint, while the
    first training's rows still wait in ``evals.previous.jsonl``.

    Where ``rows`` reproduce the waiting rows at every step both have, they are one training: the
    rows beyond the waiting ones join them. Otherwise they are another training's (other data,
    code or machine) and go, with ``config``, to the first free ``evals.previous.N.jsonl`` and
    ``config.previous.N.json``, which no later training is compared with. No row is dropped.
    Returns the file that keeps them.
    """
    previous = {row["step"]: row for row in files.read_previous()}
    shared = [row for row in rows if row["step"] in previous]
    if shared and all(_same_row(previous[row["step"]], row) for row in shared):
        beyond = [row for row in rows if row["step"] not in previous]
        if beyond:
            files.write_evals(sorted([*previous.values(), *beyond], key=lambda row: row["step"]), files.previous)
        return files.previous
    kept = _keep_apart(files, rows, config)
    import warnings

    warnings.warn(
        f"{files.dir}: an earlier restart without checkpoint, cut off at step {rows[-1]['step']}, did not "
        f"reproduce the rows in {files.previous.name}: its {len(rows)} rows are kept in {kept.name}, "
        "and this training is compared with the first training's only.",
        RuntimeWarning,
        stacklevel=3,
    )
    return kept


def _keep_apart(files: RunFiles, rows: list[dict], config: dict | None) -> Path:
    """Writes another training's ``rows`` (and ``config``) to the first free ``evals.previous.N.jsonl``
    (and ``config.previous.N.json``), which no later training is compared with; returns the file.

    Rows already kept so (a run killed after keeping them, before it rewrote the file they came
    from, keeps them again when resumed) stay in their file, not copied to a second one.
    """
    n, as_read = 1, json.loads(json.dumps(rows))  # the rows as a file gives them back
    while (kept := files.dir / f"evals.previous.{n}.jsonl").exists():
        if files._read_rows(kept) == as_read:
            break
        n += 1
    else:
        files.write_evals(rows, kept)
    config_path = files.dir / f"config.previous.{n}.json"
    if config and not config_path.exists():
        files.write_json(config_path, config)
    return kept


def _keep_rows_the_checkpoint_lacks(files: RunFiles, evals: list[dict], config: dict | None) -> None:
    """Keeps the rows of ``evals.jsonl`` that the checkpoint a run resumes from does not hold
    (``evals``), before ``evals.jsonl`` is rewritten from the checkpoint.

    A checkpoint older than its run's rows (restored from a backup; rows pulled from a machine
    that trained the run further) lacks the rows beyond its step. Where the file agrees with the
    checkpoint at every step both have, those rows are this training's: they go to
    ``evals.previous.jsonl`` and are compared as they are re-done, as a restart's are. Otherwise
    the file is another training's and goes whole to ``evals.previous.N.jsonl``. No row is dropped.
    """
    import warnings

    held = {row["step"]: row for row in evals}
    on_disk = files.read_evals()
    same = all(_same_row(held[row["step"]], row) for row in on_disk if row["step"] in held)
    lacking = [row for row in on_disk if row["step"] not in held] if same else on_disk
    if not lacking:
        return
    kept = _keep_to_redo(files, lacking, config) if same else _keep_apart(files, on_disk, config)
    steps = ", ".join(str(row["step"]) for row in lacking)
    warnings.warn(
        f"{files.dir}: {files.evals.name} holds rows its checkpoint (step {max(held, default=0)}) does not "
        + (f"(steps {steps}): an older checkpoint of this training; they are kept in {kept.name} and "
           "compared as they are re-done." if same else
           f"(it disagrees with the checkpoint's rows): another training's, kept in {kept.name}.")
        + f" {files.evals.name} restarts from the checkpoint's rows.",
        RuntimeWarning,
        stacklevel=3,
    )


def _compare_with_previous(files: RunFiles, row: dict) -> None:
    previous = {p["step"]: p for p in files.read_previous()}
    before = previous.get(row["step"])
    if before is not None and not _same_row(before, row):
        import warnings

        warnings.warn(
            f"{files.dir}: the evaluation re-done at step {row['step']} after a restart without checkpoint "
            f"differs from the earlier training's (score {before.get('score_mean')!r} then, "
            f"{row['score_mean']!r} now): the two trainings differ (other code, compare the code_version "
            f"of {files.previous_config.name} with config.json's, or another torch build, BLAS or thread "
            f"count?). The earlier rows stay in {files.previous.name}.",
            RuntimeWarning,
            stacklevel=2,
        )


def _first_free(folder: Path, stem: str, suffix: str = "") -> Path:
    """The first of ``stem + suffix``, ``stem.1 + suffix``, ... in ``folder`` that does not exist."""
    return next(path for i in itertools.count() if not (path := folder / f"{stem}{f'.{i}' if i else ''}{suffix}").exists())


def _keep_earlier_logs(files: RunFiles) -> Path | None:
    """Moves an earlier training's ``logs/`` (a run started again from step 0, without its
    checkpoint) to the first free ``logs.previous``, ``logs.previous.1``, ...: TorchRL's CSV logger
    appends, and the two trainings' lines would share the files, at the same steps. Returns where
    they went (None: no earlier logs)."""
    logs = files.dir / "logs"
    if not logs.is_dir() or not any(logs.iterdir()):
        return None
    kept = _first_free(files.dir, "logs.previous")
    logs.rename(kept)
    return kept


def _keep_earlier_result(files: RunFiles) -> Path | None:
    """Moves an earlier training's ``result.json`` (a run started again from step 0, without its
    checkpoint: its result was at a smaller budget, or its row was lost) to the first free
    ``result.previous.json``, ``result.previous.1.json``, ...: beside this training's rows it
    would read as their result once they reach its step. Returns where it went (None: none)."""
    if not files.result.exists():
        return None
    kept = _first_free(files.dir, "result.previous", ".json")
    files.result.rename(kept)
    return kept


def _restore_earlier_result(files: RunFiles, evals: list[dict]) -> None:
    """Puts ``result.previous.json`` back as ``result.json`` once this training has reproduced the
    earlier training's rows to that result's step, its own row there among them: a run extended
    from step 0 past a smaller budget (a copy without its checkpoint) is finished at that budget
    again, as one resumed from its checkpoint is (a sweep of that budget failed it: a checkpoint
    beyond its steps). A result without its row, or not made from those rows, stays aside."""
    if files.result.exists() or not files.previous_result.exists():
        return
    try:
        earlier = files._read_json(files.previous_result)
    except RunFileError:
        return  # left aside as it is: this training's own result.json will be written
    steps = earlier.get("steps") if isinstance(earlier, dict) else None
    if not isinstance(steps, int):
        return
    rows = [p for p in files.read_previous() if p["step"] <= steps]
    redone = {row["step"]: row for row in evals}
    if not rows or rows[-1]["step"] != steps or not all(p["step"] in redone and _same_row(p, redone[p["step"]]) for p in rows):
        return
    if (earlier.get("final_score"), earlier.get("final_return"), earlier.get("best_score")) != (
            rows[-1]["score_mean"], rows[-1]["return_mean"], max(p["score_mean"] for p in rows)):
        return  # another training's result, set aside beside these rows
    files.previous_result.rename(files.result)


def _make_logger(cfg: TrainConfig, files: RunFiles, state: dict | None):
    if not cfg.logger:
        return None
    from torchrl.record.loggers import get_logger

    if state is not None and state.get("log_dir") is not None:
        # TorchRL's state holds the absolute directory it logged to, and a resumed logger writes
        # there: a run directory moved since (copied to another checkout or machine with its
        # checkpoint) logs into its own directory, not back into where it was
        state = {**state, "log_dir": os.path.abspath(files.dir)}
    return get_logger(cfg.logger, logger_name=str(files.dir), experiment_name="logs", state_dict=state)
