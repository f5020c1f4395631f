"""The layers import downwards only: service/ and worker/ -> core/ -> pipeline/.

Walks every module's imports (``ast``, relative imports resolved, imports inside
functions included) and fails on an import that crosses a layer the wrong way:

- service/ never imports worker/, worker/ never imports service/;
- core/ imports neither service/ nor worker/;
- pipeline/ imports none of service/, worker/, core/, except the ``geola serve``
  and ``geola keys`` sub-commands (pipeline/cli/serve.py, keys.py), which import
  the service lazily inside a function, at call time.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("service", "worker", "core", "pipeline")

#: importer package -> packages it must not import
FORBIDDEN: dict[str, set[str]] = {
    "service": {"worker"},
    "worker": {"service"},
    "core": {"service", "worker"},
    "pipeline": {"service", "worker", "core"},
}
#: (module, imported package) allowed when the import sits inside a function
LAZY_ALLOWED = {("pipeline.cli.serve", "service"), ("pipeline.cli.keys", "service")}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def resolve(module: str, is_package: bool, node: ast.ImportFrom) -> list[str]:
    """Absolute names an ``ImportFrom`` refers to (relative levels resolved)."""
    if node.level == 0:
        base = node.module or ""
    else:
        parts = module.split(".")
        if not is_package:
            parts = parts[:-1]
        if node.level > 1:
            parts = parts[: len(parts) - (node.level - 1)]
        base = ".".join(parts + ([node.module] if node.module else []))
    if node.module is None:  # ``from . import x``: x may be a module
        return [f"{base}.{a.name}" for a in node.names]
    return [base]


def imports_of(path: Path) -> list[tuple[str, bool]]:
    """(imported name, inside a function) for every import in ``path``."""
    module = module_name(path)
    is_package = path.name == "__init__.py"
    tree = ast.parse(path.read_text(), filename=str(path))
    out: list[tuple[str, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            if isinstance(child, ast.Import):
                out.extend((a.name, in_function) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                out.extend((n, in_function) for n in resolve(module, is_package, child))
            visit(child, inner)

    visit(tree, False)
    return out


def violations() -> list[str]:
    bad = []
    for package in PACKAGES:
        root = REPO / package
        if not root.is_dir():
            continue
        for path in sorted(root.rglob("*.py")):
            module = module_name(path)
            for name, lazy in imports_of(path):
                top = name.split(".")[0]
                if top not in FORBIDDEN[package]:
                    continue
                if lazy and (module, top) in LAZY_ALLOWED:
                    continue
                where = "inside a function" if lazy else "at module level"
                bad.append(f"{module} imports {name} ({where})")
    return bad


def test_no_import_crosses_a_layer_upwards_or_sideways():
    bad = violations()
    assert not bad, "layer violations:\n  " + "\n  ".join(bad)


def test_core_exists_and_is_shared():
    """Both application sides import the shared core (else the layering is vacuous)."""
    users = {"service": False, "worker": False}
    for package in users:
        for path in (REPO / package).rglob("*.py"):
            if any(name.split(".")[0] == "core" for name, _ in imports_of(path)):
                users[package] = True
                break
    assert all(users.values()), users


@pytest.mark.parametrize(
    ("module", "is_package", "source", "expected"),
    [
        ("service.api.main", False, "from ..jobs import x", ["service.jobs"]),
        ("service.api", True, "from .deps import x", ["service.api.deps"]),
        ("worker.tiled", False, "from . import runner", ["worker.runner"]),
        ("core.storage", True, "from .base import x", ["core.storage.base"]),
        ("pipeline.cli.serve", False, "from service import serve", ["service"]),
    ],
)
def test_relative_imports_resolve(module, is_package, source, expected):
    node = ast.parse(source).body[0]
    assert resolve(module, is_package, node) == expected


def test_the_check_can_fail(tmp_path, monkeypatch):
    """A worker module importing the service is caught, also inside a function."""
    import tests.test_layers as layers

    fake = tmp_path / "worker"
    fake.mkdir()
    (fake / "__init__.py").write_text("")
    (fake / "bad.py").write_text("def f():\n    from service.jobs import JobStore\n")
    monkeypatch.setattr(layers, "REPO", tmp_path)
    assert layers.violations() == ["worker.bad imports service.jobs (inside a function)"]
