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
    """Warned when a fit found fewer distinct clusters than were asked for."""
