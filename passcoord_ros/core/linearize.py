"""The network's one-step map linearized at its equilibrium, neighbours' values K steps old.

Agent i's step is s_i(k+1) = F_i(s_i(k), c_i), c_i the weighted sums of its
neighbours' (lambda_j, z_j) (:meth:`AgentModel.coupling`, :meth:`AgentModel.step`:
the functions the agent nodes call). With every neighbour value K steps old, the
network linearized at its equilibrium is

    s(k+1) = A s(k) + B p(k - K),    p(k) = P s(k)

A the agents' own Jacobians (neighbours held), B their response to the neighbours'
(lambda_j, z_j), P the map picking every (lambda_i, z_i). Appending the K delayed p
gives the augmented, companion-like matrix J_K of order n + 2NK
(:meth:`Linearization.augmented`); the loop is locally stable at K when every
eigenvalue of J_K, but those it has at every K (below), lies inside the unit circle
(:func:`spectral_radius`, a dense ``eig``: 0.1 s at order 400, about 1 s at 900).
By the Schur complement of the delay line,

    det(mu I - J_K) = mu^(2NK) det(mu I - A - mu^(-K) B P),

so J_K's nonzero eigenvalues are the roots of an n x n determinant: :func:`root_near`
follows one of them from K to K - 1 by Newton's method at the cost of a few n x n
solves (the margin's search uses it to guess where the dominant one crosses the circle).

Eigenvalues at mu = 1 are there for every K: the determinant above does not depend on K
at mu = 1. One is always there: the z's enter only as differences (z_i - z_j), so shifting
every z (and its delayed copies) by one constant is an equilibrium again
(:meth:`Linearization.augmented_neutral`); it moves no output. Others are modes a
plant's linearization leaves marginal (the non-minimum-phase plant's cubic zero
dynamics: z2^3 linearizes to 0), which the delay cannot reach either. They are counted
once at K = 0 (eigenvalues within ``UNIT_TOLERANCE`` of 1, :attr:`Linearization.unit`)
and the same number, those nearest to 1, is left out at every K.

The observer's state evolves on its own (eta' = (S - L D) eta + L d), so J_K is block
triangular in it: neither a disturbance nor the compensation switch moves an
eigenvalue. The linearization is therefore taken with the sensors undisturbed
(d_i = d_i^0), at the equilibrium the loop settles at: y* (with the regulator; the
baseline's own point without), x_i(y_i), the common lambda, z solving L z = d^0 - y
(mean 0), eta at its fixed point. A nonlinear plant is linearized at x_i(y_i).

The Jacobians are central finite differences of the step itself (relative step 1e-6,
as :mod:`.stability`): exact to rounding (~1e-11) for linear plants, with a truncation
error of order 1e-12 for smooth ones; the equilibrium's residual |F(s*) - s*| is
checked. Everything is deterministic: fixed points, fixed steps, no random start.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .agent import AgentModel, Coupling
from .errors import PasscoordError
from .optimum import solve_optimum
from .scenario import Scenario
from .sensor import Sensor
from .usercode import UserCodeError

#: Relative step of the central differences (as :mod:`.stability`).
FD_STEP = 1e-6
#: The equilibrium must be a fixed point of the step to this (relative to its size).
FIXED_POINT_TOLERANCE = 1e-9
#: An eigenvalue of J_0 this close to 1 is one of those J_K has at every K (see the module).
UNIT_TOLERANCE = 1e-6


class LinearizationError(PasscoordError):
    """The loop cannot be linearized at its equilibrium (its text is the one line shown)."""


@dataclass(frozen=True)
class Linearization:
    """The network's one-step map at its equilibrium: s' = A s + B p(k - K), p = P s.

    ``a`` (n, n), ``b`` (n, 2N), ``p`` (2N, n): columns of ``b`` and rows of ``p`` in
    the order (lambda_1, z_1, lambda_2, z_2, ...) of the agents in id order.
    ``neutral`` (n,) is the common z shift, ``equilibrium`` each agent's s*,
    ``residual`` max |F(s*) - s*|, ``unit`` how many eigenvalues J_K has at 1 for every K.
    """

    ids: tuple[int, ...]
    dt: float
    a: np.ndarray
    b: np.ndarray
    p: np.ndarray
    neutral: np.ndarray
    equilibrium: dict[int, np.ndarray]
    residual: float
    unit: int = 1

    @property
    def order(self) -> int:
        """n, the length of the network's state."""
        return self.a.shape[0]

    @property
    def channels(self) -> int:
        """2N: the delayed values, (lambda_j, z_j) of every agent."""
        return self.p.shape[0]

    def augmented(self, delay_steps: int) -> np.ndarray:
        """J_K, the one-step map with the K delayed (lambda, z) of every agent appended.

        The state is (s(k), p(k-1), ..., p(k-K)); order n + 2NK. K = 0 gives A + B P.
        """
        n, m = self.order, self.channels
        if delay_steps == 0:
            return self.a + self.b @ self.p
        size = n + m * delay_steps
        jac = np.zeros((size, size))
        jac[:n, :n] = self.a
        jac[:n, size - m:] = self.b
        jac[n:n + m, :n] = self.p
        for level in range(1, delay_steps):
            lo = n + m * level
            jac[lo:lo + m, lo - m:lo] = np.eye(m)
        return jac

    def augmented_neutral(self, delay_steps: int) -> np.ndarray:
        """The common z shift in J_K's state (the current z's and every delayed copy)."""
        return np.concatenate([self.neutral, np.tile(self.p @ self.neutral, delay_steps)])


def _steady_gradient(model: AgentModel):
    """phi_i(y) / gamma with phi_i(y) = u_i(y) - control(y, 0), the lambda holding y at rest, as a "cost"."""
    class _Phi:
        def grad(self, y: float) -> float:
            return (model.plant.steady_input(y) - model.control(y, 0.0)) / model.gamma
    return _Phi()


def _outputs_at_rest(scn: Scenario) -> np.ndarray:
    """The outputs the loop settles at: y* with the regulator, the baseline's own point without."""
    if scn.regulator:
        return np.asarray(scn.optimum.y_star, dtype=float)
    try:     # common lambda = phi_i(y_i), sum y_i = sum d_i^0: the optimum's root find on phi_i
        return solve_optimum([_steady_gradient(a) for a in scn.agents], [a.sensor.d0 for a in scn.agents]).y_star
    except (ArithmeticError, ValueError) as exc:
        raise LinearizationError(f"the baseline loop's equilibrium was not found ({exc})") from None


def equilibrium(scn: Scenario) -> dict[int, np.ndarray]:
    """Every agent's state at the equilibrium of the undisturbed loop, by id (see the module)."""
    ys = _outputs_at_rest(scn)
    d0 = np.array([a.sensor.d0 for a in scn.agents])
    lap = scn.graph.laplacian()
    z = np.linalg.lstsq(lap, d0 - ys, rcond=None)[0]
    z = z - z.mean()
    out = {}
    for n, a in enumerate(scn.agents):
        x, u = a.plant.steady_state(float(ys[n]))
        lam = u - a.control(float(ys[n]), 0.0)      # the control law is affine in lambda, slope 1
        obs = a.observer
        eta = -np.linalg.solve(obs.A, obs.gain * a.sensor.d0) if obs.dim else np.zeros(0)
        out[a.id] = a.pack(x, lam, float(z[n]), eta)
    return out


def _step_of(model: AgentModel, t: float, dt: float):
    """The step the network takes for this agent (a split step for an external plant), t fixed."""
    if model.plant.external:
        return lambda s, c: model.split_step(t, s, dt, c)
    return lambda s, c: model.step(t, s, dt, c)


def _agent_jacobians(model: AgentModel, s0: np.ndarray, c0: Coupling, t: float, dt: float):
    """dF/ds (n_i, n_i), dF/d(lam_sum, z_sum) (n_i, 2) and |F(s0) - s0| by central differences."""
    step = _step_of(model, t, dt)
    n = s0.size
    jac_s = np.empty((n, n))
    jac_c = np.empty((n, 2))
    with np.errstate(all="ignore"):
        residual = float(np.max(np.abs(step(s0, c0) - s0)))
        for k in range(n):
            h = FD_STEP * max(1.0, abs(s0[k]))
            up, down = s0.copy(), s0.copy()
            up[k] += h
            down[k] -= h
            jac_s[:, k] = (step(up, c0) - step(down, c0)) / (2 * h)
        for k, name in enumerate(("lam_sum", "z_sum")):
            v = getattr(c0, name)
            h = FD_STEP * max(1.0, abs(v))
            jac_c[:, k] = (step(s0, c0._replace(**{name: v + h})) - step(s0, c0._replace(**{name: v - h}))) / (2 * h)
    return jac_s, jac_c, residual


def linearize(scn: Scenario) -> Linearization:
    """The scenario's network step linearized at its equilibrium (see the module).

    Raises :class:`LinearizationError` when a plant's code fails there, the Jacobian is
    not finite, or the equilibrium is not a fixed point of the step.
    """
    try:
        rest = equilibrium(scn)
    except UserCodeError as exc:
        raise LinearizationError(f"{exc.who} at the equilibrium: {exc.message}") from None
    except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
        raise LinearizationError(f"the equilibrium was not found: {type(exc).__name__}: "
                                 f"{' '.join(str(exc).split())}") from None
    models = [replace(a, sensor=Sensor(a.sensor.d0)) for a in scn.agents]    # undisturbed (see the module)
    values = {a.id: (float(rest[a.id][a.plant.n_states]), float(rest[a.id][a.plant.n_states + 1]))
              for a in models}
    sizes = [a.n_state for a in models]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    column = {a.id: n for n, a in enumerate(models)}
    n, m = int(offsets[-1]), 2 * len(models)
    a_mat, b_mat, p_mat = np.zeros((n, n)), np.zeros((n, m)), np.zeros((m, n))
    neutral = np.zeros(n)
    residual, scale = 0.0, 1.0
    t = scn.t_final                      # the loop's last regime (the switch moves no eigenvalue)
    for q, a in enumerate(models):
        lo, hi, nx = offsets[q], offsets[q + 1], a.plant.n_states
        try:
            jac_s, jac_c, res = _agent_jacobians(a, rest[a.id], a.coupling(values), t, scn.dt)
        except UserCodeError as exc:
            raise LinearizationError(f"agent {a.id}'s plant at its equilibrium: {exc.message}") from None
        except Exception as exc:  # noqa: BLE001 - user code may raise anything; name it
            raise LinearizationError(f"agent {a.id}'s model raised at its equilibrium: {type(exc).__name__}: "
                                     f"{' '.join(str(exc).split())}") from None
        if not (np.all(np.isfinite(jac_s)) and np.all(np.isfinite(jac_c))):
            raise LinearizationError(f"agent {a.id}: the step's Jacobian at the equilibrium is not finite")
        residual = max(residual, res)
        scale = max(scale, float(np.max(np.abs(rest[a.id]))))
        a_mat[lo:hi, lo:hi] = jac_s
        for j, w in a.neighbours:
            b_mat[lo:hi, 2 * column[j]] += w * jac_c[:, 0]
            b_mat[lo:hi, 2 * column[j] + 1] += w * jac_c[:, 1]
        p_mat[2 * q, lo + nx] = p_mat[2 * q + 1, lo + nx + 1] = 1.0
        neutral[lo + nx + 1] = 1.0
    if not residual <= FIXED_POINT_TOLERANCE * scale:
        raise LinearizationError(f"the equilibrium is not a fixed point of the step (residual {residual:.3g}): "
                                 f"a plant's steady-state map disagrees with its dynamics")
    lin = Linearization(scn.ids, scn.dt, a_mat, b_mat, p_mat, neutral, rest, residual)
    distance = np.abs(np.linalg.eigvals(lin.augmented(0)) - 1.0)
    return replace(lin, unit=max(1, int(np.sum(distance <= UNIT_TOLERANCE))))


def delay_spectrum(lin: Linearization, delay_steps: int) -> np.ndarray:
    """The eigenvalues of J_K without the ``lin.unit`` nearest to 1 (those of every K), largest first."""
    values = np.linalg.eigvals(lin.augmented(delay_steps))
    rest = values[np.argsort(np.abs(values - 1.0), kind="stable")[lin.unit:]]
    return rest[np.argsort(-np.abs(rest), kind="stable")]


def spectral_radius(lin: Linearization, delay_steps: int) -> float:
    """J_K's spectral radius, the eigenvalues at 1 of every K left out: < 1 is locally stable."""
    return float(abs(dominant_eigenvalue(lin, delay_steps)))


def dominant_eigenvalue(lin: Linearization, delay_steps: int) -> complex:
    """J_K's eigenvalue of largest modulus, the eigenvalues at 1 of every K left out (0 if none)."""
    rest = delay_spectrum(lin, delay_steps)
    return complex(rest[0]) if rest.size else 0j


def root_near(lin: Linearization, delay_steps: int, start: complex, iterations: int = 60) -> complex | None:
    """The eigenvalue of J_K that Newton's method reaches from ``start``, or None if it does not converge.

    Newton on det(mu I - A - mu^(-K) B P), an n x n determinant whose roots are J_K's nonzero
    eigenvalues (see the module): mu <- mu - 1 / tr(M(mu)^-1 M'(mu)). Cheap at any K, it
    follows one eigenvalue from K to K - 1; which one it lands on is not guaranteed, so
    whatever it suggests is decided by :func:`spectral_radius`.
    """
    k = delay_steps
    c = lin.b @ lin.p
    eye = np.eye(lin.order)
    mu = complex(start)
    with np.errstate(all="ignore"):
        for _ in range(iterations):
            if mu == 0 or not np.isfinite(mu):
                return None
            m = mu * eye - lin.a - mu ** -k * c
            dm = eye + k * mu ** (-k - 1) * c
            try:
                ratio = np.trace(np.linalg.solve(m, dm))
            except np.linalg.LinAlgError:
                return mu          # singular: mu is a root to working precision
            if ratio == 0 or not np.isfinite(ratio):
                return None
            step = 1.0 / ratio
            mu -= step
            if abs(step) <= 1e-14 * abs(mu):
                return mu
    return None
