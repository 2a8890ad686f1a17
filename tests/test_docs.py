"""Every public class and function has a docstring with an example (run as a doctest by pytest)."""
import inspect

import pytest

import torchrl_duq
import torchrl_duq.data
import torchrl_duq.envs
import torchrl_duq.functional
import torchrl_duq.kmeans
import torchrl_duq.objectives
import torchrl_duq.report
import torchrl_duq.sweep
import torchrl_duq.train

# every module whose public classes and functions each carry an example (report's add_arguments
# and run are the protocol torchrl_duq.cli calls on each command module, left out of __all__ as sweep's are)
MODULES = [torchrl_duq, torchrl_duq.data, torchrl_duq.envs, torchrl_duq.functional, torchrl_duq.kmeans, torchrl_duq.report,
           torchrl_duq.objectives, torchrl_duq.train, torchrl_duq.sweep]


def public_callables():
    for module in MODULES:
        for name in module.__all__:
            obj = getattr(module, name)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                yield f"{module.__name__}.{name}", obj


@pytest.mark.parametrize("name,obj", list(public_callables()), ids=lambda v: v if isinstance(v, str) else "")
def test_docstring_with_example(name, obj):
    doc = inspect.getdoc(obj) or ""
    assert doc.strip(), f"{name} has no docstring"
    assert ">>>" in doc, f"{name}'s docstring has no example"
