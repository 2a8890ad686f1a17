"""The configuration of one training run."""
from __future__ import annotations

import dataclasses
import json
import numbers
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchrl_duq._argtypes import is_bool_array, scalar_bool
from torchrl_duq.envs import ENVS, env_info

__all__ = ["ALGOS", "ConfigMismatchError", "TrainConfig"]

#: algorithm -> (actor learning rate, critic learning rate), Section 5.2 of the
#: paper for CQL, BCQ and SAC; the IQL and TD3+BC papers' own values for the other two.
ALGOS: dict[str, tuple[float, float]] = {
    "cql": (1e-4, 3e-4),
    "bcq": (1e-3, 1e-3),
    "sac": (3e-4, 3e-4),
    "iql": (3e-4, 3e-4),
    "td3bc": (3e-4, 3e-4),
}


def yaml_number(value: Any) -> Any:
    """``value`` as a float if it is a string that spells one, else unchanged; a dict's values
    and a list's items read so too.

    YAML 1.1 (PyYAML) reads ``1e-4`` as a string: it needs a dot (``1.0e-4``) to be a float.

    Examples:
        >>> yaml_number("1e-4"), yaml_number("cql"), yaml_number(3), yaml_number({"min_q_weight": "5e-1"})
        (0.0001, 'cql', 3, {'min_q_weight': 0.5})
    """
    if isinstance(value, dict):  # a grid's loss_kwargs, matched or selected as the config reads them
        return {k: yaml_number(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(yaml_number(v) for v in value)
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            pass
    return value


class ConfigMismatchError(ValueError):
    """Raised when a run directory holds a run of a different configuration.

    Examples:
        >>> a, b = TrainConfig(seed=0), TrainConfig(seed=0, gamma=0.9)
        >>> try:
        ...     b.check_same_run(a.to_dict(), "runs/x")
        ... except ConfigMismatchError as err:
        ...     print(type(err).__name__, "gamma" in str(err))
        ConfigMismatchError True
    """


#: the fields whose one value is a sequence (JSON's and YAML's lists are read as tuples; a grid
#: lists lists of them)
SEQUENCE_FIELDS = ("sigmoid_range", "hidden", "vae_hidden")

#: TorchRL's logger types (torchrl.record.loggers.get_logger), "" for none
LOGGERS = frozenset({"", "csv", "tensorboard", "wandb", "mlflow", "trackio"})
#: the loggers whose state a resumed run can continue (get_logger's state_dict)
RESUMABLE_LOGGERS = frozenset({"csv", "tensorboard", "wandb"})


@dataclass
class TrainConfig:
    """Everything that defines one offline training run; saved as ``config.json`` beside its results.

    Examples:
        >>> cfg = TrainConfig(algo="bcq", dataset="walker2d-medium", duq=True)
        >>> cfg.validate().env, cfg.lr()
        ('walker2d', (0.001, 0.001))
        >>> str(cfg.run_dir())
        'runs/walker2d/bcq-duq/seed0'
    """

    # Algorithm: one of "cql", "bcq", "sac" (plain SAC trained offline), "iql", "td3bc".
    algo: str = "cql"
    # Dataset name for torchrl_duq.data.load_dataset ("hopper-medium") or a file path;
    # ignored when train() is given a replay buffer (then it only names the run).
    dataset: str | os.PathLike = "hopper-medium"
    # Evaluation domain ("hopper", "halfcheetah", "walker2d", "ant"); None: from the dataset name.
    env: str | None = None
    # Reshape the reward with a DUQTransform fitted on the dataset (False: the original reward).
    duq: bool = False
    # DUQ: number of k-means clusters (Table 2 of the paper: 512 to 4096).
    n_clusters: int = 1024
    # DUQ: input range of the sigmoid that turns cluster counts into weights.
    sigmoid_range: tuple[float, float] = (-10.0, 25.0)
    # DUQ: whose weight a transition gets: "next", its next state s' (the paper's Eq. 7), or
    # "current", its state s (the paper's Algorithm 2 and Section 4.3).
    weight_on: str = "next"
    # Seed of networks, sampling, DUQ's k-means and evaluation episodes.
    seed: int = 0
    # Total gradient steps (one step = one sampled batch and one update of every network).
    steps: int = 1_000_000
    # Transitions per gradient step (256 in all of the paper's runs).
    batch_size: int = 256
    # Actor learning rate; None: the paper's value for the algorithm (see ALGOS).
    actor_lr: float | None = None
    # Critic (Q, value, VAE) learning rate; None: the paper's value for the algorithm.
    critic_lr: float | None = None
    # Discount factor.
    gamma: float = 0.99
    # Polyak factor of the target networks (SoftUpdate's tau).
    tau: float = 0.005
    # Hidden sizes of actor, Q and value networks (256x256: d3rlpy's default encoder).
    hidden: tuple[int, ...] = (256, 256)
    # Hidden sizes of BCQ's VAE (256x256: d3rlpy's default encoder; 750x750 in Fujimoto's code).
    vae_hidden: tuple[int, ...] = (256, 256)
    # Extra keyword arguments of the algorithm's loss, over the factory defaults
    # (e.g. {"min_q_weight": 5.0} for CQL: TorchRL's weight is per Q network and summed over the
    # two, so 5.0 is d3rlpy's conservative_weight 10 (see make_cql); {"phi": 0.1} for BCQ,
    # {"expectile": 0.9} for IQL). YAML's 1e-4 (a string to it) is read as a number here too.
    loss_kwargs: dict[str, Any] = field(default_factory=dict)
    # Standardise states with the dataset's mean and std + 1e-3, in the sampled batches and in the
    # evaluation env (TD3+BC's preprocessing). None: as the algorithm's paper does (TD3+BC only).
    state_norm: bool | None = None
    # Scale rewards by 1000 / (largest - smallest episode return of the dataset, after DUQ's
    # shaping), IQL's preprocessing on MuJoCo. None: as the algorithm's paper does (IQL only).
    reward_scale: bool | None = None
    # Which reward a DUQ run's reward scale is fitted on: "shaped" (the reward it trains on, as on a
    # shaped dataset) or "original" (the dataset's own, the scale its original-reward run uses:
    # a control that keeps DUQ from changing the scale, and with it IQL's effective temperature).
    reward_scale_on: str = "shaped"
    # Gradient steps between evaluations (each one is also a checkpoint).
    eval_interval: int = 10_000
    # Gradient steps between the checkpoints taken between evaluations (0: at evaluations only).
    # A killed run loses at most this many steps; at CQL's few updates/s on a CPU an
    # evaluation interval is tens of minutes.
    checkpoint_interval: int = 1_000
    # Episodes per evaluation (10 in the paper).
    eval_episodes: int = 10
    # Step limit of an evaluation episode (1000 as in D4RL's MuJoCo tasks).
    eval_max_steps: int = 1000
    # Root folder of run directories: <out_dir>/<env>/<algo>-<duq|duq-current|original>/seed<seed>.
    out_dir: str | os.PathLike = "runs"
    # Continue from the run directory's checkpoint when there is one (False: error if one exists).
    resume: bool = True
    # TorchRL logger: "csv", "tensorboard", "wandb", "mlflow", "trackio" or "" for none (a
    # resumed run continues its csv, tensorboard or wandb log; the others start a new one).
    logger: str = "csv"
    # CPU speed-ups that keep the arithmetic: fused Adam, a loop over the Q networks
    # instead of vmap, in-place ReLU (measured in benchmarks/bench_train.py).
    fast_kernels: bool = True
    # Run the losses' forward under CPU bfloat16 autocast (AMX matmuls): 2.4-2.7x for CQL and BCQ, but
    # the losses move (up to 9.5% for BCQ over 20 updates; bf16 rounding), so off by default
    # (benchmarks/README.md, bench_train.py).
    bf16: bool = False
    # Where the networks train and the evaluation env steps: "cpu" or a CUDA device ("cuda",
    # "cuda:1"). Batches are sampled on the buffer's device (CPU) and moved; the DUQ fit stays
    # on the CPU. A run may resume on another device; its numbers are then not bit-identical
    # to an uninterrupted run's.
    device: str = "cpu"
    # CPU threads for torch (None or 0: torch's default, one per core). 1 by default: these
    # 256-wide networks gain little from intra-op threads, and with the cores shared
    # (other jobs, a sweep's parallel runs) TorchRL's plain loop at 2 threads ran 12-16x slower
    # than ours at 1 here (benchmarks/README.md, train_plain_threads2.txt).
    num_threads: int | None = 1
    # Show a progress bar with the running score.
    progress: bool = True

    #: fields that may change between a run and its resumption
    RESUMABLE_FIELDS = frozenset(
        {"steps", "resume", "logger", "num_threads", "progress", "out_dir", "checkpoint_interval", "device"}
    )
    #: fields only some algorithms read: another algorithm's run is the same run whatever they hold
    ALGO_FIELDS = {"vae_hidden": frozenset({"bcq"})}
    #: fields only DUQ runs read: a run of the original reward is the same run whatever they hold
    DUQ_FIELDS = frozenset({"n_clusters", "sigmoid_range", "weight_on", "reward_scale_on"})
    #: the algorithms whose paper prescribes each preprocessing: what ``None`` stands for
    PAPER_PREPROCESSING = {"state_norm": frozenset({"td3bc"}), "reward_scale": frozenset({"iql"})}

    def uses(self, preprocessing: str) -> bool:
        """Whether the run applies ``preprocessing`` (``"state_norm"`` or ``"reward_scale"``),
        its field or, when that is ``None``, the algorithm's paper deciding.

        Examples:
            >>> TrainConfig(algo="td3bc").uses("state_norm"), TrainConfig(algo="cql").uses("state_norm")
            (True, False)
        """
        return _resolved({"algo": self.algo, preprocessing: getattr(self, preprocessing)})[preprocessing]

    def validate(self) -> TrainConfig:
        """Checks types, names and values; returns a copy with ``env`` filled in.

        Examples:
            >>> TrainConfig(duq="false").validate()
            Traceback (most recent call last):
            ...
            ValueError: TrainConfig.duq must be True or False, got 'false' (type str): ...
        """
        if self.logger is None:  # TorchRL's get_logger reads None as no logger, as ""
            self = dataclasses.replace(self, logger="")
        self = dataclasses.replace(self, **_typed(self))
        if self.algo not in ALGOS:
            raise ValueError(f"Unknown algorithm {self.algo!r}. Known algorithms: {sorted(ALGOS)}.")
        env = env_info(self.env).name if self.env is not None else self._dataset_env()
        if self.weight_on not in ("next", "current"):
            raise ValueError(f"weight_on must be 'next' or 'current', got {self.weight_on!r}.")
        from torchrl_duq.functional import _check_range

        low, high = _check_range(self.sigmoid_range)  # finite, low < high: DUQTransform's rule, before any data load
        if self.reward_scale_on not in ("shaped", "original"):
            raise ValueError(f"reward_scale_on must be 'shaped' or 'original', got {self.reward_scale_on!r}.")
        if self.duq and self.reward_scale_on == "original" and not self.uses("reward_scale"):
            raise ValueError(
                f"reward_scale_on='original' sets the reward scale of a run that scales its reward, but this "
                f"{self.algo} run does not (IQL does by default; --reward-scale turns it on): drop it, or "
                "pass reward_scale=True."
            )
        for name in ("steps", "batch_size", "eval_interval", "eval_episodes", "eval_max_steps", "n_clusters"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TrainConfig.{name} must be positive, got {getattr(self, name)}.")
        for name in ("actor_lr", "critic_lr"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"TrainConfig.{name} must be positive (or None: the algorithm's default), got {value}.")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"TrainConfig.tau (the target networks' Polyak factor) must be in (0, 1], got {self.tau}.")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"TrainConfig.gamma (the discount) must be in [0, 1], got {self.gamma}.")
        for name in ("hidden", "vae_hidden"):
            sizes = getattr(self, name)
            if isinstance(sizes, (str, bytes)) or not all(isinstance(n, int) and n > 0 for n in sizes):
                raise ValueError(f"TrainConfig.{name} must be positive layer widths, e.g. (256, 256); got {sizes!r}.")
        if not isinstance(self.loss_kwargs, dict):
            raise ValueError(
                f"TrainConfig.loss_kwargs must be a mapping of the loss's keyword arguments, e.g. "
                f"{{\"min_q_weight\": 5.0}}; got {self.loss_kwargs!r}."
            )
        for name in ("state_norm", "reward_scale"):
            if getattr(self, name) not in (None, True, False):
                raise ValueError(
                    f"TrainConfig.{name} must be True, False or None (the algorithm's paper decides), "
                    f"got {getattr(self, name)!r}."
                )
        if self.logger not in LOGGERS:
            raise ValueError(f"TrainConfig.logger must be one of {sorted(LOGGERS)} ('' for none), got {self.logger!r}.")
        _check_device(self.device)
        if self.checkpoint_interval < 0:
            raise ValueError(
                f"TrainConfig.checkpoint_interval must be >= 0 (0: at evaluations only), got {self.checkpoint_interval}."
            )
        if self.seed < 0:  # as the command line's --seed: a grid's -1 trained into seed-1/
            raise ValueError(f"TrainConfig.seed must be >= 0, got {self.seed}.")
        return dataclasses.replace(
            self,
            env=env,
            dataset=os.fspath(self.dataset),
            out_dir=os.fspath(self.out_dir),
            sigmoid_range=(float(low), float(high)),
            hidden=tuple(self.hidden),
            vae_hidden=tuple(self.vae_hidden),
        )

    def _dataset_env(self) -> str:
        # the domain of the dataset: the one its file records (ours and Minari's files do), else
        # the one its name says (D4RL's own files record none)
        path = Path(str(self.dataset))
        try:
            named, named_error = env_info(path.name.split(".")[0]).name, None
        except ValueError as err:
            named, named_error = None, err
        recorded = None
        if path.is_file() or (path / "data" / "main_data.hdf5").is_file():  # a D4RL file, a Minari folder
            from torchrl_duq.data.loaders import recorded_env

            try:
                recorded = recorded_env(path)
            except (OSError, ValueError, KeyError, TypeError):  # one it cannot read: the load names why
                recorded = None
        if recorded is not None and named is not None and recorded != named:
            raise ValueError(
                f"The dataset file {str(self.dataset)!r} is named after {named} but records its environment as "
                f"{recorded}: give env={recorded!r} (--env {recorded}) to train on it as the data of the "
                "environment it records, or check that it is the file meant."
            )
        if recorded is not None or named is not None:
            return recorded or named
        if not path.suffix:
            raise named_error
        if not path.exists():
            raise FileNotFoundError(
                f"No dataset file at {str(self.dataset)!r} (from {os.getcwd()}), and its name does not say its "
                f"domain either ({named_error}): check the path."
            )
        raise ValueError(  # a file that neither its name nor its metadata says the domain of
            f"The dataset file {str(self.dataset)!r} is not named after a domain and records none "
            f"({named_error}); give the evaluation domain: env='hopper' (--env hopper), or one of {sorted(ENVS)}."
        )

    def lr(self) -> tuple[float, float]:
        """``(actor_lr, critic_lr)`` with the paper's defaults filled in."""
        rates = _resolved({"algo": self.algo, "actor_lr": self.actor_lr, "critic_lr": self.critic_lr})
        return rates["actor_lr"], rates["critic_lr"]

    def run_dir(self) -> Path:
        """The run's directory, ``<out_dir>/<env>/<algo>-<duq|duq-current|original>/seed<seed>``.

        ``duq-current``: DUQ weighing by the current state (``weight_on="current"``); a
        ``-scale-original`` suffix: its reward scale fitted on the original reward
        (``reward_scale_on="original"``).
        """
        env = env_info(self.env).name if self.env is not None else self._dataset_env()
        reward = ("duq" if self.weight_on == "next" else "duq-current") if self.duq else "original"
        if self.duq and self.reward_scale_on == "original":
            reward += "-scale-original"
        return Path(self.out_dir) / env / f"{self.algo}-{reward}" / f"seed{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"Unknown TrainConfig fields {sorted(unknown)}.")
        data = dict(data)
        for f in dataclasses.fields(cls):
            value = data.get(f.name)
            if isinstance(value, str) and "float" in str(f.type):
                data[f.name] = yaml_number(value)
                if isinstance(data[f.name], str):
                    raise ValueError(f"TrainConfig.{f.name} must be a number, got {value!r}.")
            elif f.type in ("int", "int | None") and f.name in data:
                data[f.name] = _whole_number(value)
        if isinstance(data.get("loss_kwargs"), dict):  # a grid's {"alpha": 1e-4} too
            data["loss_kwargs"] = yaml_number(data["loss_kwargs"])
        for key in SEQUENCE_FIELDS:
            if isinstance(data.get(key), (list, tuple)):  # JSON's lists; anything else validate() names
                data[key] = tuple(_whole_number(v) if key != "sigmoid_range" else v for v in data[key])
        return cls(**data)

    @classmethod
    def with_defaults(cls, saved: dict[str, Any]) -> dict[str, Any]:
        """A saved config (``config.json``) with the fields added since it was written at their defaults.

        A field added to TrainConfig must therefore default to what runs did before it existed.

        Examples:
            >>> TrainConfig.with_defaults({"algo": "cql"})["weight_on"]
            'next'
        """
        return {**cls().to_dict(), **saved}

    def differences(self, other: dict[str, Any], *, resumable: bool = False) -> dict[str, tuple]:
        """``{field: (other's, mine)}`` for the fields that make ``other`` another run.

        Fields the run does not read are left out (another algorithm's ``vae_hidden``,
        the DUQ fields of two runs of the original reward), and so are
        :attr:`RESUMABLE_FIELDS` unless ``resumable``.

        Examples:
            >>> a = TrainConfig(algo="sac", n_clusters=256)
            >>> a.differences(TrainConfig(algo="sac", n_clusters=4096, seed=1).to_dict())
            {'seed': (1, 0)}
        """
        # None and the value it stands for are the same run
        mine = _resolved(self.to_dict())
        other = _resolved(self.with_defaults(other))
        duq = self.duq or bool(other.get("duq"))  # a DUQ field differs if either run reads it
        return {
            k: (other.get(k), mine[k])
            for k in mine
            if (resumable or k not in self.RESUMABLE_FIELDS)
            and self.reads(self.algo, duq, k)
            and other.get(k) != mine[k]
        }

    @classmethod
    def reads(cls, algo: str, duq: bool, name: str) -> bool:
        """Whether a run of ``algo`` (of DUQ's reward or not) reads the field ``name``: not another
        algorithm's (:attr:`ALGO_FIELDS`), nor a DUQ field (:attr:`DUQ_FIELDS`) of the original reward.

        Examples:
            >>> TrainConfig.reads("sac", False, "vae_hidden"), TrainConfig.reads("bcq", False, "n_clusters")
            (False, False)
            >>> TrainConfig.reads("bcq", True, "vae_hidden"), TrainConfig.reads("bcq", True, "n_clusters")
            (True, True)
        """
        return algo in cls.ALGO_FIELDS.get(name, (algo,)) and (duq or name not in cls.DUQ_FIELDS)

    def check_same_run(self, saved: dict[str, Any], where: str | Path) -> None:
        """Raises :class:`ConfigMismatchError` if ``saved`` is another run's configuration.

        A field missing from ``saved`` (added to TrainConfig after that run started) is
        read as its default: the run ran with what the default now names.
        """
        diff = self.differences(saved)
        if diff:
            lines = ", ".join(f"{k}: saved {a!r} vs now {b!r}" for k, (a, b) in sorted(diff.items()))
            raise ConfigMismatchError(
                f"{where} holds a run of a different configuration ({lines}). "
                f"Use another out_dir or delete that run directory."
            )


def _whole_number(value: Any) -> Any:
    # a file's 5e4 (a string to YAML 1.1) or 50000.0 (JSON) for an int field: 50000; anything
    # else unchanged, for validate() to name
    number = yaml_number(value)
    if isinstance(number, float) and number.is_integer():
        return int(number)
    return value


class _WrongType(Exception):
    pass


def _is_bool(value: Any) -> bool:
    return isinstance(value, bool) or is_bool_array(value)  # numpy's and torch's too


def _as_bool(value: Any) -> bool:
    # strict: no 0 / 1, since the value is saved to config.json as a boolean
    flag = scalar_bool(value)
    if flag is None:
        raise _WrongType
    return flag


def _as_int(value: Any) -> int:
    # numpy's integers too (a seed from np.arange): saved as Python ints in config.json
    if isinstance(value, numbers.Integral) and not _is_bool(value):
        return int(value)
    raise _WrongType


def _as_number(value: Any) -> int | float:
    if isinstance(value, numbers.Integral) and not _is_bool(value):
        return int(value)
    if isinstance(value, numbers.Real) and not _is_bool(value):
        return float(value)
    raise _WrongType


def _as_pair(value: Any) -> tuple[float, float]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise _WrongType
    return tuple(float(_as_number(v)) for v in value)


def _as_widths(value: Any) -> Any:
    # layer widths as a tuple of ints where they are integers (a numpy array's too); anything
    # else as it is, for validate()'s own check to name
    try:
        return tuple(_as_int(v) for v in value) if not isinstance(value, (str, bytes)) else value
    except (_WrongType, TypeError):
        return value


def _or_none(convert):
    return lambda value: None if value is None else convert(value)


def _as_instance(*types):
    def convert(value):
        if isinstance(value, types):
            return value
        raise _WrongType

    return convert


#: annotation -> (conversion, which raises _WrongType for a wrong value; what the error says a value must be)
_TYPES: dict[str, tuple[Any, str | None]] = {
    "str": (_as_instance(str), "a string"),
    "str | os.PathLike": (_as_instance(str, os.PathLike), "a string or a path"),
    "str | None": (_or_none(_as_instance(str)), "a string or None"),
    "bool": (_as_bool, "True or False"),
    "bool | None": (_or_none(_as_bool), "True, False or None"),
    "int": (_as_int, "an integer"),
    "int | None": (_or_none(_as_int), "an integer or None"),
    "float": (_as_number, "a number"),
    "float | None": (_or_none(_as_number), "a number or None"),
    "tuple[float, float]": (_as_pair, "a pair of numbers (low, high), e.g. (-10.0, 25.0)"),
    "tuple[int, ...]": (_as_widths, None),  # validate() names bad widths itself
    "dict[str, Any]": (lambda value: value, None),  # and a loss_kwargs that is not a mapping
}


def _typed(config: TrainConfig) -> dict[str, Any]:
    """Each field's value as its annotation's type (numpy's scalars as Python's), checked, so that
    duq="false" (a true string) or seed=1.5 is refused before a run writes anything, and "5e4" is
    named rather than failing a comparison."""
    out = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        convert, kind = _TYPES[f.type]  # (a KeyError here: a new field's annotation wants an entry)
        try:
            out[f.name] = convert(value)
            continue
        except _WrongType:
            pass
        hint = ""
        if isinstance(value, str) and kind.startswith("True"):
            hint = " pass the boolean itself (true or false unquoted in YAML; --duq or --no-duq on the command line)."
        elif isinstance(value, float) and value.is_integer() and kind.startswith("an integer"):
            hint = f" write {int(value)} (from a grid or JSON file, {value!r} is read as {int(value)})."
        elif isinstance(value, str) and not isinstance(
            _whole_number(value) if kind.startswith("an integer") else yaml_number(value), str
        ):
            hint = f" pass the number itself, unquoted (from a grid or JSON file, {value!r} is read as a number)."
        elif is_bool_array(value) and kind.startswith("True"):
            hint = (" a meta tensor holds no value: pass True or False." if getattr(value, "is_meta", False)
                    else " pass one boolean, not an array of them.")
        elif _is_bool(value):
            hint = " a boolean is not a number here."
        raise ValueError(
            f"TrainConfig.{f.name} must be {kind}, got {value!r} (type {type(value).__name__}):{hint or ' fix the value.'}"
        )
    return out


def _resolved(config: dict[str, Any]) -> dict[str, Any]:
    # the fields whose None stands for the algorithm's paper (the preprocessing, the learning
    # rates) with None replaced by what that paper does
    out = dict(config)
    for name, algos in TrainConfig.PAPER_PREPROCESSING.items():
        if out.get(name) is None:
            out[name] = out.get("algo") in algos
    for name, paper in zip(("actor_lr", "critic_lr"), ALGOS.get(out.get("algo"), (None, None))):
        if out.get(name) is None:
            out[name] = paper
    return out


def _check_device(device: str) -> None:
    import torch

    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"TrainConfig.device must be 'cpu' or a CUDA device such as 'cuda:0', got {device!r} ({err}).") from None
    if parsed.type not in ("cpu", "cuda"):
        raise ValueError(f"TrainConfig.device must be 'cpu' or a CUDA device such as 'cuda:0', got {device!r}.")


#: the package each TorchRL logger imports (torchrl.record.loggers), named by its error
_LOGGER_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow", "trackio": "trackio"}


def check_logger_available(logger: str) -> None:
    """Raises if ``logger`` needs a package that is not installed (checked before a run writes
    anything: TorchRL's logger imported it after the run's folder was made, and failed there)."""
    import importlib.util

    package = _LOGGER_PACKAGES.get(logger)
    if package is not None and importlib.util.find_spec(package) is None:
        raise ValueError(
            f"TrainConfig.logger={logger!r} needs the {package!r} package, which is not installed: "
            f"`pip install {package}`, or log with logger='csv' (or '' for none)."
        )


def check_device_available(device: str) -> None:
    """Raises if ``device`` is a CUDA device this torch build cannot use (checked when a run
    trains, not when a grid is read: a CPU machine may plan, list and report GPU runs)."""
    import torch

    if torch.device(device).type == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            f"TrainConfig.device={device!r} but this torch build sees no CUDA device "
            f"(torch {torch.__version__}, torch.cuda.is_available() is False): install a CUDA build of "
            "torch on a GPU machine, or train with device='cpu'."
        )
