"""DUQ (Discrete Uncertainty Quantification) reward shaping for offline RL in TorchRL."""
from torchrl_duq import functional
from torchrl_duq.data import MEDIUM_BANDS, DatasetError, load_dataset, make_dataset, small_dataset
from torchrl_duq.envs import env_info, make_env, normalized_score
from torchrl_duq.exceptions import DegenerateFitWarning, NotFittedError
from torchrl_duq.kmeans import KMeans
from torchrl_duq.objectives import BCQLoss
from torchrl_duq.train.config import TrainConfig
from torchrl_duq.transform import DUQTransform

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
