"""Offline datasets: behaviour policies, generation, loading (ours, D4RL HDF5, Minari) and coverage plots.

Examples:
    >>> from torchrl_duq.data import MEDIUM_BANDS, dataset_paths
    >>> MEDIUM_BANDS["hopper"]
    (35.0, 55.0)
"""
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

__all__ = [
    "MEDIUM_BANDS",
    "BehaviourConfig",
    "DatasetError",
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
