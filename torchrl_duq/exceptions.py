"""Exceptions raised by torchrl_duq."""


class NotFittedError(ValueError, AttributeError):
    """Raised when a DUQ object is used before :meth:`fit` was called.

    Inherits from both :class:`ValueError` and :class:`AttributeError`, as
    scikit-learn's ``NotFittedError`` does, so code that guards against either
    keeps working.

    Examples:
        >>> from torchrl_duq import DUQTransform, NotFittedError
        >>> try:
        ...     DUQTransform(n_clusters=4).weight(torch.zeros(2, 3))
        ... except NotFittedError as err:
        ...     print(type(err).__name__)
        NotFittedError
    """


class DegenerateFitWarning(UserWarning):
    """Warned when a fit found fewer distinct clusters than were asked for.

    Examples:
        >>> import warnings
        >>> from torchrl_duq import KMeans
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     km = KMeans(3, seed=0).fit(torch.tensor([[0.0], [0.0], [1.0]]))
        >>> caught[0].category.__name__, sorted(km.counts_.tolist())
        ('DegenerateFitWarning', [0, 1, 2])
    """


class RunLockedError(RuntimeError):
    """Raised when another live process is training the same run directory
    (:func:`torchrl_duq.train.loop.run_lock`; also importable from ``torchrl_duq.train``).

    Examples:
        >>> import tempfile
        >>> from torchrl_duq.train import TrainConfig, train
        >>> from torchrl_duq.train.loop import run_lock
        >>> cfg = TrainConfig(out_dir=tempfile.mkdtemp())
        >>> with run_lock(cfg.run_dir()):  # as if another process were training it
        ...     try:
        ...         train(cfg)
        ...     except RunLockedError as err:
        ...         print("busy:", "is being trained by pid" in str(err))
        busy: True
    """
