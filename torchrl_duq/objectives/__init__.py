"""Loss modules that TorchRL does not ship."""
from torchrl_duq.objectives.bcq import BCQLoss, BCQPerturbation, BCQPolicy, BCQVAE

__all__ = ["BCQLoss", "BCQPerturbation", "BCQPolicy", "BCQVAE"]
