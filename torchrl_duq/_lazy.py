"""Names a package exports from its modules, imported on first use (PEP 562).

So that ``torchrl-duq --help`` and a sub-command's help start in a tenth of a second, not the
seconds that importing torch and TorchRL takes; ``from torchrl_duq import DUQTransform`` and
``torchrl_duq.data.load_dataset`` work as with eager imports.
"""
from __future__ import annotations

import importlib
import importlib.util
from typing import Any, Callable


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``, whose ``exports`` map each name to the module
    that defines it (a name that is itself the module, ``package.name``, is that module). Any other
    submodule of the package is imported when first named, as an eager ``import`` made it an
    attribute. Nothing is cached: the defining module's name is what is looked up, so a
    monkeypatch of it shows through, and is undone with it.

    Examples:
        >>> getattr_, dir_ = lazy_exports("json", {"JSONDecoder": "json.decoder"})
        >>> getattr_("JSONDecoder").__name__, getattr_("decoder").__name__  # an export, a submodule
        ('JSONDecoder', 'json.decoder')
        >>> getattr_("nope")
        Traceback (most recent call last):
        ...
        AttributeError: module 'json' has no attribute 'nope'
    """
    namespace = importlib.import_module(package).__dict__

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is not None:
            imported = importlib.import_module(module)
            return imported if module == f"{package}.{name}" else getattr(imported, name)
        if not name.startswith("__") and importlib.util.find_spec(f"{package}.{name}") is not None:
            return importlib.import_module(f"{package}.{name}")  # binds it in the package, as import does
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted({*namespace, *exports})

    return __getattr__, __dir__
