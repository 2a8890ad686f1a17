"""Names a package exports from its modules, imported on first use (PEP 562).

So that ``torchrl-duq --help`` and a sub-command's help start in a tenth of a second, not the
seconds that importing torch and TorchRL takes; ``from torchrl_duq import DUQTransform``
works as before.
"""
from __future__ import annotations

import importlib
from typing import Any, Callable


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``, whose ``exports`` map each name to the module
    that defines it (a name that is itself the module, ``package.name``, is that module).

    Examples:
        >>> getattr_, dir_ = lazy_exports("json", {"JSONDecoder": "json.decoder", "decoder": "json.decoder"})
        >>> getattr_("JSONDecoder").__name__, getattr_("decoder").__name__
        ('JSONDecoder', 'json.decoder')
        >>> getattr_("nope")
        Traceback (most recent call last):
        ...
        AttributeError: module 'json' has no attribute 'nope'
    """
    namespace = importlib.import_module(package).__dict__

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        imported = importlib.import_module(module)
        value = imported if module == f"{package}.{name}" else getattr(imported, name)
        namespace[name] = value  # looked up once
        return value

    def __dir__() -> list[str]:
        return sorted({*namespace, *exports})

    return __getattr__, __dir__
