"""The layers of docs/architecture.md and what each imports, checked on the sources' syntax trees
(no FMU, no import of the checked modules): model math -> FMU authoring -> FMU sources ->
co-simulation core (knows no model by name) -> study -> API and CLI."""
import ast
import re
import sys
from pathlib import Path

import pytest

from robofmu.build.sources import model_names

ROOT = Path(__file__).resolve().parent.parent
CORE = ("robofmu/cosim", "robofmu/build", "robofmu/engines")
FMU_SIDE = {"numpy", "pythonfmu", "robomodels", "robofmu.authoring"}   # what runs inside an FMU


def sources(*folders: str) -> list[Path]:
    return sorted(p for folder in folders for p in (ROOT / folder).rglob("*.py"))


def imports(path: Path) -> list[tuple[str, int, bool]]:
    """(absolute module name, line, at module level) of every import in ``path``."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    package = parts[:-1]                    # the package a relative import starts from
    tree = ast.parse(path.read_text())
    inside = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
              for n in ast.walk(f)}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno, id(node) not in inside) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            name = ".".join(base + ([node.module] if node.module else []))
            found.append((name, node.lineno, id(node) not in inside))
    return found


def within(name: str, allowed) -> bool:
    return (name.split(".")[0] in sys.stdlib_module_names or name == "__future__"
            or any(name == a or name.startswith(a + ".") for a in allowed))


def offending(folders, allowed, module_level_only=False) -> list[str]:
    return [f"{p.relative_to(ROOT)}:{line}: {name}" for p in sources(*folders)
            for name, line, top in imports(p)
            if (top or not module_level_only) and not within(name, allowed)]


def test_the_model_math_imports_only_the_standard_library_and_numpy():
    """scipy only inside functions (they never run in an FMU)."""
    assert offending(["robomodels"], {"numpy", "robomodels"}, module_level_only=True) == []
    assert offending(["robomodels"], {"numpy", "scipy", "robomodels"}) == []


def test_the_fmu_side_imports_only_what_is_packed_into_an_fmu():
    assert offending(["robofmu/authoring", "plant", "observer", "controller", "benchmarks"], FMU_SIDE) == []


def test_the_core_imports_no_layer_above_it_and_of_the_math_only_the_holds():
    above = ("robofmu.study", "robofmu.api", "robofmu.cli", "robofmu.authoring")
    found = [(p, name) for p in sources(*CORE) for name, _, _ in imports(p)]
    assert [f"{p.relative_to(ROOT)}: {n}" for p, n in found if n.startswith(above)] == []
    assert {n for _, n in found if n.split(".")[0] == "robomodels"} <= {"robomodels.holds"}


def test_the_study_imports_the_api_only_lazily_and_never_the_cli():
    found = [(p, name, top) for p in sources("robofmu/study") for name, _, top in imports(p)]
    assert [str(p) for p, name, _ in found if name.startswith("robofmu.cli")] == []
    assert [str(p) for p, name, top in found if name == "robofmu.api" and top] == []


def _docstrings(tree) -> set[int]:
    return {id(node.body[0].value) for node in ast.walk(tree)
            if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
            and node.body and isinstance(node.body[0], ast.Expr)
            and isinstance(node.body[0].value, ast.Constant)}


@pytest.mark.parametrize("path", sources(*CORE), ids=lambda p: str(p.relative_to(ROOT)))
def test_the_core_names_no_model(path):
    """No identifier mentions a shipped model (as a word: ``valueReference`` is not the model
    ``Reference``), and no string is one (a lookup key); examples in docstrings and messages are
    allowed."""
    names = set(model_names())
    tree = ast.parse(path.read_text())
    docstrings = _docstrings(tree)
    found = []
    for node in ast.walk(tree):
        words = [getattr(node, "id", None), getattr(node, "attr", None), getattr(node, "name", None),
                 getattr(node, "arg", None)]
        for word in (w for w in words if isinstance(w, str)):
            if any(re.search(rf"(^|_){re.escape(n)}", word) for n in names):
                found.append(f"line {node.lineno}: identifier {word}")
        if isinstance(node, ast.Constant) and id(node) not in docstrings and node.value in names:
            found.append(f"line {node.lineno}: string {node.value!r}")
    assert found == []
