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


#: The layers, and the layers each may import (a layer is a folder of the package, or one of the root's
#: modules). ``core`` is numbers; ``wire`` what travels; ``agent`` one agent without ROS; ``network`` a run
#: from outside; ``nodes`` every module that imports rclpy; ``cli`` the command over them; ``bench`` the
#: benchmark, a tool over the whole package.
LAYERS = {
    "core": {"core"},
    "protocol": {"core"},
    "node_params": {"core", "protocol"},
    "compat": set(),
    "wire": {"core", "protocol", "wire"},
    "agent": {"core", "protocol", "node_params", "wire", "agent"},
    "network": {"core", "protocol", "node_params", "wire", "agent", "network"},
    "nodes": {"core", "protocol", "node_params", "compat", "wire", "agent", "network", "nodes"},
    "cli": {"core", "protocol", "node_params", "network", "bench"},
    "bench": {"core", "protocol", "node_params", "compat", "wire", "agent", "network", "nodes", "cli", "bench"},
}

#: The root of the package holds these modules only (the public API, the command, the protocol, the nodes'
#: parameter schema, the fence around rclpy's private API), and these folders.
ROOT_MODULES = {"__init__", "cli", "protocol", "node_params", "compat"}
ROOT_FOLDERS = {"core", "wire", "agent", "network", "nodes", "bench"}

#: Deliberate function-level imports that cross the layering (importer, imported): each with its reason.
LAZY_ALLOWED = {
    ("passcoord_ros.cli", "passcoord_ros.nodes.plant_node"):
        "``passcoord plant`` runs the plant node in this process: rclpy loads for that verb only",
}

#: What counts as ROS (the top-level name of an import).
ROS = {"rclpy", "rosidl_runtime_py", "rosidl_parser", "std_msgs", "diagnostic_msgs", "rcl_interfaces",
       "launch", "launch_ros", "launch_testing", "launch_xml", "launch_yaml"}


def _package_files() -> dict[str, object]:
    """Each package module's dotted name and its file."""
    return {".".join(f.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): f
            for f in (ROOT / "passcoord_ros").rglob("*.py")}


def _imports(name: str, path, typing: bool = False) -> list[tuple[str, int, bool]]:
    """Every import of a module, at any depth (module body, functions, classes; ``if TYPE_CHECKING``: with ``typing``).

    Each as (the dotted name imported, its line, whether it sits inside a function or class).
    A ``from X import y`` gives X and X.y (y may be a module).
    """
    import ast
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    tree = ast.parse(path.read_text())
    skip: set[int] = set()
    lazy: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test) and not typing:
            skip |= {id(s) for b in node.body for s in ast.walk(b)}
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Lambda)):
            lazy |= {id(s) for s in ast.walk(node) if s is not node}
    out = []
    for sub in ast.walk(tree):
        if id(sub) in skip:
            continue
        if isinstance(sub, ast.ImportFrom):
            parts = package.split(".")[:len(package.split(".")) - max(sub.level - 1, 0)]
            base = ".".join(parts + [sub.module]) if sub.level and sub.module else \
                (".".join(parts) if sub.level else sub.module or "")
            out += [(t, sub.lineno, id(sub) in lazy) for t in [base] + [f"{base}.{a.name}" for a in sub.names]]
        elif isinstance(sub, ast.Import):
            out += [(a.name, sub.lineno, id(sub) in lazy) for a in sub.names]
    return out


def _module_imports(lazy: bool = True, typing: bool = False) -> dict[str, set[str]]:
    """Each package module and the package modules it imports (with ``lazy``, inside functions too).

    With ``typing``, the imports for type annotations only too: no circle at run time, but a
    dependency all the same.

    The package's root (``passcoord_ros``) is no edge: it is imported before any of its modules.
    """
    files = _package_files()
    return {name: {t for t, _, inside in _imports(name, path, typing)
                   if t in files and t not in (name, "passcoord_ros") and (lazy or not inside)}
            for name, path in files.items()}


def _layer(name: str) -> str:
    """A module's layer: its folder under the package, or its own name at the root."""
    return name.split(".")[1] if "." in name else "__init__"


def test_the_package_imports_form_no_circle_function_level_imports_included():
    edges = _module_imports()
    for importer, imported in LAZY_ALLOWED:
        edges[importer].discard(imported)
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


def test_core_imports_only_core():
    for name, deps in _module_imports().items():
        if name.startswith("passcoord_ros.core"):
            assert all(d.startswith("passcoord_ros.core") for d in deps), (name, deps)


def test_each_layer_imports_only_the_layers_below_it():
    wrong = []
    for name, deps in _module_imports(typing=True).items():
        allowed = LAYERS.get(_layer(name))
        if allowed is None:          # the package's __init__: its names load lazily, by importlib
            continue
        wrong += [f"{name} -> {d}" for d in sorted(deps)
                  if _layer(d) not in allowed and (name, d) not in LAZY_ALLOWED]
    assert not wrong, "imports across the layering:\n" + "\n".join(wrong)


def test_the_allowed_lazy_imports_are_lazy_and_still_there():
    files = _package_files()
    for (importer, imported), reason in LAZY_ALLOWED.items():
        found = [inside for t, _, inside in _imports(importer, files[importer]) if t == imported]
        assert found and all(found), f"{importer} -> {imported} ({reason}): gone, or at module level"


def test_agent_and_network_never_import_ros_not_even_transitively():
    """Every import of the package's own modules followed (function-level too, and each package's __init__)."""
    files = _package_files()
    imports = {name: _imports(name, path) for name, path in files.items()}

    def chain(start: str) -> list[str] | None:
        """The import chain from ``start`` to a ROS module, or None."""
        todo, came = [start], {start: None}
        while todo:
            name = todo.pop()
            for target, line, _ in imports[name]:
                if target.split(".")[0] in ROS:
                    path = [f"{target} ({files[name].name}:{line})"]
                    while name is not None:
                        path.append(name)
                        name = came[name]
                    return path[::-1]
                parts = target.split(".")
                for dep in {".".join(parts[:i]) for i in range(2, len(parts) + 1)} & files.keys():
                    if dep not in came:
                        came[dep] = name
                        todo.append(dep)
        return None
    found = {name: chain(name) for name in files if _layer(name) in ("agent", "network")}
    found = {name: c for name, c in found.items() if c}
    assert not found, "ROS reached from agent/ or network/:\n" + "\n".join(" -> ".join(c) for c in found.values())


def test_the_package_root_holds_only_the_public_api_cli_protocol_node_params_and_compat():
    package = ROOT / "passcoord_ros"
    modules = {p.stem for p in package.glob("*.py")}
    folders = {p.name for p in package.iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert modules == ROOT_MODULES and folders == ROOT_FOLDERS, (modules, folders)
    for folder in ROOT_FOLDERS:
        init = (package / folder / "__init__.py").read_text()
        assert "__all__" in init and init.startswith('"""'), folder
