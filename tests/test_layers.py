"""The package's layers, checked by walking the imports: no cycles, lower layers never import higher
ones, `pipeline` never imports PyBullet or `recorder`, and the algorithm layers never open files."""
from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PIPELINE = ROOT / "pipeline"

#: layer of each sub-package (module-level and lazy imports alike may only go down or sideways
#: within the same package); pipeline/{__init__,errors,transforms}.py and io/contracts.py are the base
LAYERS = {"base": 0, "perception": 1, "learn": 2, "monitor": 3, "control": 3, "io": 4, "report": 5, "stages": 6,
          "cli": 7}
ALGORITHMS = ("perception", "learn", "monitor", "control")
BASE_MODULES = {"pipeline", "pipeline.errors", "pipeline.transforms", "pipeline.io.contracts", "pipeline.io.topics",
                "pipeline.io"}  # pipeline/io/__init__.py holds a docstring only (checked below)
#: calls and attributes that open or write files
FILE_CALLS = {"open", "read_text", "read_bytes", "write_text", "write_bytes", "mkdir", "unlink", "rmtree", "savez",
              "savez_compressed", "load", "save", "read_table", "write_table", "imread", "imwrite", "mkstemp",
              "TemporaryDirectory", "replace", "rename"}


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in PIPELINE.rglob("*.py")}


def layer(name: str) -> tuple[int, str]:
    if name in BASE_MODULES:
        return 0, "base"
    sub = name.split(".")[1] if name.count(".") >= 1 else "base"
    return LAYERS.get(sub, 0), sub


@functools.cache
def parsed(path: Path) -> ast.Module:
    """A module's syntax tree, parsed once for all the checks (parsing is most of their time)."""
    return ast.parse(path.read_text())


@functools.cache
def walked(path: Path) -> tuple[ast.AST, ...]:
    """Every node of a module's syntax tree."""
    return tuple(ast.walk(parsed(path)))


def imports(path: Path, name: str, *, module_level_only: bool = False) -> set[str]:
    """Project modules imported by a module (relative imports resolved)."""
    tree = parsed(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    nodes = tree.body if module_level_only else walked(path)
    out: set[str] = set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def resolve(name: str, known: dict[str, Path]) -> str | None:
    while name and name not in known:
        name = name.rsplit(".", 1)[0] if "." in name else ""
    return name or None


def test_the_io_package_itself_imports_nothing() -> None:
    assert imports(PIPELINE / "io" / "__init__.py", "pipeline.io") == set()


def test_pipeline_never_imports_pybullet_or_the_recorder() -> None:
    for name, path in modules().items():
        for imp in imports(path, name):
            top = imp.split(".")[0]
            assert top not in ("pybullet", "pybullet_data", "recorder"), f"{name} imports {imp}"


def test_lower_layers_never_import_higher_ones() -> None:
    known = modules()
    for name, path in known.items():
        mine, sub = layer(name)
        for imp in imports(path, name):
            target = resolve(imp, known)
            if target is None or target == name:
                continue
            theirs, other = layer(target)
            if other == sub:
                continue
            assert theirs <= mine, f"{name} ({sub}, layer {mine}) imports {target} ({other}, layer {theirs})"


def test_no_import_cycles() -> None:
    known = modules()
    graph = {n: {t for i in imports(p, n, module_level_only=True) if (t := resolve(i, known)) and t != n}
             for n, p in known.items()}
    state: dict[str, int] = {}

    def visit(n: str, stack: list[str]) -> None:
        state[n] = 1
        for m in graph[n]:
            if state.get(m) == 1:
                cycle = stack[stack.index(m):] + [m] if m in stack else [n, m]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if m not in state:
                visit(m, [*stack, m])
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])


@pytest.mark.parametrize("package", ALGORITHMS)
def test_algorithms_never_open_files(package: str) -> None:
    for path in (PIPELINE / package).rglob("*.py"):
        for node in walked(path):
            if isinstance(node, ast.Call):
                f = node.func
                called = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
                owner = f.value.id if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) else ""
                if called in FILE_CALLS and not (called in ("replace", "load") and owner not in ("np", "os", "json",
                                                                                                  "pq", "shutil")):
                    raise AssertionError(f"{path.relative_to(ROOT)}:{node.lineno} calls {owner + '.' if owner else ''}"
                                         f"{called}: algorithms never open files")
