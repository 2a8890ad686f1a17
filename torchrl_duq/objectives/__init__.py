"""Loss modules that TorchRL does not ship, or ships computing another algorithm's variant."""
from torchrl_duq.objectives.bcq import BCQLoss, BCQPerturbation, BCQPolicy, BCQVAE
from torchrl_duq.objectives.cql import ClampedLogStd, MeanTargetCQLLoss

__all__ = ["BCQLoss", "BCQPerturbation", "BCQPolicy", "BCQVAE", "ClampedLogStd", "MeanTargetCQLLoss"]
