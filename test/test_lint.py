"""The ROS linters on the whole package, as ROS Python packages run them (ament_flake8, ament_pep257).

Configuration: ament's own, with a 120-column line (``flake8.ini``) and, for docstrings,
three checks left out that fight this project's numpydoc style: D213 (the summary starts
on the first line), D401 (summaries may describe, "The shared key ..."), D413 (numpydoc
sections end at the closing quotes).
"""
from __future__ import annotations

import pytest

from rosutil import ROOT

PATHS = [str(ROOT / p) for p in ("passcoord_ros", "test", "launch", "scripts", "setup.py")]


@pytest.mark.linter
def test_flake8():
    from ament_flake8.main import main_with_errors
    rc, errors = main_with_errors(argv=["--config", str(ROOT / "flake8.ini"), *PATHS])
    assert rc == 0, f"{len(errors)} flake8 errors:\n" + "\n".join(errors[:20])


@pytest.mark.linter
def test_pep257():
    from ament_pep257.main import main
    rc = main(argv=[*PATHS, "--add-ignore", "D213", "D401", "D413"])
    assert rc == 0, "pep257 errors (see the output above)"


@pytest.mark.linter
def test_every_public_module_class_and_function_has_a_docstring():
    """pep257 D100-D103 on the package (the tests' own functions need none)."""
    from pydocstyle import check
    errors = [str(e) for e in check([str(p) for p in (ROOT / "passcoord_ros").rglob("*.py")],
                                    select=["D100", "D101", "D102", "D103"])]
    assert not errors, f"{len(errors)} missing docstrings:\n" + "\n".join(errors[:20])


#: The most branches a function of the package may have (radon's cyclomatic complexity).
MAX_COMPLEXITY = 20


@pytest.mark.linter
def test_no_function_is_more_complex_than_the_bound():
    from radon.complexity import cc_visit
    worst = set()
    for path in sorted((ROOT / "passcoord_ros").rglob("*.py")):
        for block in cc_visit(path.read_text()):
            for b in [block, *getattr(block, "methods", [])]:
                if b.complexity > MAX_COMPLEXITY:
                    worst.add(f"{path.relative_to(ROOT)}:{b.lineno} {b.name} {b.complexity}")
    worst = sorted(worst)
    assert not worst, f"{len(worst)} functions above complexity {MAX_COMPLEXITY}:\n" + "\n".join(worst)


def _module_imports() -> dict[str, set[str]]:
    """Each package module and the package modules it imports at import time (not inside functions)."""
    import ast
    files = {".".join(f.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): f
             for f in (ROOT / "passcoord_ros").rglob("*.py")}
    edges: dict[str, set[str]] = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges[name] = set()
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                continue
            for sub in ast.walk(node) if isinstance(node, (ast.If, ast.Try)) else [node]:
                if isinstance(sub, ast.ImportFrom):
                    parts = package.split(".")[:len(package.split(".")) - max(sub.level - 1, 0)]
                    base = ".".join(parts + [sub.module]) if sub.level and sub.module else \
                        (".".join(parts) if sub.level else sub.module or "")
                    found = [base] + [f"{base}.{a.name}" for a in sub.names]
                    edges[name] |= {t for t in found if t in files and t != name}
                elif isinstance(sub, ast.Import):
                    edges[name] |= {a.name for a in sub.names if a.name in files and a.name != name}
    return edges


def test_the_package_imports_form_no_circle_and_core_imports_only_core():
    edges = _module_imports()
    for name, deps in edges.items():
        if name.startswith("passcoord_ros.core"):
            assert all(d.startswith("passcoord_ros.core") for d in deps), (name, deps)
    seen: dict[str, int] = {}              # depth-first search: 1 on the path, 2 done

    def visit(name: str, path: list[str]) -> None:
        seen[name] = 1
        for dep in sorted(edges[name]):
            assert seen.get(dep) != 1, "import circle: " + " -> ".join(path + [name, dep])
            if dep not in seen:
                visit(dep, path + [name])
        seen[name] = 2
    for name in sorted(edges):
        if name not in seen:
            visit(name, [])
