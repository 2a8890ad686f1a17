"""DUQ (Discrete Uncertainty Quantification) reward shaping for offline RL in TorchRL."""
from __future__ import annotations

from typing import TYPE_CHECKING

from torchrl_duq._lazy import lazy_exports

# name -> the module that defines it. Imported on first use (PEP 562), so that the console
# script's help and the light sub-commands start without importing torch and TorchRL (seconds).
_EXPORTS = {
    "BCQLoss": "torchrl_duq.objectives",
    "DUQTransform": "torchrl_duq.transform",
    "DatasetError": "torchrl_duq.data",
    "DegenerateFitWarning": "torchrl_duq.exceptions",
    "KMeans": "torchrl_duq.kmeans",
    "MEDIUM_BANDS": "torchrl_duq.data",
    "NotFittedError": "torchrl_duq.exceptions",
    "TrainConfig": "torchrl_duq.train.config",
    "env_info": "torchrl_duq.envs",
    "functional": "torchrl_duq.functional",  # the module itself
    "load_dataset": "torchrl_duq.data",
    "make_dataset": "torchrl_duq.data",
    "make_env": "torchrl_duq.envs",
    "normalized_score": "torchrl_duq.envs",
    "small_dataset": "torchrl_duq.data",
}
__all__ = [
    "BCQLoss",
    "DUQTransform",
    "DatasetError",
    "DegenerateFitWarning",
    "KMeans",
    "MEDIUM_BANDS",
    "NotFittedError",
    "TrainConfig",
    "env_info",
    "functional",
    "load_dataset",
    "make_dataset",
    "make_env",
    "normalized_score",
    "small_dataset",
]
__version__ = "0.1.0"

if TYPE_CHECKING:  # what type checkers and IDEs read
    from torchrl_duq import functional
    from torchrl_duq.data import MEDIUM_BANDS, DatasetError, load_dataset, make_dataset, small_dataset
    from torchrl_duq.envs import env_info, make_env, normalized_score
    from torchrl_duq.exceptions import DegenerateFitWarning, NotFittedError
    from torchrl_duq.kmeans import KMeans
    from torchrl_duq.objectives import BCQLoss
    from torchrl_duq.train.config import TrainConfig
    from torchrl_duq.transform import DUQTransform


if not TYPE_CHECKING:  # type checkers read the imports above, and flag a name that is not there
    __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
