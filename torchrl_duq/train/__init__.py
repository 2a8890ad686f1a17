"""Offline training of CQL, BCQ, SAC, IQL and TD3+BC with or without DUQ."""
from __future__ import annotations

from typing import TYPE_CHECKING

from torchrl_duq._lazy import lazy_exports

# imported on first use (torchrl_duq/_lazy.py): `torchrl-duq train --help` and `sweep --help`
# need only the config
_EXPORTS = {
    **dict.fromkeys(["ALGOS", "ConfigMismatchError", "TrainConfig"], "torchrl_duq.train.config"),
    **dict.fromkeys(["Agent", "make_agent"], "torchrl_duq.train.factories"),
    **dict.fromkeys(
        ["DatasetMismatchError", "RunFileError", "RunFiles", "RunLockedError", "check_dataset", "evaluate",
         "make_update", "train"],
        "torchrl_duq.train.loop",
    ),
}
__all__ = [
    "ALGOS",
    "Agent",
    "ConfigMismatchError",
    "DatasetMismatchError",
    "RunFileError",
    "RunFiles",
    "RunLockedError",
    "TrainConfig",
    "check_dataset",
    "evaluate",
    "make_agent",
    "make_update",
    "train",
]

if TYPE_CHECKING:  # what type checkers and IDEs read
    from torchrl_duq.train.config import ALGOS, ConfigMismatchError, TrainConfig
    from torchrl_duq.train.factories import Agent, make_agent
    from torchrl_duq.train.loop import (
        DatasetMismatchError,
        RunFileError,
        RunFiles,
        RunLockedError,
        check_dataset,
        evaluate,
        make_update,
        train,
    )

if not TYPE_CHECKING:  # type checkers read the imports above, and flag a name that is not there
    __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
