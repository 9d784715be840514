"""The package's layers talk through public names: every ``from bayes_rmab.x import name`` inside the library
names something in ``x.__all__`` (or a submodule), never a private name; and each layer imports only
layers below it (core < inference, baseline < workflow)."""

import ast
import importlib
import importlib.util
import types
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "bayes_rmab"
LAYERS = {"core": 0, "inference": 1, "baseline": 1, "workflow": 2}


def library_imports():
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("bayes_rmab."):
                for alias in node.names:
                    yield path.relative_to(PACKAGE), node.module, alias.name


def is_submodule(module, name) -> bool:
    """Whether ``module.name`` is a module file: whether it is already an attribute of its package depends on
    what the test session imported before (and on which test removed modules from ``sys.modules``)."""
    return hasattr(module, "__path__") and importlib.util.find_spec(f"{module.__name__}.{name}") is not None


def test_imports_between_modules_use_public_names():
    unlisted = []
    for path, module_name, name in library_imports():
        module = importlib.import_module(module_name)
        if isinstance(getattr(module, name, None), types.ModuleType) or is_submodule(module, name):
            continue
        if name not in getattr(module, "__all__", ()):
            unlisted.append(f"{path}: {module_name}.{name}")
    assert not unlisted, "imported but not in the module's __all__: " + ", ".join(unlisted)


@pytest.mark.parametrize("layer", sorted(LAYERS))
def test_layers_import_downwards(layer):
    upward = [
        f"{path}: {module_name}"
        for path, module_name, _ in library_imports()
        if path.parts[0] == layer and module_name.split(".")[1] in LAYERS
        and LAYERS[module_name.split(".")[1]] > LAYERS[layer]
    ]
    assert not upward, f"the {layer} layer imports from a layer above it: " + ", ".join(upward)
