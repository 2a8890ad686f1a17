"""Offline datasets: behaviour policies, generation, loading (ours, D4RL HDF5, Minari) and coverage plots.

Examples:
    >>> from torchrl_duq.data import MEDIUM_BANDS, dataset_paths
    >>> MEDIUM_BANDS["hopper"]
    (35.0, 55.0)
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from torchrl_duq._lazy import lazy_exports

# imported on first use (torchrl_duq/_lazy.py): `torchrl-duq dataset --help` needs none of them
_EXPORTS = {
    **dict.fromkeys(
        ["MEDIUM_BANDS", "BehaviourConfig", "load_policy", "make_actor", "policy_path", "train_behaviour_policy"],
        "torchrl_duq.data.behaviour",
    ),
    **dict.fromkeys(["DatasetError", "read_d4rl", "read_minari", "write_d4rl", "write_minari"], "torchrl_duq.data.formats"),
    **dict.fromkeys(["dataset_paths", "default_root", "make_dataset", "rollout"], "torchrl_duq.data.generate"),
    **dict.fromkeys(["dataset_info", "load_dataset", "load_transitions", "small_dataset"], "torchrl_duq.data.loaders"),
}
__all__ = [
    "BehaviourConfig",
    "DatasetError",
    "MEDIUM_BANDS",
    "dataset_info",
    "dataset_paths",
    "default_root",
    "load_dataset",
    "load_policy",
    "load_transitions",
    "make_actor",
    "make_dataset",
    "policy_path",
    "read_d4rl",
    "read_minari",
    "rollout",
    "small_dataset",
    "train_behaviour_policy",
    "write_d4rl",
    "write_minari",
]

if TYPE_CHECKING:  # what type checkers and IDEs read
    from torchrl_duq.data.behaviour import (
        MEDIUM_BANDS,
        BehaviourConfig,
        load_policy,
        make_actor,
        policy_path,
        train_behaviour_policy,
    )
    from torchrl_duq.data.formats import DatasetError, read_d4rl, read_minari, write_d4rl, write_minari
    from torchrl_duq.data.generate import dataset_paths, default_root, make_dataset, rollout
    from torchrl_duq.data.loaders import dataset_info, load_dataset, load_transitions, small_dataset

if not TYPE_CHECKING:  # type checkers read the imports above, and flag a name that is not there
    __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
