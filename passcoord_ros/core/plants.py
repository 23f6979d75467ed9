"""Agent plants x' = g(x, u), y = h(x), with their steady-state maps.

Every plant also knows its regulator map r -> (x(r), u(r)) of Assumption 3,
the Lipschitz constant M of u(.), and an incremental storage function V of
Assumption 4, which the tests use to check passivity on random samples.
"""
from __future__ import annotations

import hashlib
import importlib.util
import math
import sys
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any, ClassVar, Mapping

import numpy as np

from .errors import ModelError
from .params import mapping, no_unknown, number, number_list
from .usercode import DEFAULT_BUDGET_S, MAX_BUDGET_S, UserCodeError, call, guarded_class


class Plant(ABC):
    """A scalar-input scalar-output passive plant."""

    kind: ClassVar[str] = "plant"
    n_states: int = 1
    state_names: tuple[str, ...] = ("x",)
    #: True when dynamics() and output() only index x (x[0], unpacking), so the step may pass
    #: a list of floats instead of an array; a user plant gets arrays.
    takes_sequences: ClassVar[bool] = False
    #: Exponentially passive (V' <= -c V + (y - y*)(u - u*), c > 0): Corollary 1 then gives
    #: convergence for any gamma > 0, whatever Theorem 1's gain condition says.
    exponentially_passive: ClassVar[bool] = False
    #: The plant lives outside the agent (hardware, or a plant node): see :class:`ExternalPlant`.
    external: ClassVar[bool] = False

    @abstractmethod
    def dynamics(self, x: np.ndarray, u: float) -> np.ndarray:
        """Return x' = g(x, u)."""

    def output(self, x: np.ndarray) -> float:
        """Return y = h(x); the first state unless a plant says otherwise."""
        return float(x[0])

    @abstractmethod
    def steady_state(self, r: float) -> tuple[np.ndarray, float]:
        """(x(r), u(r)) with g(x(r), u(r)) = 0 and h(x(r)) = r."""

    def steady_input(self, r: float) -> float:
        """u(r), the regulator term added to the control law."""
        return self.steady_state(r)[1]

    @property
    @abstractmethod
    def lipschitz(self) -> float:
        """M: a Lipschitz constant of u(.) (Assumption 3)."""

    def storage(self, x: np.ndarray, x_star: np.ndarray) -> float | None:
        """An incremental storage function V(x, x*), or None if unknown."""
        return None

    def storage_gradient(self, x: np.ndarray, x_star: np.ndarray) -> np.ndarray | None:
        """The gradient of :meth:`storage` in x."""
        return None

    def describe(self) -> str:
        """The plant as ``check`` prints it."""
        return self.kind

    @classmethod
    def stacked(cls, plants: "list[Plant]") -> "Stacked | None":
        """These plants (all of this class) as one, vectorized over them; None if not supported.

        Per plant, a stacked plant must do exactly the floating-point operations of
        :meth:`dynamics`, :meth:`output` and :meth:`steady_input`, in the same order,
        so that a batch of agents steps to the same bits as each agent alone
        (:mod:`.batch`).
        """
        return None


class Stacked:
    """Plants of one class as arrays: ``x`` is a list of state rows, each an array over the plants."""

    def __init__(self, plants: "list[Plant]", **params) -> None:
        self.n = len(plants)
        for name, values in params.items():
            setattr(self, name, np.asarray(values, dtype=float))

    def output(self, x: list[np.ndarray]) -> np.ndarray:
        """Return y = h(x)."""
        return x[0]

    def dynamics(self, x: list[np.ndarray], u: np.ndarray) -> list[np.ndarray]:
        """Return x' = g(x, u), the law in the class docstring."""
        raise NotImplementedError

    def steady_input(self, r: np.ndarray) -> np.ndarray:
        """Return u(r), the regulator term."""
        raise NotImplementedError


class _StackedIntegrator(Stacked):
    def dynamics(self, x, u):
        return [u]

    def steady_input(self, r):
        return np.zeros_like(r)


class _StackedInventory(Stacked):
    def dynamics(self, x, u):
        return [self.neg_theta * x[0] + u - self.demand]

    def steady_input(self, r):
        return self.theta * r + self.demand


class _StackedChua(Stacked):
    def _nonlinearity(self, x1):
        return self.b * x1 + self.half_ab * (np.abs(x1 + self.c) - np.abs(x1 - self.c))

    def dynamics(self, x, u):
        x1, x2, x3 = x
        force = u + self._nonlinearity(x1)
        return [self.alpha * (x2 - x1 - self._nonlinearity(x1) + force), x1 - x2 + x3, self.neg_beta * x2]

    def steady_input(self, r):
        return r.copy()


class _StackedNonMinimumPhase(Stacked):
    def output(self, x):
        return x[2]

    def dynamics(self, x, u):
        z1, z2, xx = x
        z2c = z2 * z2 * z2
        return [self.e1 * z2c, self.neg_e2 * z1 + self.e3 * xx, self.neg_e4 * z2c - self.e5 * xx + u]

    def steady_input(self, r):
        return self.e5 * r


class Integrator(Plant):
    """x' = u, y = x: u(r) = 0, M = 0, V = (x - x*)^2 / 2."""

    kind = "integrator"
    takes_sequences = True

    def dynamics(self, x, u):
        """Return x' = g(x, u), the law in the class docstring."""
        return np.array([u])

    def steady_state(self, r):
        """Return (x(r), u(r)), the regulator map in the class docstring."""
        return np.array([r]), 0.0

    def steady_input(self, r):
        """Return u(r), the regulator term."""
        return 0.0

    @property
    def lipschitz(self):
        """M, a Lipschitz constant of u(.)."""
        return 0.0

    def storage(self, x, x_star):
        """The incremental storage V(x, x*) in the class docstring."""
        return 0.5 * float(x[0] - x_star[0]) ** 2

    def storage_gradient(self, x, x_star):
        """The gradient of :meth:`storage` in x."""
        return np.array([x[0] - x_star[0]])

    @classmethod
    def stacked(cls, plants):
        """These plants as one, vectorized over them (see :meth:`Plant.stacked`)."""
        return _StackedIntegrator(plants)


class Inventory(Plant):
    """Perishable inventory I' = -theta I + P - D (Section 5.1); y = I, u = P."""

    kind = "inventory"
    takes_sequences = True
    exponentially_passive = True    # V = (I - I*)^2 / 2: V' = -theta (I - I*)^2 + (I - I*)(u - u*)
    state_names = ("I",)

    def __init__(self, theta: float, demand: float) -> None:
        self.theta, self.demand = theta, demand

    def dynamics(self, x, u):
        """Return x' = g(x, u), the law in the class docstring."""
        return np.array([-self.theta * x[0] + u - self.demand])

    def steady_state(self, r):
        """Return (x(r), u(r)), the regulator map in the class docstring."""
        return np.array([r]), self.theta * r + self.demand

    def steady_input(self, r):
        """Return u(r), the regulator term."""
        return self.theta * r + self.demand

    @classmethod
    def stacked(cls, plants):
        """These plants as one, vectorized over them (see :meth:`Plant.stacked`)."""
        theta = [p.theta for p in plants]
        return _StackedInventory(plants, theta=theta, neg_theta=[-v for v in theta],
                                 demand=[p.demand for p in plants])

    @property
    def lipschitz(self):
        """M, a Lipschitz constant of u(.)."""
        return self.theta

    def storage(self, x, x_star):
        """The incremental storage V(x, x*) in the class docstring."""
        return 0.5 * float(x[0] - x_star[0]) ** 2

    def storage_gradient(self, x, x_star):
        """The gradient of :meth:`storage` in x."""
        return np.array([x[0] - x_star[0]])

    def describe(self):
        """The plant as ``check`` prints it."""
        return f"inventory(theta={self.theta:g}, demand={self.demand:g})"


class Chua(Plant):
    """Chua's circuit with the passivating feedback F = u + f(x1) (Section 5.2).

    The circuit is integrated as the paper writes it, with F computed inside;
    from u to y = x1 it is passive with u(r) = r, x(r) = (r, 0, -r), M = 1 and
    V = e1^2 / (2 alpha) + e2^2 / 2 + e3^2 / (2 beta). (The paper's V lacks the
    factor 1/2 and the square on e3; with them V' = -(e1 - e2)^2 + e1 (u - u*).)
    """

    kind = "chua"
    takes_sequences = True
    n_states = 3
    state_names = ("x1", "x2", "x3")

    def __init__(self, alpha: float = 9.0, beta: float = 100.0 / 7.0, a: float = -8.0 / 7.0,
                 b: float = -5.0 / 7.0, c: float = 1.0) -> None:
        self.alpha, self.beta, self.a, self.b, self.c = alpha, beta, a, b, c

    def nonlinearity(self, x1: float) -> float:
        """Chua's diode characteristic f(x1)."""
        return self.b * x1 + 0.5 * (self.a - self.b) * (abs(x1 + self.c) - abs(x1 - self.c))

    def dynamics(self, x, u):
        """Return x' = g(x, u), the law in the class docstring."""
        x1, x2, x3 = x
        force = u + self.nonlinearity(x1)
        return np.array([
            self.alpha * (x2 - x1 - self.nonlinearity(x1) + force),
            x1 - x2 + x3,
            -self.beta * x2,
        ])

    def steady_state(self, r):
        """Return (x(r), u(r)), the regulator map in the class docstring."""
        return np.array([r, 0.0, -r]), r

    def steady_input(self, r):
        """Return u(r), the regulator term."""
        return r

    @property
    def lipschitz(self):
        """M, a Lipschitz constant of u(.)."""
        return 1.0

    def storage(self, x, x_star):
        """The incremental storage V(x, x*) in the class docstring."""
        e = np.asarray(x) - np.asarray(x_star)
        return float(e[0] ** 2 / (2 * self.alpha) + e[1] ** 2 / 2 + e[2] ** 2 / (2 * self.beta))

    def storage_gradient(self, x, x_star):
        """The gradient of :meth:`storage` in x."""
        e = np.asarray(x) - np.asarray(x_star)
        return np.array([e[0] / self.alpha, e[1], e[2] / self.beta])

    def describe(self):
        """The plant as ``check`` prints it."""
        return f"chua(alpha={self.alpha:g}, beta={self.beta:g})"

    @classmethod
    def stacked(cls, plants):
        """These plants as one, vectorized over them (see :meth:`Plant.stacked`)."""
        return _StackedChua(plants, alpha=[p.alpha for p in plants], neg_beta=[-p.beta for p in plants],
                            b=[p.b for p in plants], c=[p.c for p in plants],
                            half_ab=[0.5 * (p.a - p.b) for p in plants])


class NonMinimumPhase(Plant):
    """z1' = e1 z2^3, z2' = -e2 z1 + e3 x, x' = -e4 z2^3 - e5 x + u, y = x (Section 5.3).

    u(r) = e5 r, x(r) = (e3 r / e2, 0, r), M = e5. Storage (derived here; the
    paper's version is not incremental and swaps e2 for e3 in the z2 term):
    V = e2 e4 / (2 e1 e3) (z1 - z1*)^2 + e4 / (4 e3) z2^4 + (x - x*)^2 / 2,
    for which V' = -e5 (x - x*)^2 + (x - x*)(u - u*).
    """

    kind = "nonminimum_phase"
    takes_sequences = True
    n_states = 3
    state_names = ("z1", "z2", "x")

    def __init__(self, eps: list[float] | None = None) -> None:
        self.eps = tuple(eps or (1.0, 1.0, 1.0, 1.0, 1.0))

    def output(self, x):
        """Return y = h(x)."""
        return float(x[2])

    def dynamics(self, x, u):
        """Return x' = g(x, u), the law in the class docstring."""
        e1, e2, e3, e4, e5 = self.eps
        z1, z2, xx = x
        z2c = z2 * z2 * z2
        return np.array([e1 * z2c, -e2 * z1 + e3 * xx, -e4 * z2c - e5 * xx + u])

    def steady_state(self, r):
        """Return (x(r), u(r)), the regulator map in the class docstring."""
        e1, e2, e3, e4, e5 = self.eps
        return np.array([e3 * r / e2, 0.0, r]), e5 * r

    def steady_input(self, r):
        """Return u(r), the regulator term."""
        return self.eps[4] * r

    @property
    def lipschitz(self):
        """M, a Lipschitz constant of u(.)."""
        return self.eps[4]

    def storage(self, x, x_star):
        """The incremental storage V(x, x*) in the class docstring."""
        e1, e2, e3, e4, _ = self.eps
        d = np.asarray(x) - np.asarray(x_star)
        return float(e2 * e4 / (2 * e1 * e3) * d[0] ** 2 + e4 / (4 * e3) * x[1] ** 4 + d[2] ** 2 / 2)

    def storage_gradient(self, x, x_star):
        """The gradient of :meth:`storage` in x."""
        e1, e2, e3, e4, _ = self.eps
        d = np.asarray(x) - np.asarray(x_star)
        return np.array([e2 * e4 / (e1 * e3) * d[0], e4 / e3 * x[1] ** 3, d[2]])

    def describe(self):
        """The plant as ``check`` prints it."""
        return "nonminimum_phase(eps=" + ", ".join(f"{e:g}" for e in self.eps) + ")"

    @classmethod
    def stacked(cls, plants):
        """These plants as one, vectorized over them (see :meth:`Plant.stacked`)."""
        e = [p.eps for p in plants]
        return _StackedNonMinimumPhase(plants, e1=[v[0] for v in e], neg_e2=[-v[1] for v in e],
                                       e3=[v[2] for v in e], neg_e4=[-v[3] for v in e], e5=[v[4] for v in e])


class ExternalPlant(Plant):
    """A plant outside the agent: it publishes y_i and takes u_i on topics.

    ``model`` is what is known of it: its steady-state maps, M_i, and, for a simulated
    stand-in (a plant node), its dynamics.
    """

    kind = "topic"
    external = True

    def __init__(self, model: Plant, output: str, input: str, simulated: bool, timeout: float) -> None:
        self.model, self.output_topic, self.input_topic = model, output, input
        self.simulated, self.timeout = simulated, timeout
        self.n_states = model.n_states
        self.state_names = model.state_names
        self.exponentially_passive = model.exponentially_passive

    def dynamics(self, x, u):
        """Return x' = g(x, u), the law in the class docstring."""
        return self.model.dynamics(x, u)

    def output(self, x) -> float:
        """Return y = h(x)."""
        return self.model.output(x)

    def steady_state(self, r):
        """Return (x(r), u(r)), the regulator map in the class docstring."""
        return self.model.steady_state(r)

    def steady_input(self, r) -> float:
        """Return u(r), the regulator term."""
        return self.model.steady_input(r)

    @property
    def lipschitz(self) -> float:
        """M, a Lipschitz constant of u(.)."""
        return self.model.lipschitz

    def describe(self) -> str:
        """The plant as ``check`` prints it."""
        return f"topic({self.model.describe()}{', simulated' if self.simulated else ''})"


PLANT_TYPES = ("integrator", "inventory", "chua", "nonminimum_phase", "python", "topic")
#: Topic names of an external plant are relative to the agent's namespace unless absolute.
_TOPIC_RE = __import__("re").compile(r"^/?[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*$")
#: What the agent model uses of a plant; a user class needs all of it.
PLANT_INTERFACE = ("dynamics", "steady_state", "steady_input", "output", "lipschitz", "n_states", "describe")


def _one_line(exc: object) -> str:
    """An exception of user code (or any text) as one line (error messages are one line)."""
    return " ".join(str(exc).split()) or type(exc).__name__


def _plugin_file(module_name: str, base_dir: Path | None) -> Path:
    """Find the file of a user's plant module.

    ``a.b`` is ``a/b.py`` (or ``a/b/__init__.py``) under the scenario's own directory,
    never a module found on ``sys.path`` (the standard library included).
    """
    if base_dir is None:
        raise ModelError("class", "a python plant needs a scenario file: its module is looked up beside it")
    parts = module_name.split(".")
    if not all(p.isidentifier() for p in parts):
        raise ModelError("class", f"module {module_name!r} is not a dotted name of Python identifiers")
    root = base_dir.resolve()
    for candidate in (root.joinpath(*parts).with_suffix(".py"), root.joinpath(*parts, "__init__.py")):
        try:
            real = candidate.resolve(strict=True)
        except (OSError, RuntimeError):
            continue
        if not real.is_relative_to(root):
            raise ModelError("class", f"module {module_name!r} resolves to {real}, outside the scenario's "
                                      f"directory {root}")
        if real.is_file():
            return real
    raise ModelError("class", f"cannot import module {module_name!r}: no file {'/'.join(parts)}.py in the "
                              f"scenario's directory {root} (a python plant's module must live there)")


def _user_plant(spec: Mapping[str, Any], base_dir: Path | None) -> Plant:
    """A plant class from a module file in the scenario's directory tree.

    Such a scenario is code: loading it runs the module. Nothing of the class is
    called before it is known to subclass :class:`Plant`.
    """
    no_unknown(spec, ("type", "class", "params", "budget"))
    budget = number(spec, "budget", DEFAULT_BUDGET_S, positive=True)
    if budget > MAX_BUDGET_S:
        raise ModelError("budget", f"must be at most {MAX_BUDGET_S:g} s (got {budget:g})")
    target = spec.get("class")
    if not isinstance(target, str) or target.count(":") != 1:
        raise ModelError("class", f"must be \"module:ClassName\" (got {target!r})")
    module_name, class_name = target.split(":")
    params = mapping(spec.get("params", {}), "params")
    path = _plugin_file(module_name, base_dir)
    unique = "passcoord_plugin_" + hashlib.sha256(str(path).encode()).hexdigest()[:16]
    module = sys.modules.get(unique)
    if module is None:
        try:
            loader_spec = importlib.util.spec_from_file_location(unique, path)
            module = importlib.util.module_from_spec(loader_spec)
            sys.modules[unique] = module
            call("the module", budget, loader_spec.loader.exec_module, module)
        except Exception as exc:  # the user's module: any import failure is a model error
            sys.modules.pop(unique, None)
            raise ModelError("class", f"cannot import module {module_name!r}: {_one_line(exc)}") from None
    cls = getattr(module, class_name, None) if class_name.isidentifier() else None
    if not isinstance(cls, type):
        raise ModelError("class", f"module {module_name!r} has no class {class_name!r}")
    if not issubclass(cls, Plant):
        raise ModelError("class", f"{target} is not a subclass of passcoord_ros.core.plants.Plant "
                                  f"(nothing of it was called)")
    try:
        plant = call(f"{class_name}(...)", budget, guarded_class(cls, budget, Plant), **params)
    except Exception as exc:
        args = ", ".join(_one_line(k) for k in params)
        why = exc.what if isinstance(exc, UserCodeError) else _one_line(exc)
        raise ModelError("params", f"{target}({args}) failed: {why}") from None
    for method in PLANT_INTERFACE:
        if not hasattr(type(plant), method) and method not in getattr(plant, "__dict__", {}):
            raise ModelError("class", f"{target} has no {method!r} (subclass passcoord_ros.core.plants.Plant)")
    return plant


def make_plant(spec: Any, base_dir: Path | None = None) -> Plant:
    """Build a plant from its scenario spec, e.g. ``{type: inventory, theta: 1, demand: 1}``."""
    spec = mapping(spec, "")
    kind = spec.get("type")
    if kind not in PLANT_TYPES:
        raise ModelError("type", f"unknown plant type {kind!r} (expected one of: {', '.join(PLANT_TYPES)})")
    if kind == "integrator":
        no_unknown(spec, ("type",))
        return Integrator()
    if kind == "inventory":
        no_unknown(spec, ("type", "theta", "demand"))
        return Inventory(number(spec, "theta", positive=True), number(spec, "demand"))
    if kind == "chua":
        no_unknown(spec, ("type", "alpha", "beta", "a", "b", "c"))
        d = Chua()
        return Chua(number(spec, "alpha", d.alpha, positive=True), number(spec, "beta", d.beta, positive=True),
                    number(spec, "a", d.a), number(spec, "b", d.b), number(spec, "c", d.c, positive=True))
    if kind == "topic":
        no_unknown(spec, ("type", "model", "output", "input", "simulated", "timeout"))
        if "model" not in spec:
            raise ModelError("model", "missing (the plant's model: its steady-state maps, and what a "
                                      "simulated stand-in runs)")
        inner = mapping(spec["model"], "model")
        if inner.get("type") == "topic":
            raise ModelError("model.type", "a topic plant's model cannot be a topic plant")
        try:
            model = make_plant(inner, base_dir)
        except ModelError as exc:
            raise exc.under("model") from None
        topics = {}
        for key, default in (("output", "plant/y"), ("input", "plant/u")):
            name = spec.get(key, default)
            if not isinstance(name, str) or not _TOPIC_RE.match(name):
                raise ModelError(key, f"must be a ROS topic name like {default!r} (got {name!r})")
            topics[key] = name
        simulated = spec.get("simulated", True)
        if not isinstance(simulated, bool):
            raise ModelError("simulated", f"must be true or false (got {simulated!r})")
        timeout = number(spec, "timeout", 5.0, positive=True)
        return ExternalPlant(model, topics["output"], topics["input"], simulated, timeout)
    if kind == "nonminimum_phase":
        no_unknown(spec, ("type", "eps"))
        eps = spec.get("eps", [1.0] * 5)
        values = number_list(eps, "eps", 5)
        for n, v in enumerate(values):
            if v <= 0:
                raise ModelError(f"eps[{n}]", f"must be > 0 (got {v:g})")
        return NonMinimumPhase(values)
    return _user_plant(spec, base_dir)


def check_steady_state(plant: Plant, r: float = 1.0) -> None:
    """Refuse a plant whose stated steady state is no equilibrium at r."""
    try:  # a user's plant may raise anything, or return anything
        x, u = plant.steady_state(r)
        x, u = np.asarray(x, dtype=float), float(u)
        residual = float(np.max(np.abs(plant.dynamics(x, u)))) if x.size else 0.0
        y = float(plant.output(x))
        n_states, lipschitz = int(plant.n_states), float(plant.lipschitz)
        if not isinstance(plant.describe(), str):
            raise TypeError("describe() must return a str")
    except UserCodeError as exc:
        raise ModelError("", f"checking the plant at r = {r:g}: {exc.message}") from None
    except Exception as exc:
        raise ModelError("", f"checking the plant at r = {r:g} failed: {type(exc).__name__}: "
                             f"{_one_line(exc)}") from None
    scale = 1.0 + abs(r) + abs(u)
    if not math.isfinite(residual) or residual > 1e-8 * scale or abs(y - r) > 1e-8 * scale:
        raise ModelError("", f"steady_state({r:g}) is not an equilibrium with output {r:g} "
                             f"(|g(x, u)| = {residual:.3g}, h(x) = {y:.6g})")
    if x.shape != (n_states,):
        raise ModelError("", f"steady_state returns {x.size} states, n_states is {n_states}")
    if not (math.isfinite(lipschitz) and lipschitz >= 0):
        raise ModelError("", f"lipschitz must be a finite number >= 0 (got {lipschitz:g})")
