"""Bad input: every malformed scenario is refused with ONE line, exit status 2.

SCENARIO.md promises that an invalid file is refused before anything starts,
with one line on stderr naming the file, the field's path and what is wrong
(``error: inventory.yaml: agents[2].cost.a: must be > 0 (got -0.1)``), exit
status 2 and no traceback. Each case below starts from one valid base scenario
(the inventory problem of Section 5.1 with an inline graph and one disturbed,
observed agent), changes one thing, and checks exactly that.

The disturbed agent is ``agents[2]`` with id 3, so a message that confuses the
list index with the agent id shows up.
"""
from __future__ import annotations

import math
import re
import subprocess
import sys
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any, Callable

import pytest
import yaml

from passcoord_ros.cli import main

ROOT = Path(__file__).resolve().parents[1]
FILE = "bad.yaml"


def base_scenario() -> dict:
    agents = [
        {"id": i,
         "plant": {"type": "inventory", "theta": float(i), "demand": float(i)},
         "cost": {"type": "quadratic", "a": 0.1 * i, "b": -0.05 * i, "c": float(i)},
         "resource": float(i)}
        for i in (1, 2, 3, 4)
    ]
    agents[0]["initial"] = {"x": [3.2], "lambda": 0.0, "z": 0.0}
    agents[2]["sensor"] = {"disturbance": {"start": 3.0, "terms": [
        {"amplitude": 1.0, "frequency": 2.0, "phase": 0.9}]}}
    agents[2]["observer"] = {"frequencies": [2.0], "gain": [5.00, 6.51, 2.75], "compensate_from": 4.5}
    return {
        "version": 1,
        "name": "inventory_bad",
        "description": "base of the bad-input table",
        "graph": {"edges": [[1, 2], [2, 3], {"between": [2, 4], "weight": 1.0}, [3, 4]]},
        "time": {"dt": 0.01, "t_final": 10.0},
        "controller": {"gamma": 1.0, "regulator": True},
        "initial": {"seed": 1, "range": [0.0, 6.0]},
        "convergence": {"tolerance": 1.0e-3},
        "agents": agents,
    }


# ----------------------------------------------------------------- mutations

def _keys(path: str) -> list:
    """``"agents[2].cost.a"`` -> ``["agents", 2, "cost", "a"]``."""
    out: list = []
    for part in path.split("."):
        m = re.fullmatch(r"([^\[]*)((?:\[\d+\])*)", part)
        if m.group(1):
            out.append(m.group(1))
        out.extend(int(k) for k in re.findall(r"\[(\d+)\]", m.group(2)))
    return out


def _parent(d: Any, path: str):
    keys = _keys(path)
    for k in keys[:-1]:
        d = d[k]
    return d, keys[-1]


def put(path: str, value: Any) -> Callable[[dict], None]:
    def mutate(d: dict) -> None:
        parent, key = _parent(d, path)
        parent[key] = value
    return mutate


def drop(path: str) -> Callable[[dict], None]:
    def mutate(d: dict) -> None:
        parent, key = _parent(d, path)
        del parent[key]
    return mutate


def append(path: str, value: Any) -> Callable[[dict], None]:
    def mutate(d: dict) -> None:
        parent, key = _parent(d, path)
        parent[key].append(value)
    return mutate


def both(*mutations: Callable[[dict], None]) -> Callable[[dict], None]:
    def mutate(d: dict) -> None:
        for m in mutations:
            m(d)
    return mutate


def replace_text(old: str, new: str) -> Callable[[str], str]:
    """A mutation of the YAML text itself (for what a dict cannot express)."""
    def mutate(text: str) -> str:
        assert text.count(old) == 1, f"{old!r} is not once in the base text"
        return text.replace(old, new)
    return mutate


BOOM_PLANT = '''
from passcoord_ros.core.plants import Plant


class Boom(Plant):
    lipschitz = 1.0

    def dynamics(self, x, u):
        raise RuntimeError("boom\\nin the user's own code")

    def steady_state(self, r):
        return [r], 0.0
'''

DUCK_PLANT = '''
class Duck:  # not a Plant: no steady_input, output, n_states, describe
    lipschitz = 0.0

    def dynamics(self, x, u):
        return [u]

    def steady_state(self, r):
        return [r], 0.0
'''


@dataclass
class Case:
    id: str
    field: str | None                          # None: an error about the whole file (YAML syntax)
    fragments: tuple[str, ...]
    mutate: Callable[[dict], None] | None = None
    text: Callable[[str], str] | None = None   # applied to the dumped YAML after ``mutate``
    files: dict[str, str] = dc_field(default_factory=dict)
    file: str = FILE                           # the file the message must name
    exact: str | None = None                   # the whole line, when it is pinned down


CASES = [
    # -- unknown kinds
    Case("plant-type-unknown", "agents[1].plant.type", ("unknown plant type 'pendulum'", "inventory"),
         put("agents[1].plant.type", "pendulum")),
    Case("cost-type-unknown", "agents[3].cost.type", ("unknown cost type 'cubic'", "quadratic"),
         put("agents[3].cost.type", "cubic")),
    # -- missing fields
    Case("missing-plant", "agents[2].plant", ("missing",), drop("agents[2].plant")),
    Case("missing-cost", "agents[0].cost", ("missing",), drop("agents[0].cost")),
    Case("missing-resource", "agents[1].resource", ("missing",), drop("agents[1].resource")),
    Case("missing-time-dt", "time.dt", ("missing",), drop("time.dt")),
    Case("missing-controller-gamma", "controller.gamma", ("missing",), drop("controller.gamma")),
    Case("missing-graph", "graph", ("missing",), drop("graph")),
    Case("missing-cost-a", "agents[1].cost.a", ("missing",), drop("agents[1].cost.a")),
    # -- wrong types
    Case("string-for-number", "agents[2].cost.a", ("must be a number", "'0.3'"),
         put("agents[2].cost.a", "0.3")),
    Case("bool-for-number", "time.dt", ("must be a number", "True"), put("time.dt", True)),
    Case("bool-for-theta", "agents[3].plant.theta", ("must be a number",), put("agents[3].plant.theta", False)),
    Case("list-for-mapping-plant", "agents[0].plant", ("must be a mapping",),
         put("agents[0].plant", ["inventory", 1.0])),
    Case("list-for-mapping-controller", "controller", ("must be a mapping",), put("controller", [1.0])),
    Case("regulator-not-bool", "controller.regulator", ("true or false",), put("controller.regulator", "maybe")),
    Case("exponent-without-point", "convergence.tolerance", ("must be a number", "1.0e-3"),
         text=replace_text("tolerance: 0.001", "tolerance: 1e-3")),
    Case("integer-too-large", "controller.gamma", ("finite", "too large"),
         text=replace_text("gamma: 1.0", "gamma: 1" + "0" * 400)),
    # -- the graph
    Case("graph-disconnected", "graph.edges", ("not connected", "{1, 2}", "{3, 4}"),
         put("graph.edges", [[1, 2], [3, 4]])),
    Case("edge-unknown-agent", "graph.edges[3]", ("unknown agent 7",), put("graph.edges[3]", [3, 7])),
    Case("edge-self-loop", "graph.edges[1]", ("self-loop on agent 3",), put("graph.edges[1]", [3, 3])),
    Case("edge-weight-zero", "graph.edges[2].weight", ("must be > 0",), put("graph.edges[2].weight", 0.0)),
    Case("edge-weight-negative", "graph.edges[2].weight", ("must be > 0", "-2"),
         put("graph.edges[2].weight", -2.0)),
    Case("edge-duplicate", "graph.edges[4]", ("duplicate edge 1-2",), append("graph.edges", [2, 1])),
    Case("edge-not-a-pair", "graph.edges[0]", ("pair",), put("graph.edges[0]", [1, 2, 3])),
    Case("duplicate-agent-id", "agents[3].id", ("duplicate id 2", "agents[1]"), put("agents[3].id", 2)),
    # -- costs
    Case("cost-a-negative", "agents[2].cost.a", ("must be > 0 (got -0.1)",), put("agents[2].cost.a", -0.1),
         exact=f"error: {FILE}: agents[2].cost.a: must be > 0 (got -0.1)"),
    Case("cost-a-zero", "agents[0].cost.a", ("must be > 0",), put("agents[0].cost.a", 0.0)),
    Case("expr-nonconvex", "agents[1].cost.expr", ("not convex",),
         put("agents[1].cost", {"type": "expression", "expr": "cos(y) + 0.1 * y**2"})),
    Case("expr-python-import", "agents[1].cost.expr", ("'__import__' is not allowed",),
         put("agents[1].cost", {"type": "expression", "expr": "__import__('os')"})),
    Case("expr-python-attribute", "agents[1].cost.expr", ("attribute",),
         put("agents[1].cost", {"type": "expression", "expr": "y.__class__"})),
    Case("expr-unknown-name", "agents[1].cost.expr", ("unknown name 'x'",),
         put("agents[1].cost", {"type": "expression", "expr": "x**2 + y**2"})),
    # -- time
    Case("dt-zero", "time.dt", ("must be > 0",), put("time.dt", 0.0)),
    Case("dt-negative", "time.dt", ("must be > 0",), put("time.dt", -0.01)),
    Case("t-final-not-multiple-of-dt", "time.t_final", ("multiple of dt",), put("time.t_final", 10.005)),
    Case("dt-subnormal", "time.t_final", ("too many steps",), put("time.dt", 5e-324)),
    # -- non-finite numbers (.nan / .inf in YAML)
    Case("nan-theta", "agents[0].plant.theta", ("must be finite", "nan"),
         text=replace_text("theta: 1.0", "theta: .nan")),
    Case("inf-gamma", "controller.gamma", ("must be finite", "inf"),
         text=replace_text("gamma: 1.0", "gamma: .inf")),
    Case("minus-inf-resource", "agents[3].resource", ("must be finite",), put("agents[3].resource", -math.inf)),
    # -- the observer
    Case("gain-wrong-length", "agents[2].observer.gain", ("agent 3", "must have 3 entries"),
         put("agents[2].observer.gain", [5.0, 6.51])),
    Case("gain-not-hurwitz", "agents[2].observer.gain", ("agent 3", "not Hurwitz"),
         put("agents[2].observer.gain", [0.0, 0.0, 0.0])),
    Case("gain-and-poles", "agents[2].observer.gain", ("agent 3", "not both"),
         put("agents[2].observer.poles", [-2.0, -3.0, -4.0])),
    Case("poles-unstable", "agents[2].observer.poles", ("agent 3", "< 0"),
         both(drop("agents[2].observer.gain"), put("agents[2].observer.poles", [1.0, -3.0, -4.0]))),
    Case("observer-frequency-repeated", "agents[2].observer.frequencies[1]", ("agent 3", "repeats", "unobservable"),
         put("agents[2].observer.frequencies", [2.0, 2.0])),
    Case("observer-frequency-zero", "agents[2].observer.frequencies[0]", ("agent 3", "frequency 0", "unobservable"),
         put("agents[2].observer.frequencies", [0.0])),
    Case("disturbance-frequency-zero", "agents[2].sensor.disturbance.terms[0].frequency",
         ("agent 3", "frequency 0", "unobservable"),
         put("agents[2].sensor.disturbance.terms[0].frequency", 0.0)),
    Case("disturbance-frequency-zero-default-observer", "agents[2].sensor.disturbance.terms[0].frequency",
         ("agent 3", "frequency 0", "unobservable"),
         both(drop("agents[2].observer"), put("agents[2].sensor.disturbance.terms[0].frequency", 0.0))),
    # -- YAML itself
    Case("yaml-syntax", None, ("invalid YAML at line 3, column 18", "mapping values are not allowed"),
         text=replace_text("description: base of the bad-input table", "description: base: of")),
    Case("yaml-duplicate-key", None, ("invalid YAML at line", "duplicate key 'name'"),
         text=lambda t: t + "name: again\n"),
    Case("yaml-unhashable-key", None, ("invalid YAML at line", "cannot be a key"),
         text=lambda t: t + "? [1, 2]\n: x\n"),
    Case("yaml-nested-too-deeply", None, ("invalid YAML", "nest"),
         text=lambda t: t + "deep: " + "[" * 5000 + "]" * 5000 + "\n"),
    Case("yaml-empty-file", None, ("must be a mapping",), text=lambda t: ""),
    # -- graph files
    Case("graph-file-missing", "graph", ("'nope.yaml' not found",), put("graph", "nope.yaml")),
    Case("graph-file-bad-edge", "edges[1]", ("unknown agent 9",), put("graph", "graphs/g.yaml"),
         files={"graphs/g.yaml": "edges:\n  - [1, 2]\n  - [2, 9]\n"}, file="graphs/g.yaml"),
    Case("graph-file-yaml-syntax", None, ("invalid YAML at line",), put("graph", "graphs/g.yaml"),
         files={"graphs/g.yaml": "edges: [[1, 2], [2, 3]\n"}, file="graphs/g.yaml"),
    # -- the top level
    Case("unknown-top-level-field", "controler", ("unknown field", "controller"), put("controler", {"gamma": 1.0})),
    Case("unknown-agent-field", "agents[1].sensr", ("unknown field", "sensor"), put("agents[1].sensr", {})),
    Case("unknown-field-with-newline", "'foo\\nbar'", ("unknown field",), put("foo\nbar", 1)),
    Case("name-uppercase", "name", ("[a-z][a-z0-9_]*", "'Inventory'"), put("name", "Inventory")),
    Case("description-not-text", "description", ("must be text",), put("description", 5)),
    Case("version-2", "version", ("unsupported version 2",), put("version", 2)),
    Case("agents-empty", "agents", ("non-empty list",), put("agents", [])),
    # -- initial states
    Case("initial-x-wrong-length", "agents[0].initial.x", ("must have 1 entries", "got 2"),
         put("agents[0].initial.x", [1.0, 2.0])),
    Case("initial-range-reversed", "initial.range", ("low < high",), put("initial.range", [6.0, 0.0])),
    Case("initial-range-too-wide", "initial.range", ("too wide",), put("initial.range", [-1e308, 1e308])),
    Case("initial-seed-negative", "initial.seed", ("non-negative integer",), put("initial.seed", -1)),
    # -- resources and plants
    Case("resource-unknown-word", "agents[1].resource", ("initial_output", "'initial_input'"),
         put("agents[1].resource", "initial_input")),
    Case("python-plant-no-module", "agents[0].plant.class", ("cannot import module 'no_such_module_for_passcoord'",),
         both(put("agents[0].plant", {"type": "python", "class": "no_such_module_for_passcoord:Plant"}),
              drop("agents[0].initial"))),
    Case("python-plant-raises", "agents[0].plant", ("RuntimeError", "boom in the user's own code"),
         both(put("agents[0].plant", {"type": "python", "class": "passcoord_test_boom_plant:Boom"}),
              drop("agents[0].initial")),
         files={"passcoord_test_boom_plant.py": BOOM_PLANT}),
    Case("python-plant-not-a-plant", "agents[0].plant.class", ("not a subclass of passcoord_ros.core.plants.Plant",
                                                               "nothing of it was called"),
         both(put("agents[0].plant", {"type": "python", "class": "passcoord_test_duck_plant:Duck"}),
              drop("agents[0].initial")),
         files={"passcoord_test_duck_plant.py": DUCK_PLANT}),
    Case("python-plant-stdlib-class", "agents[0].plant.class", ("no file subprocess.py in the scenario's directory",),
         both(put("agents[0].plant", {"type": "python", "class": "subprocess:Popen",
                                      "params": {"args": ["touch", "PWNED"]}}), drop("agents[0].initial"))),
    Case("python-plant-escapes-the-directory", "agents[0].plant.class", ("outside the scenario's directory",),
         both(put("agents[0].plant", {"type": "python", "class": "escape:Plant"}), drop("agents[0].initial")),
         files={"escape.py": "@/etc/hostname"}),
    Case("python-plant-path-module", "agents[0].plant.class", ("not a dotted name",),
         both(put("agents[0].plant", {"type": "python", "class": "../x:Plant"}), drop("agents[0].initial"))),
    Case("nonminimum-phase-eps-zero", "agents[0].plant.eps[2]", ("must be > 0",),
         put("agents[0].plant", {"type": "nonminimum_phase", "eps": [1.0, 1.0, 0.0, 1.0, 1.0]})),
]


def write_case(case: Case, tmp_path: Path) -> Path:
    data = base_scenario()
    if case.mutate:
        case.mutate(data)
    text = yaml.safe_dump(data, sort_keys=False)
    if case.text:
        text = case.text(text)
    path = tmp_path / FILE
    path.write_text(text, encoding="utf-8")
    for name, content in case.files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        if content.startswith("@"):          # a symlink to the named path
            (tmp_path / name).symlink_to(content[1:])
        else:
            (tmp_path / name).write_text(content, encoding="utf-8")
    return path


def check_one_line(err: str, case: Case) -> str:
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1, f"expected one stderr line, got {len(lines)}:\n{err}"
    line = lines[0]
    prefix = f"error: {case.file}: " + (f"{case.field}: " if case.field is not None else "")
    assert line.startswith(prefix), f"{line!r} does not start with {prefix!r}"
    for fragment in case.fragments:
        assert fragment in line[len(prefix):], f"{fragment!r} not in {line!r}"
    if case.exact is not None:
        assert line == case.exact
    return line


def test_the_base_scenario_is_valid(tmp_path, capsys):
    path = tmp_path / FILE
    path.write_text(yaml.safe_dump(base_scenario(), sort_keys=False))
    assert main(["check", str(path)]) == 0
    out, err = capsys.readouterr()
    assert "error" not in err
    assert "valid" in out


def test_every_field_of_the_base_scenario_has_a_bad_case_of_its_own():
    """Each top-level field, each section's fields and each field of an agent is broken by some case."""
    assert len({c.id for c in CASES}) == len(CASES)          # pytest would make a repeated id unique
    broken = {c.field for c in CASES if c.field}
    base = base_scenario()
    wanted = set(base)
    wanted |= {f"{name}.{key}" for name, section in base.items() if isinstance(section, dict) for key in section}
    wanted |= {f"agents[].{key}" for agent in base["agents"] for key in agent}
    found = {re.sub(r"\[\d+\]", "[]", f) for f in broken}
    covered = {w for w in wanted if any(f == w or f.startswith((w + ".", w + "[")) for f in found)}
    assert covered == wanted, sorted(wanted - covered)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_scenario_is_one_line_exit_2(case, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a relative graph path must be resolved against the file, wherever we are
    path = write_case(case, tmp_path)
    rc = main(["check", str(path)])
    out, err = capsys.readouterr()
    assert rc == 2, err
    assert "Traceback" not in out
    check_one_line(err, case)


def test_a_file_that_does_not_exist(tmp_path, capsys):
    assert main(["check", str(tmp_path / "nope.yaml")]) == 2
    _, err = capsys.readouterr()
    assert err.splitlines() == ["error: nope.yaml: no such file"]


@pytest.mark.parametrize("command", ["optimum", "simulate"])
def test_other_commands_refuse_the_same_file(command, tmp_path, capsys):
    case = next(c for c in CASES if c.id == "cost-a-negative")
    path = write_case(case, tmp_path)
    assert main([command, str(path), "--json"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert check_one_line(err, case) == case.exact


def test_the_real_command_refuses_a_bad_file(tmp_path):
    case = next(c for c in CASES if c.id == "disturbance-frequency-zero")
    path = write_case(case, tmp_path)
    proc = subprocess.run([sys.executable, "-m", "passcoord_ros.cli", "check", str(path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    check_one_line(proc.stderr, case)


# ----------------------------------------------------------------- bad command lines

@pytest.fixture
def scenario_file(tmp_path) -> Path:
    path = tmp_path / "x.yaml"
    path.write_text(yaml.safe_dump(base_scenario(), sort_keys=False))
    return path


BAD_FLAGS = {
    "t-final-negative": (["simulate", "{x}", "--t-final", "-1"], "--t-final"),
    "t-final-not-a-number": (["simulate", "{x}", "--t-final", "soon"], "--t-final"),
    "t-final-not-multiple-of-dt": (["simulate", "{x}", "--t-final", "1.005"], "--t-final"),
    "t-final-too-many-steps": (["simulate", "{x}", "--t-final", "1e308"], "--t-final"),
    "scheme-unknown": (["simulate", "{x}", "--scheme", "euler"], "euler"),
    "subcommand-unknown": (["frobnicate", "{x}"], "frobnicate"),
    "no-subcommand": ([], "passcoord"),
    "domain-id-out-of-range": (["spawn", "{x}", "--domain-id", "999"], "999"),
    "priority-in-lockstep": (["spawn", "{x}", "--priority", "5"], "--priority: realtime only"),
    "priority-out-of-range": (["spawn", "{x}", "--mode", "realtime", "--priority", "100"], "--priority"),
    "plot-missing-csv": (["plot", "{dir}/missing.csv", "-o", "{dir}/x.png"], "missing.csv"),
    "plot-without-output": (["plot", "{dir}/missing.csv"], "-o"),
    "unknown-flag": (["check", "{x}", "--verbose"], "--verbose"),
}


@pytest.mark.parametrize("argv,fragment", BAD_FLAGS.values(), ids=BAD_FLAGS.keys())
def test_bad_command_line_is_one_line_exit_2(argv, fragment, scenario_file, capsys):
    argv = [a.format(x=scenario_file, dir=scenario_file.parent) for a in argv]
    rc = main(argv)
    out, err = capsys.readouterr()
    assert rc == 2, err
    assert out == ""
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ")
    assert fragment in lines[0]
    assert not (scenario_file.parent / "x.png").exists()


def test_a_python_plant_naming_a_standard_library_class_runs_nothing(tmp_path):
    """``subprocess:Popen`` with ``params: {args: [...]}`` would run a command if it were ever called."""
    import subprocess
    import sys
    data = base_scenario()
    data["agents"][0]["plant"] = {"type": "python", "class": "subprocess:Popen",
                                  "params": {"args": ["touch", str(tmp_path / "PWNED")]}}
    data["agents"][0].pop("initial", None)
    path = tmp_path / FILE
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    for cmd in ("check", "optimum", "simulate"):
        proc = subprocess.run([sys.executable, "-m", "passcoord_ros.cli", cmd, str(path)], cwd=tmp_path,
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and "no file subprocess.py" in proc.stderr, proc.stderr
        assert len(proc.stderr.splitlines()) == 1
    assert not (tmp_path / "PWNED").exists()


def test_a_python_plant_from_the_scenarios_own_tree_is_loaded(tmp_path):
    """Dotted names are files below the scenario: ``plants.tank:Tank`` is ``plants/tank.py``."""
    from passcoord_ros.core.scenario import load_scenario
    (tmp_path / "plants").mkdir()
    (tmp_path / "plants" / "tank.py").write_text(TANK_PLANT)
    data = base_scenario()
    data["agents"][0]["plant"] = {"type": "python", "class": "plants.tank:Tank", "params": {"theta": 2.0}}
    data["agents"][0].pop("initial", None)
    path = tmp_path / FILE
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    scn = load_scenario(path)
    plant = scn.agent(scn.ids[0]).plant
    assert type(plant).__name__ == "Tank" and plant.theta == 2.0
    assert plant.dynamics([1.0], 0.5)[0] == -2.0 * 1.0 + 0.5     # the file's own law


TANK_PLANT = """
import numpy as np
from passcoord_ros.core.plants import Plant


class Tank(Plant):
    n_states = 1
    lipschitz = 1.0

    def __init__(self, theta=1.0):
        self.theta = theta

    def dynamics(self, x, u):
        return np.array([-self.theta * x[0] + u])

    def output(self, x):
        return float(x[0])

    def steady_state(self, r):
        return np.array([r]), self.theta * r

    def steady_input(self, r):
        return self.theta * r

    def describe(self):
        return f"tank(theta={self.theta:g})"
"""
