"""Loss modules that TorchRL does not ship, or ships computing another algorithm's variant, and policy heads."""
from torchrl_duq.objectives.bcq import BCQLoss, BCQPerturbation, BCQPolicy, BCQVAE
from torchrl_duq.objectives.cql import MeanTargetCQLLoss
from torchrl_duq.objectives.heads import ClampedLogStd, TanhMeanFixedStd

__all__ = ["BCQLoss", "BCQPerturbation", "BCQPolicy", "BCQVAE", "ClampedLogStd", "MeanTargetCQLLoss", "TanhMeanFixedStd"]
