"""The scenario loader: one YAML file in, a validated :class:`Scenario` out.

Everything is checked before anything runs. Any problem becomes one
:class:`ScenarioError` whose text names the file, the field's path and what
is wrong, e.g. ``inventory.yaml: agents[2].cost.a: must be > 0 (got -0.1)``.
"""
from __future__ import annotations

import errno
import math
import re
import stat
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .agent import AgentModel
from .costs import make_cost
from .errors import ModelError, ScenarioError
from .graph import Graph, graph_from_edges
from .observer import Observer, check_gain, design_gain, format_eigenvalues
from .optimum import Optimum, solve_optimum
from .params import check_number, mapping, no_unknown, number_list
from .plants import check_steady_state, make_plant
from .sensor import Disturbance, Sensor, make_disturbance
from .stability import check_nyquist, stability_report
from .usercode import UserCodeError, validating

NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")
TOP_FIELDS = ("version", "name", "description", "graph", "time", "controller", "initial",
              "convergence", "agents")
AGENT_FIELDS = ("id", "plant", "cost", "resource", "initial", "sensor", "observer")
MAX_STEPS = 50_000_000
#: Scenario and graph files are read whole, so they are refused beyond this (1024 agents take ~0.4 MB).
MAX_FILE_BYTES = 1 << 20
#: The largest network a scenario may describe: simulate runs it in minutes, spawn on a few cores
#: (30 processes of up to 64 agents on a 2-core machine; see the README's performance section).
MAX_AGENTS = 1024


@dataclass(frozen=True)
class AgentCheck:
    """Per-agent facts that ``passcoord check`` reports."""

    M: float
    h: float
    gain_bound: float           # (1 + M) / h
    eigenvalues: np.ndarray


@dataclass(frozen=True)
class Scenario:
    """A validated scenario: the network, its agents' models, their initial states.

    Build one with :func:`load_scenario` (a YAML file) or :func:`scenario_from_dict`;
    both validate everything. ``gamma`` and ``regulator`` live here only: the agents'
    models follow them, so ``dataclasses.replace(scn, gamma=50.0)`` is a scenario with
    gamma = 50 (:meth:`with_t_final` changes the horizon).
    """

    path: Path | None          # the file it came from (None: built in code)
    name: str
    description: str
    graph: Graph
    dt: float
    t_final: float
    gamma: float
    regulator: bool
    seed: int
    initial_range: tuple[float, float]
    tolerance: float
    agents: tuple[AgentModel, ...]
    initial: dict[int, np.ndarray]
    checks: dict[int, AgentCheck]
    warnings: tuple[str, ...] = field(default=())
    raw: dict = field(default_factory=dict, repr=False, compare=False)   # the validated input, for save()

    def __post_init__(self) -> None:
        synced = tuple(a if (a.gamma, a.regulator) == (self.gamma, self.regulator)
                       else replace(a, gamma=float(self.gamma), regulator=bool(self.regulator)) for a in self.agents)
        object.__setattr__(self, "agents", synced)

    def save(self, path: str | Path) -> Path:
        """Write the scenario as a YAML file (what ``passcoord`` and spawn read)."""
        import copy
        raw = copy.deepcopy(self.raw)
        raw["controller"] = dict(raw.get("controller", {}), gamma=float(self.gamma), regulator=bool(self.regulator))
        raw["time"] = dict(raw.get("time", {}), dt=float(self.dt), t_final=float(self.t_final))
        path = Path(path)
        path.write_text(yaml.safe_dump(raw, sort_keys=False), encoding="utf-8")
        return path

    @property
    def ids(self) -> tuple[int, ...]:
        """The agents' ids, in ascending order."""
        return tuple(a.id for a in self.agents)

    @property
    def steps(self) -> int:
        """Steps of the horizon, t_final / dt."""
        return int(round(self.t_final / self.dt))

    def agent(self, agent_id: int) -> AgentModel:
        """The model of agent ``agent_id``."""
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise KeyError(agent_id)

    @cached_property
    def optimum(self) -> Optimum:
        """y* of the whole network (computed once)."""
        return solve_optimum([a.cost for a in self.agents], [a.sensor.d0 for a in self.agents])

    def optimum_of(self, active: set[int] | None = None) -> tuple[dict[int, float], list[list[int]]]:
        """y* of the agents in ``active`` (all by default), per connected component.

        When agents leave, the rest may split: each component then conserves its
        own sum of d_i^0 and converges to its own optimum, which is what this gives.
        """
        if active is None or set(active) == set(self.ids):
            return dict(zip(self.ids, self.optimum.y_star)), [list(self.ids)]
        graph = self.graph.without(set(self.ids) - set(active))
        y_star: dict[int, float] = {}
        comps = graph.components()
        for comp in comps:
            agents = [self.agent(i) for i in comp]
            opt = solve_optimum([a.cost for a in agents], [a.sensor.d0 for a in agents])
            y_star.update(zip(comp, (float(v) for v in opt.y_star)))
        return y_star, comps

    def with_t_final(self, t_final: float | None) -> "Scenario":
        """The same scenario with another horizon (None: unchanged); checked like the file's."""
        if t_final is None:
            return self
        return replace(self, t_final=_check_horizon(t_final, self.dt, "--t-final"))


def _check_horizon(t_final: float, dt: float, field_name: str) -> float:
    t_final = check_number(t_final, field_name, positive=True)
    steps = t_final / dt
    if not math.isfinite(steps):
        raise ModelError(field_name, f"needs too many steps of dt = {dt:g}; at most {MAX_STEPS} are allowed")
    if abs(steps - round(steps)) > 1e-6 * max(1.0, steps) or round(steps) < 1:
        raise ModelError(field_name, f"must be a positive multiple of dt = {dt:g} (got {t_final:g})")
    if round(steps) > MAX_STEPS:
        raise ModelError(field_name, f"needs {round(steps)} steps; at most {MAX_STEPS} are allowed")
    return t_final


_SAFE = getattr(yaml, "CSafeLoader", yaml.SafeLoader)   # libyaml's parser when the wheel has it


class _UniqueKeyLoader(_SAFE):
    """SafeLoader that refuses a mapping with a repeated key (YAML keeps the last silently)."""


def _construct_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            hash(key)
        except TypeError:
            raise yaml.constructor.ConstructorError(None, None, f"a {type(key).__name__} cannot be a key",
                                                    key_node.start_mark) from None
        if key in seen:
            raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", key_node.start_mark)
        seen.add(key)
    return _SAFE.construct_mapping(loader, node, deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def regular_file_problem(path: Path) -> str | None:
    """What keeps ``path`` from being read as a scenario or graph file, or None."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return "no such file" if not path.is_symlink() else "a dangling symlink"
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return "a symlink loop"
        return f"cannot read: {exc.strerror or exc}"
    for test, what in _KINDS:
        if test(st.st_mode):
            return f"is {what}, not a regular file"
    if st.st_size > MAX_FILE_BYTES:
        return f"is {st.st_size} bytes; scenario and graph files are at most {MAX_FILE_BYTES} bytes"
    return None


def read_yaml(path: Path, display: str) -> Any:
    """Parse a scenario or graph file, one :class:`ScenarioError` on bad YAML."""
    problem = regular_file_problem(path)
    if problem:
        raise ScenarioError(display, "", problem)
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
        if len(data) > MAX_FILE_BYTES:
            raise ScenarioError(display, "", f"is larger than {MAX_FILE_BYTES} bytes")
        text = data.decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(display, "", f"cannot read: {exc}") from None
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ScenarioError(display, "", f"invalid YAML{where}: {problem}") from None
    except RecursionError:
        raise ScenarioError(display, "", "invalid YAML: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer literal too long to convert
        raise ScenarioError(display, "", f"invalid YAML: {exc}") from None


def _positive_int(value: Any, field_name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ModelError(field_name, f"must be a positive integer (got {value!r})")
    return value


def _section(raw: dict, key: str, allowed: tuple[str, ...], required: bool = False) -> dict:
    if key not in raw:
        if required:
            raise ModelError(key, "missing")
        return {}
    sec = mapping(raw[key], key)
    try:
        no_unknown(sec, allowed)
    except ModelError as exc:
        raise exc.under(key) from None
    return sec


def _required_number(sec: dict, key: str, where: str, **kw) -> float:
    if key not in sec:
        raise ModelError(f"{where}.{key}", "missing (a number)")
    return check_number(sec[key], f"{where}.{key}", **kw)


def _load_graph(raw: dict, base: Path, ids: list[int]) -> Graph:
    if "graph" not in raw:
        raise ModelError("graph", "missing (an edges: list, or the path of a graph file)")
    spec = raw["graph"]
    if isinstance(spec, str):
        gpath = base / spec
        problem = regular_file_problem(gpath)
        if problem == "no such file":
            raise ModelError("graph", f"graph file {spec!r} not found (looked for {str(gpath.absolute())!r})")
        if problem:
            raise ModelError("graph", f"graph file {spec!r}: {problem}")
        data = read_yaml(gpath, spec)
        if not isinstance(data, dict) or "edges" not in data:
            raise ScenarioError(spec, "edges", "missing (a graph file holds an edges: list at its top level)")
        try:
            no_unknown(data, ("edges", "description"))
            return graph_from_edges(data["edges"], ids)
        except ModelError as exc:
            raise ScenarioError(spec, exc.field, exc.message) from None
    spec = mapping(spec, "graph")
    try:
        no_unknown(spec, ("edges",))
        if "edges" not in spec:
            raise ModelError("edges", "missing")
        return graph_from_edges(spec["edges"], ids)
    except ModelError as exc:
        raise exc.under("graph") from None


def _observer(spec: dict, dist: Disturbance, agent_id: int, warnings: list[str]) -> tuple[Observer, np.ndarray]:
    no_unknown(spec, ("frequencies", "gain", "poles", "compensate_from"))
    if "frequencies" in spec:
        freqs = tuple(number_list(spec["frequencies"], "frequencies"))
        origin = "frequencies"
    else:
        freqs = tuple(dict.fromkeys(dist.frequencies))
        origin = None
    try:
        if "gain" in spec and "poles" in spec:
            raise ModelError("gain", "give gain or poles, not both")
        if "gain" in spec:
            gain = np.array(number_list(spec["gain"], "gain"))
            eig = check_gain(freqs, gain)
        else:
            poles = np.array(number_list(spec["poles"], "poles")) if "poles" in spec else None
            gain = design_gain(freqs, poles)
            eig = np.linalg.eigvals(Observer(freqs, gain).A)
    except ModelError as exc:
        msg = f"agent {agent_id}: {exc.message}"
        if exc.field.startswith("frequencies") and origin is None:
            n = int(exc.field[len("frequencies["):-1])
            n = dist.frequencies.index(freqs[n])
            raise ModelError(f"sensor.disturbance.terms[{n}].frequency", msg + " (the observer takes the "
                             "disturbance's frequencies by default)") from None
        raise ModelError(f"observer.{exc.field}", msg) from None
    missing = [w for w in dist.frequencies if w not in freqs]
    if missing:
        warnings.append(f"agent {agent_id}: the observer does not know disturbance frequency "
                        f"{', '.join(f'{w:g}' for w in missing)}: it will not be rejected")
    comp = check_number(spec.get("compensate_from", 0.0), "compensate_from", nonnegative=True)
    return Observer(freqs, gain, comp), eig


def _runs_user_code(spec: Any) -> bool:
    """Whether a plant spec is a python plant, or a topic plant whose model is one."""
    model = spec.get("model") if isinstance(spec, dict) else None
    return isinstance(spec, dict) and (spec.get("type") == "python" or _runs_user_code(model))


def _label_user_code(plant, agent_id: int) -> None:
    """Name the agent in what the watchdog says of a python plant's code (see :mod:`.usercode`)."""
    for p in (plant, getattr(plant, "model", None)):
        if p is not None and hasattr(type(p), "_passcoord_budget"):
            p._passcoord_label = f"agent {agent_id}'s plant"


def _agent_plant(spec: dict, base: Path, agent_id: int):
    try:
        plant = make_plant(spec["plant"], base)
        _label_user_code(plant, agent_id)
        check_steady_state(plant)
    except ModelError as exc:
        if _runs_user_code(spec["plant"]):      # the one line names the agent, as a run's failure would
            exc = ModelError(exc.field, f"agent {agent_id}: {exc.message}")
        raise exc.under("plant") from None
    return plant


def _check_sampling(spec: dict, dist: Disturbance, dt: float, agent_id: int) -> None:
    """Every sinusoid's frequency, the disturbance's and the observer's, below the Nyquist rate of dt."""
    for n, w in enumerate(dist.frequencies):
        check_nyquist(w, dt, f"sensor.disturbance.terms[{n}].frequency", agent_id)
    given = mapping(spec.get("observer", {}), "observer").get("frequencies")
    for n, w in enumerate(given if isinstance(given, list) else ()):
        if isinstance(w, (int, float)) and not isinstance(w, bool) and w > 0:
            check_nyquist(float(w), dt, f"observer.frequencies[{n}]", agent_id)


def _given_initial(spec: dict, n_states: int, obs_dim: int) -> dict[str, Any]:
    init = _section(spec, "initial", ("x", "lambda", "z", "eta"))
    given: dict[str, Any] = {}
    if "x" in init:
        given["x"] = number_list(init["x"], "initial.x", n_states)
    for key in ("lambda", "z"):
        if key in init:
            given[key] = check_number(init[key], f"initial.{key}")
    if "eta" in init:
        given["eta"] = number_list(init["eta"], "initial.eta", obs_dim)
    return given


def _agent(raw: Any, base: Path, warnings: list[str], dt: float) -> dict:
    spec = mapping(raw, "")
    no_unknown(spec, AGENT_FIELDS)
    for key in ("id", "plant", "cost", "resource"):
        if key not in spec:
            raise ModelError(key, "missing")
    agent_id = _positive_int(spec["id"], "id")
    plant = _agent_plant(spec, base, agent_id)
    try:
        cost = make_cost(mapping(spec["cost"], ""))
    except ModelError as exc:
        raise exc.under("cost") from None
    resource = spec["resource"]
    if resource != "initial_output":
        if isinstance(resource, str):
            raise ModelError("resource", f"must be a number or the word initial_output (got {resource!r})")
        resource = check_number(resource, "resource")
    sensor = _section(spec, "sensor", ("disturbance",))
    try:
        dist = make_disturbance(sensor["disturbance"]) if "disturbance" in sensor else Disturbance()
    except ModelError as exc:
        raise ModelError(exc.field, f"agent {agent_id}: {exc.message}").under("sensor.disturbance") from None
    _check_sampling(spec, dist, dt, agent_id)
    try:
        observer, eig = _observer(mapping(spec.get("observer", {}), ""), dist, agent_id, warnings)
    except ModelError as exc:
        known = exc.field.startswith(("sensor.", "observer."))
        raise (exc if known else exc.under("observer")) from None
    given = _given_initial(spec, plant.n_states, observer.dim)
    lo, hi = cost.curvature_bounds()
    return dict(id=agent_id, plant=plant, cost=cost, resource=resource, dist=dist, observer=observer,
                eig=eig, given=given, h=lo)


def _build(raw: Any, path: Path | None, base: Path) -> Scenario:
    with validating():
        return _validated(raw, path, base)


def _header(raw: dict) -> tuple[str, str]:
    """The file's version (checked), name and description."""
    if "version" not in raw:
        raise ModelError("version", "missing (this reader knows version 1)")
    if raw["version"] != 1 or isinstance(raw["version"], bool):
        raise ModelError("version", f"unsupported version {raw['version']!r} (this reader knows version 1)")
    name = raw.get("name")
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise ModelError("name", f"must match [a-z][a-z0-9_]* (it is also the ROS namespace), got {name!r}")
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise ModelError("description", "must be text")
    return name, description


def _time_and_controller(raw: dict) -> tuple[float, float, float, bool]:
    time = _section(raw, "time", ("dt", "t_final"), required=True)
    dt = _required_number(time, "dt", "time", positive=True)
    if "t_final" not in time:
        raise ModelError("time.t_final", "missing (a number)")
    t_final = _check_horizon(time["t_final"], dt, "time.t_final")
    ctrl = _section(raw, "controller", ("gamma", "regulator"), required=True)
    gamma = _required_number(ctrl, "gamma", "controller", positive=True)
    regulator = ctrl.get("regulator", True)
    if not isinstance(regulator, bool):
        raise ModelError("controller.regulator", f"must be true or false (got {regulator!r})")
    return dt, t_final, gamma, regulator


def _initial_and_tolerance(raw: dict) -> tuple[int, tuple[float, float], float]:
    init = _section(raw, "initial", ("seed", "range"))
    seed = init.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ModelError("initial.seed", f"must be a non-negative integer (got {seed!r})")
    rng_range = tuple(number_list(init.get("range", [0.0, 1.0]), "initial.range", 2))
    if not rng_range[0] < rng_range[1]:
        raise ModelError("initial.range", f"must be [low, high] with low < high (got {list(rng_range)})")
    if not math.isfinite(rng_range[1] - rng_range[0]):
        raise ModelError("initial.range", f"is too wide: high - low overflows (got {list(rng_range)})")
    conv = _section(raw, "convergence", ("tolerance",))
    tolerance = check_number(conv.get("tolerance", 1e-3), "convergence.tolerance", positive=True)
    return seed, rng_range, tolerance


def _parts(raw: dict, base: Path, warnings: list[str], dt: float) -> list[dict]:
    """Every agent's validated parts, in id order (``index``: its place in the file)."""
    agents_raw = raw.get("agents")
    if not isinstance(agents_raw, list) or not agents_raw:
        raise ModelError("agents", "must be a non-empty list of agents")
    if len(agents_raw) > MAX_AGENTS:
        raise ModelError("agents", f"{len(agents_raw)} agents; at most {MAX_AGENTS} are supported")
    parts = []
    seen: dict[int, int] = {}
    for n, item in enumerate(agents_raw):
        try:
            part = _agent(item, base, warnings, dt)
        except ModelError as exc:
            raise exc.under(f"agents[{n}]") from None
        if part["id"] in seen:
            raise ModelError(f"agents[{n}].id", f"duplicate id {part['id']} (also agents[{seen[part['id']]}])")
        seen[part["id"]] = n
        part["index"] = n
        parts.append(part)
    return sorted(parts, key=lambda p: p["id"])


def _model(p: dict, rng, rng_range, gamma: float, regulator: bool, graph: Graph, dt: float, t_final: float,
           warnings: list[str]) -> tuple[AgentModel, np.ndarray, AgentCheck]:
    """Agent ``p``'s model, initial state and check facts; refused if its sampled step is unstable."""
    plant, obs, g = p["plant"], p["observer"], p["given"]
    lo, hi = rng_range
    x = rng.uniform(lo, hi, plant.n_states)
    lam, z = rng.uniform(lo, hi, 2)
    eta = rng.uniform(lo, hi, obs.dim)
    x = np.array(g.get("x", x), dtype=float)
    lam, z = g.get("lambda", float(lam)), g.get("z", float(z))
    eta = np.array(g.get("eta", eta), dtype=float)
    try:
        d0 = plant.output(x) if p["resource"] == "initial_output" else p["resource"]
        model = AgentModel(p["id"], plant, p["cost"], Sensor(float(d0), p["dist"]), obs, gamma,
                           regulator, graph.neighbours(p["id"]))
        unstable, undecided = stability_report(model, dt, t_final)
        m = float(plant.lipschitz)
    except UserCodeError as exc:
        raise ModelError(f"agents[{p['index']}].plant", f"agent {p['id']}: linearizing the closed loop: "
                                                        f"{exc.message}") from None
    if undecided:
        warnings.append(undecided)
    if unstable:
        raise ModelError(f"agents[{p['index']}]", unstable[0].describe(dt))
    return model, model.pack(x, lam, z, eta), AgentCheck(m, p["h"], (1 + m) / p["h"], p["eig"])


def _validated(raw: Any, path: Path | None, base: Path) -> Scenario:
    raw = mapping(raw, "")
    no_unknown(raw, TOP_FIELDS)
    name, description = _header(raw)
    dt, t_final, gamma, regulator = _time_and_controller(raw)
    seed, rng_range, tolerance = _initial_and_tolerance(raw)
    warnings: list[str] = []
    parts = _parts(raw, base, warnings, dt)
    graph = _load_graph(raw, base, [p["id"] for p in parts])
    rng = np.random.default_rng(seed)
    initial: dict[int, np.ndarray] = {}
    agents, checks = [], {}
    for p in parts:
        model, initial[p["id"]], checks[p["id"]] = _model(p, rng, rng_range, gamma, regulator, graph, dt,
                                                          t_final, warnings)
        agents.append(model)
    bound = max(c.gain_bound for c in checks.values())
    if not gamma > bound and not all(a.plant.exponentially_passive for a in agents):
        warnings.append(f"gamma = {gamma:g} does not satisfy Theorem 1's sufficient condition "
                        f"gamma > max_i (1 + M_i) / h_i = {bound:.4g}; convergence is not guaranteed by it")
    return Scenario(path, name, description, graph, dt, t_final, gamma, regulator, seed, rng_range,
                    tolerance, tuple(agents), initial, checks, tuple(dict.fromkeys(warnings)), dict(raw))


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file.

    Parameters
    ----------
    path : str or Path
        The YAML file (format in ``docs/SCENARIO.md``); graph files and ``python``
        plant modules are looked up relative to its directory.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        Anything invalid; ``str(exc)`` is the one line ``FILE: FIELD: what``.

    Examples
    --------
    >>> from passcoord_ros import load_scenario
    >>> scn = load_scenario("config/inventory.yaml")
    >>> scn.ids, [round(float(v), 2) for v in scn.optimum.y_star]
    ((1, 2, 3, 4), [4.57, 2.41, 1.69, 1.33])
    """
    path = Path(path)
    display = path.name
    raw = read_yaml(path, display)
    try:
        return _build(raw, path.resolve(), path.resolve().parent)
    except ModelError as exc:
        raise ScenarioError(display, exc.field, exc.message) from None


def scenario_from_dict(raw: dict, base_dir: str | Path | None = None) -> Scenario:
    """Validate a scenario given as a dict, exactly as :func:`load_scenario` validates a file.

    Parameters
    ----------
    raw : dict
        The same structure as the YAML file (``version``, ``name``, ``graph``, ``time``, ...).
    base_dir : str or Path, optional
        Where a graph file or a ``python`` plant module named in ``raw`` is looked up
        (default: the current directory).

    Returns
    -------
    Scenario
        Its ``path`` is None; :meth:`Scenario.save` writes it to a file (spawn needs one).

    Raises
    ------
    ScenarioError
        Anything invalid, with the field's path (the file is shown as ``<dict>``).

    Examples
    --------
    >>> from passcoord_ros import scenario_from_dict
    >>> scn = scenario_from_dict({
    ...     "version": 1, "name": "pair", "graph": {"edges": [[1, 2]]}, "controller": {"gamma": 1.0},
    ...     "time": {"dt": 0.01, "t_final": 20.0},
    ...     "agents": [{"id": i, "plant": {"type": "integrator"}, "resource": float(i),
    ...                 "cost": {"type": "quadratic", "a": 1.0}} for i in (1, 2)]})
    >>> [round(float(v), 3) for v in scn.optimum.y_star]
    [1.5, 1.5]
    """
    base = Path(base_dir).resolve() if base_dir is not None else Path.cwd()
    try:
        return _build(raw, None, base)
    except ModelError as exc:
        raise ScenarioError("<dict>", exc.field, exc.message) from None


def convergence_result(scn: Scenario) -> str:
    """Which of the paper's results gives convergence here, in one line."""
    bound = max(c.gain_bound for c in scn.checks.values())
    theorem = f"Theorem 1's gain condition gamma > max_i (1 + M_i) / h_i: {scn.gamma:g} > {bound:.4g}"
    if all(a.plant.exponentially_passive for a in scn.agents):
        return (f"convergence: Corollary 1 applies (every plant is exponentially passive): any gamma > 0 "
                f"({theorem}: {'holds' if scn.gamma > bound else 'not needed'})")
    if scn.gamma > bound:
        return f"convergence: {theorem}: holds"
    return f"convergence: {theorem}: FAILS (a sufficient condition only: convergence is not guaranteed)"


def describe_checks(scn: Scenario) -> str:
    """The per-agent table of ``passcoord check``."""
    rows = [("agent", "plant", "cost", "M_i", "h_i", "(1+M_i)/h_i", "d_i^0", "observer eig(S - L D)")]
    for a in scn.agents:
        c = scn.checks[a.id]
        rows.append((str(a.id), a.plant.describe(), a.cost.describe(), f"{c.M:.4g}", f"{c.h:.4g}",
                     f"{c.gain_bound:.4g}", f"{a.sensor.d0:.6g}", format_eigenvalues(c.eigenvalues)))
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in rows]
    lines.append("")
    lines.append(convergence_result(scn))
    lines.append(f"graph: {len(scn.ids)} agents, {len(scn.graph.edges)} edges, "
                 f"algebraic connectivity {scn.graph.algebraic_connectivity():.4g}")
    lines.append(f"time: dt = {scn.dt:g} s, t_final = {scn.t_final:g} s ({scn.steps} steps)")
    return "\n".join(lines)
