"""The import graph has no upward arrow (docs/architecture.md, "Layers"), read from the source with ``ast``:
every ``import``/``from ... import`` of every module under mee_jax/, at any depth (function-level imports too)."""

from __future__ import annotations

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parent.parent / "mee_jax"

# The layers below evaluation and the study: none of them may import either.
LOWER_LAYERS = ("training", "models", "data", "losses", "diagnostics")
UPPER = ("mee_jax.evaluation", "mee_jax.study")
# The policies sit below training, data and evaluation.
MODELS_MAY_NOT_IMPORT = ("mee_jax.training", "mee_jax.data", "mee_jax.evaluation", "mee_jax.study")


def module_name(path: pathlib.Path, root: pathlib.Path = PACKAGE) -> str:
    parts = path.relative_to(root.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: pathlib.Path, root: pathlib.Path = PACKAGE) -> set[str]:
    """The absolute names of the modules ``path`` imports (``from a import b`` counts as ``a`` and ``a.b``)."""
    name = module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolved against the importing module's package
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            names.add(module)
            names.update(f"{module}.{alias.name}" for alias in node.names)
    return names


def is_under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def layer_of(path: pathlib.Path) -> str:
    return path.relative_to(PACKAGE).parts[0].removesuffix(".py")


def violations(paths, forbidden, root: pathlib.Path = PACKAGE) -> list[str]:
    return sorted(f"{module_name(p, root)} imports {name}" for p in paths for name in imported_modules(p, root)
                  if any(is_under(name, prefix) for prefix in forbidden))


def lower_layer_modules() -> list[pathlib.Path]:
    return [p for p in PACKAGE.rglob("*.py") if layer_of(p) in LOWER_LAYERS]


def test_the_lower_layers_are_all_found():
    assert {layer_of(p) for p in lower_layer_modules()} == set(LOWER_LAYERS)
    assert any(p.parts[-2:] == ("training", "loop.py") for p in lower_layer_modules())


def test_no_lower_layer_imports_evaluation_or_the_study():
    assert violations(lower_layer_modules(), UPPER) == []


def test_models_import_neither_training_nor_data_nor_evaluation():
    models = [p for p in PACKAGE.rglob("*.py") if layer_of(p) == "models"]
    assert models
    assert violations(models, MODELS_MAY_NOT_IMPORT) == []


@pytest.mark.parametrize("source", [
    "from mee_jax.evaluation.policy import policy_for",
    "import mee_jax.evaluation.policy",
    "from mee_jax import evaluation",
    "def f():\n    from mee_jax.study import runner",
    "from ..evaluation import policy",
])
def test_the_check_sees_every_form_of_an_upward_import(tmp_path, source):
    fake = tmp_path / "mee_jax" / "training" / "fake.py"
    fake.parent.mkdir(parents=True)
    fake.write_text(source + "\n")
    assert violations([fake], UPPER, root=tmp_path / "mee_jax") != []


def import_cycles(package: pathlib.Path, root: pathlib.Path = PACKAGE) -> list[list[str]]:
    """The import cycles among the modules of ``package`` (imports at any depth count: a function-level import
    hides a cycle from Python's import machinery, not from the design), each as the modules along it."""
    modules = {module_name(path, root): path for path in package.rglob("*.py")}
    graph = {name: sorted({imported for imported in imported_modules(path, root) if imported in modules} - {name})
             for name, path in modules.items()}
    cycles, done = [], set()

    def visit(name: str, path: list[str]) -> None:
        if name in path:
            cycles.append(path[path.index(name):] + [name])
            return
        if name in done:
            return
        for imported in graph[name]:
            visit(imported, [*path, name])
        done.add(name)

    for name in sorted(graph):
        visit(name, [])
    return cycles


def test_the_data_modules_import_each_other_without_a_cycle():
    assert len(list((PACKAGE / "data").glob("*.py"))) > 5
    assert import_cycles(PACKAGE / "data") == []


def test_the_cycle_check_sees_a_cycle_through_a_function_level_import(tmp_path):
    package = tmp_path / "mee_jax" / "data"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "loader.py").write_text("from mee_jax.data import store\n")
    (package / "store.py").write_text("def f():\n    from mee_jax.data.loader import window\n")
    (package / "windows.py").write_text("import numpy\n")
    assert import_cycles(package, root=tmp_path / "mee_jax") == [
        ["mee_jax.data.loader", "mee_jax.data.store", "mee_jax.data.loader"]]
