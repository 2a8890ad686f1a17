"""DUQ (Discrete Uncertainty Quantification) reward shaping for offline RL in TorchRL."""
from torchrl_duq.envs import make_env, normalized_score
from torchrl_duq.exceptions import DegenerateFitWarning, NotFittedError

__all__ = [
    "DegenerateFitWarning",
    "NotFittedError",
    "make_env",
    "normalized_score",
]
__version__ = "0.1.0"
