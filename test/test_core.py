"""The ROS-free core against independent numbers: closed forms, SLSQP, the paper."""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import minimize

from passcoord_ros.core.costs import ExpressionCost, QuadraticCost
from passcoord_ros.core.errors import ModelError
from passcoord_ros.core.graph import graph_from_edges
from passcoord_ros.core.observer import check_gain, design_gain, observer_matrices
from passcoord_ros.core.optimum import solve_optimum
from passcoord_ros.core.plants import Chua, Integrator, Inventory, NonMinimumPhase
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.core.simulate import simulate_exact, simulate_sampled

from conftest import CONFIG

ROOT = Path(__file__).resolve().parents[1]


def test_core_imports_without_rclpy():
    import subprocess
    code = ("import sys, passcoord_ros.core.simulate, passcoord_ros.core.plot, passcoord_ros.cli; "
            "sys.exit(1 if any(m.startswith('rclpy') for m in sys.modules) else 0)")
    assert subprocess.run([sys.executable, "-c", code], timeout=60).returncode == 0


# -- graph ---------------------------------------------------------------------

def test_laplacian_of_fig1_and_fiedler_of_a_path():
    g = graph_from_edges([[1, 2], [2, 3], [2, 4], [3, 4]], [1, 2, 3, 4])
    expected = np.array([[1, -1, 0, 0], [-1, 3, -1, -1], [0, -1, 2, -1], [0, -1, -1, 2]], float)
    assert np.array_equal(g.laplacian(), expected)
    assert g.neighbours(2) == ((1, 1.0), (3, 1.0), (4, 1.0))
    n = 7
    path = graph_from_edges([[i, i + 1] for i in range(1, n)], range(1, n + 1))
    assert path.algebraic_connectivity() == pytest.approx(2 - 2 * np.cos(np.pi / n), rel=1e-12)


def test_disconnected_graph_names_components():
    with pytest.raises(ModelError, match=r"components: \{1, 2\}; \{3, 4\}"):
        graph_from_edges([[1, 2], [3, 4]], [1, 2, 3, 4])


def test_graph_without_an_agent():
    g = graph_from_edges([[1, 2], [2, 3], [2, 4], [3, 4]], [1, 2, 3, 4])
    assert g.without([1]).is_connected()
    assert not g.without([2]).is_connected()


# -- optimum -------------------------------------------------------------------

@pytest.mark.parametrize("seed", range(8))
def test_kkt_optimum_matches_slsqp_on_random_convex_problems(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 7))
    costs = []
    for _ in range(n):
        if rng.random() < 0.5:
            costs.append(QuadraticCost(rng.uniform(0.1, 2), rng.uniform(-2, 2), rng.uniform(-1, 1)))
        else:
            a, b, c = rng.uniform(0.5, 2), rng.uniform(-1, 1), rng.uniform(-2, 2)
            costs.append(ExpressionCost(f"{a} * (y - {c})**2 + logaddexp({b} * y, 0) + 0.1 * sqrt(y**2 + 1)"))
    d0 = rng.uniform(-3, 3, n)
    opt = solve_optimum(costs, d0)
    res = minimize(lambda y: sum(c.value(v) for c, v in zip(costs, y)), np.zeros(n),
                   jac=lambda y: np.array([c.grad(v) for c, v in zip(costs, y)]), method="SLSQP",
                   constraints=[{"type": "eq", "fun": lambda y: np.sum(y) - d0.sum(),
                                 "jac": lambda y: np.ones(n)}], options={"ftol": 1e-14, "maxiter": 500})
    assert res.success
    assert np.allclose(opt.y_star, res.x, atol=1e-6)
    assert opt.y_star.sum() == pytest.approx(d0.sum(), abs=1e-12)
    grads = [c.grad(v) for c, v in zip(costs, opt.y_star)]
    assert np.allclose(np.array(grads) + opt.multiplier, 0, atol=1e-10)


def test_inventory_optimum_is_the_papers():
    scn = load_scenario(CONFIG / "inventory.yaml")
    assert np.round(scn.optimum.y_star, 2).tolist() == [4.57, 2.41, 1.69, 1.33]


# -- observer ------------------------------------------------------------------

@pytest.mark.parametrize("freqs,poles", [((3.0,), (-1, -2, -3)), ((1.0, 2.5), (-1, -1.5, -2, -3, -4)),
                                         ((), (-0.7,))])
def test_designed_gain_places_the_poles(freqs, poles):
    gain = design_gain(freqs, np.array(poles, float))
    s, d, _ = observer_matrices(freqs)
    eig = np.sort(np.linalg.eigvals(s - np.outer(gain, d)).real)
    assert np.allclose(eig, np.sort(poles), atol=1e-8)


@pytest.mark.parametrize("freqs", [(3.0,), (0.5, 2.0), (1.0, 2.0, 3.0), (0.3, 1.7, 5.0), (10.0, 20.0, 31.0)])
def test_designed_gain_matches_the_characteristic_polynomial_of_the_poles(freqs):
    dim = 2 * len(freqs) + 1
    poles = -np.linspace(0.6, 9.0, dim)
    s, d, _ = observer_matrices(freqs)
    got = np.poly(s - np.outer(design_gain(freqs, poles), d))
    want = np.poly(poles)
    assert np.max(np.abs(got - want) / np.abs(want)) < 1e-8


def test_loading_a_scenario_leaves_scipy_signal_unimported():
    """An agent process designs its observer without scipy.signal (1.6 s of CPU and ~70 MB each)."""
    code = ("import sys; from passcoord_ros.core.scenario import load_scenario; "
            "[load_scenario(p) for p in sys.argv[1:]]; print('scipy.signal' in sys.modules)")
    paths = [str(p) for p in sorted(CONFIG.glob("*.yaml"))]
    out = subprocess.run([sys.executable, "-c", code, *paths], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_spawn_and_the_sampled_reference_leave_scipy_integrate_and_optimize_unimported():
    """Only the exact scheme integrates with solve_ivp: spawn (its summary, y*) and a sampled run skip the import.

    scipy.integrate costs 0.9 s of CPU to import (2026-12-22), a tenth of a 4-agent run's whole CPU.
    """
    code = ("import sys; import passcoord_ros.network.spawn, passcoord_ros.network.network_result; "
            "from passcoord_ros.core.scenario import load_scenario; from passcoord_ros.core.simulate import simulate; "
            "scn = load_scenario(sys.argv[1]); scn.optimum; simulate(scn.with_t_final(0.05)); "
            "print('scipy.integrate' in sys.modules, 'scipy.optimize' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code, str(CONFIG / "inventory.yaml")], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False False"      # nor scipy.optimize (0.5 s): y* is a monotone scalar root


@pytest.mark.parametrize("with_slope", [True, False], ids=["newton", "secant"])
def test_the_optimums_root_find_meets_closed_forms_to_a_few_ulps(with_slope):
    from passcoord_ros.core.optimum import MAX_ROOT_STEPS, increasing_root
    cases = [(lambda x: x ** 3 - 2.0, lambda x: 3 * x * x, 0.0, 4.0, 2.0 ** (1 / 3)),
             (lambda x: math.atan(1e6 * (x - 0.3)), lambda x: 1e6 / (1 + (1e6 * (x - 0.3)) ** 2), -50.0, 50.0, 0.3),
             (lambda x: math.expm1(x) - 1.0, math.exp, -1e3, 50.0, math.log(2.0)),     # one side flat, one steep
             (lambda x: x, lambda x: 1.0, -1.0, 0.0, 0.0),                           # the root at an end
             (lambda x: (x - 1.0) ** 9 if x > 1 else -((1.0 - x) ** 9), lambda x: 9 * abs(x - 1.0) ** 8 + 1e-300,
              -7.0, 3.0, 1.0)]                                                      # flat around the root
    for fun, slope, lo, hi, want in cases:
        calls = []

        def counted(x, fun=fun):
            calls.append(x)
            return fun(x)
        got = increasing_root(counted, lo, hi, slope if with_slope else None)
        assert abs(got - want) <= 1e-15 + 16 * np.finfo(float).eps * abs(want) or abs(fun(got)) == 0.0 \
            or (want == 1.0 and abs(got - want) < 2e-2), (got, want)   # x^9: |f| < 1e-15 within 0.02 of 1
        assert len(calls) < MAX_ROOT_STEPS
    with pytest.raises(ArithmeticError):
        increasing_root(lambda x: x - 5.0, 0.0, 1.0)                 # no sign change: said, not guessed
    with pytest.raises(ArithmeticError, match="not a number"):      # a NaN inside the bracket: said, not a root
        increasing_root(lambda x: math.nan if 1.0 < x < 2.9 else math.atan(x - 3.3), -10.0, 10.0,
                        (lambda x: 1.0) if with_slope else None)


def test_papers_gains_are_hurwitz_and_its_agent4_gain_is_not():
    for w, gain in ((3.0, (5.00, 6.72, 2.19)), (2.0, (5.00, 6.51, 2.75)), (1.0, (5.00, 6.07, 3.69))):
        assert np.max(check_gain((w,), np.array(gain)).real) < 0
    s, d, _ = observer_matrices((0.0,))  # the paper's agent 4: w = 4 - 4 = 0
    eig = np.sort(np.linalg.eigvals(s - np.outer([5.0, 5.0, 5.0], d)).real)
    assert np.allclose(eig, [-10, 0, 0], atol=1e-6)
    with pytest.raises(ModelError, match="frequency 0 is unobservable"):
        check_gain((0.0,), np.array([5.0, 5.0, 5.0]))


def test_repeated_frequency_is_refused():
    with pytest.raises(ModelError, match=r"frequencies\[1\]: frequency 2 repeats"):
        design_gain((2.0, 2.0))


def test_observer_rejects_a_sinusoid():
    """Eta tracks d(t) = d0 + A sin(w t + phi): after the transient, d - De eta = d0."""
    freqs, d0, amp, w, phi = (2.0,), 1.7, 0.8, 2.0, 0.3
    gain = design_gain(freqs)
    s, d, de = observer_matrices(freqs)
    a = s - np.outer(gain, d)
    eta, dt = np.zeros(3), 1e-3
    f = lambda t, e: a @ e + gain * (d0 + amp * np.sin(w * t + phi))  # noqa: E731
    for k in range(15000):
        t = k * dt
        k1 = f(t, eta)
        k2 = f(t + dt / 2, eta + dt / 2 * k1)
        k3 = f(t + dt / 2, eta + dt / 2 * k2)
        k4 = f(t + dt, eta + dt * k3)
        eta = eta + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    t = 15000 * dt
    assert (d0 + amp * np.sin(w * t + phi)) - de @ eta == pytest.approx(d0, abs=1e-6)


# -- plants --------------------------------------------------------------------

PLANTS = [Integrator(), Inventory(2.0, 1.5), Chua(), NonMinimumPhase([1.0, 1.3, 0.7, 2.0, 0.5])]


@pytest.mark.parametrize("plant", PLANTS, ids=lambda p: p.kind)
def test_steady_state_is_an_equilibrium_with_that_output(plant):
    for r in np.linspace(-4, 4, 9):
        x, u = plant.steady_state(r)
        assert np.allclose(plant.dynamics(x, u), 0, atol=1e-12)
        assert plant.output(x) == pytest.approx(r)
        assert plant.steady_input(r) == pytest.approx(u)


@pytest.mark.parametrize("plant", PLANTS, ids=lambda p: p.kind)
def test_storage_satisfies_the_passivity_inequality(plant):
    """dV/dt = grad V . g(x, u) <= (y - y*)(u - u*) on random samples (Assumption 4)."""
    rng = np.random.default_rng(5)
    for _ in range(500):
        r = rng.uniform(-3, 3)
        x_star, u_star = plant.steady_state(r)
        x = x_star + rng.uniform(-3, 3, plant.n_states)
        u = rng.uniform(-10, 10)
        vdot = plant.storage_gradient(x, x_star) @ plant.dynamics(x, u)
        supply = (plant.output(x) - r) * (u - u_star)
        assert vdot <= supply + 1e-9 * (1 + abs(supply))
        assert plant.storage(x, x_star) >= 0


def test_storage_gradient_is_the_gradient_of_storage():
    rng = np.random.default_rng(2)
    for plant in PLANTS:
        x_star, _ = plant.steady_state(0.7)
        x = x_star + rng.normal(size=plant.n_states)
        num = np.array([(plant.storage(x + h, x_star) - plant.storage(x - h, x_star)) / 2e-6
                        for h in np.eye(plant.n_states) * 1e-6])
        assert np.allclose(num, plant.storage_gradient(x, x_star), atol=1e-6)


def test_lipschitz_constants_bound_the_steady_input():
    for plant in PLANTS:
        r = np.linspace(-5, 5, 101)
        u = np.array([plant.steady_input(v) for v in r])
        assert np.max(np.abs(np.diff(u) / np.diff(r))) <= plant.lipschitz + 1e-12


# -- simulators ----------------------------------------------------------------

def test_inventory_converges_below_1e_6_by_its_horizon():
    scn = load_scenario(CONFIG / "inventory.yaml")
    assert scn.t_final == 120
    res = simulate_sampled(scn)
    assert res.max_abs_error < 1e-6
    assert res.y[-1].sum() == pytest.approx(10.0, abs=1e-6)


def test_baseline_law_ends_at_the_papers_wrong_point():
    from dataclasses import replace
    scn = load_scenario(CONFIG / "inventory.yaml")
    agents = tuple(replace(a, regulator=False) for a in scn.agents)
    res = simulate_sampled(replace(scn, agents=agents, regulator=False))
    # The paper's two decimals; its 1.32 is the closed form's 1.315 exactly, rounded up.
    assert np.allclose(res.y[-1], [5.53, 2.37, 1.32, 0.79], atol=0.005 + 1e-6)
    # Independent closed form: theta_i y + D_i + f_i'(y) = lambda (common), sum y = 10.
    i = np.arange(1, 5)
    lam = (12 + 4 * 0.95) / np.sum(1 / i)
    assert np.allclose(res.y[-1], (lam / i - 0.95) / 1.2, atol=1e-6)


def test_chua_consensus_is_broken_by_the_disturbance_and_restored():
    scn = load_scenario(CONFIG / "chua_consensus.yaml")
    res = simulate_sampled(scn)
    avg = np.mean([a.sensor.d0 for a in scn.agents])
    assert np.allclose(res.y_star, avg)
    assert np.allclose([a.sensor.d0 for a in scn.agents], res.y[0])  # d_i^0 = y_i(0)
    err = np.max(res.errors, axis=1)
    t = res.t
    assert np.max(err[(t > 25) & (t <= 30)]) < 1e-3           # consensus before the disturbance
    assert np.max(err[(t > 32) & (t < 45)]) > 0.05            # broken while not compensated
    assert err[-1] < scn.tolerance                            # restored after compensation
    assert res.y[-1].mean() == pytest.approx(avg, abs=1e-6)


def test_nonminimum_phase_converges_within_its_tolerance():
    scn = load_scenario(CONFIG / "nonminimum_phase.yaml")
    res = simulate_sampled(scn)
    assert scn.t_final >= 160
    assert res.max_abs_error < scn.tolerance
    err = np.max(res.errors, axis=1)
    assert np.max(err[(res.t > 80) & (res.t < 95)]) > 5 * np.max(err[-1000:])


def test_sampled_scheme_agrees_with_the_exact_one_to_order_dt():
    from dataclasses import replace
    base = load_scenario(CONFIG / "inventory.yaml").with_t_final(10.0)
    gaps = []
    for dt in (0.02, 0.01, 0.005):
        scn = replace(base, dt=dt)
        gaps.append(np.max(np.abs(simulate_sampled(scn).y - simulate_exact(scn).y)))
    assert gaps[0] < 0.05
    ratios = [gaps[0] / gaps[1], gaps[1] / gaps[2]]
    assert all(1.7 < r < 2.3 for r in ratios), ratios   # first order: halving dt halves the gap


def test_exact_scheme_also_reaches_the_optimum():
    scn = load_scenario(CONFIG / "inventory.yaml").with_t_final(60.0)
    assert simulate_exact(scn).max_abs_error < 1e-3


def test_list_based_step_equals_the_array_step():
    """The float-list RK4 (built-in plants, 1-state observers) is the array RK4 to round-off."""
    from passcoord_ros.core.agent import Coupling
    scn = load_scenario(CONFIG / "inventory.yaml")
    rng = np.random.default_rng(5)
    for m in scn.agents:
        assert m._fast
        for _ in range(50):
            s = rng.normal(size=m.n_state) * 3
            c = Coupling(float(rng.integers(1, 4)), *rng.normal(size=2))
            t = float(rng.uniform(0, 100))
            fast = m.step(t, s, scn.dt, c)
            m._fast = False
            slow = m.step(t, s, scn.dt, c)
            m._fast = True
            assert np.max(np.abs(fast - slow)) <= 1e-12 * (1 + np.max(np.abs(slow)))


def test_a_merged_record_keeps_the_rows_of_an_agent_that_left(tmp_path):
    from passcoord_ros.core.record import AGENT_COLUMNS, merge_records, read_record
    parts = []
    for agent, last in ((1, 9), (2, 3), (3, 9)):          # agent 2 left after step 3
        part = tmp_path / f"agent_{agent}.csv"
        rows = [",".join([str(k), f"{0.1 * k!r}", str(agent)] + ["0.5"] * (len(AGENT_COLUMNS) - 5) + ["0", "0"])
                for k in range(last + 1)]
        part.write_text(",".join(AGENT_COLUMNS) + "\n" + "\n".join(rows) + "\n")
        parts.append(part)
    out = tmp_path / "run.csv"
    assert merge_records(parts, out, {1: 1.0, 2: 2.0, 3: 3.0}, rectangular=[1, 3]) == 10 + 4 + 10
    data = read_record(out)
    assert data["step"][data["agent"] == 2].tolist() == [0, 1, 2, 3]
    assert merge_records(parts, out, {1: 1.0, 2: 2.0, 3: 3.0}) == 3 * 4      # all: cut at agent 2's end


def test_a_record_of_more_parts_than_the_open_file_limit_merges_in_step_then_agent_order(tmp_path):
    """1024 agents are 1024 part files; a stock soft limit is 1024 open files (here lowered to 64)."""
    script = f"""
import resource, sys
from pathlib import Path
from passcoord_ros.core.record import AGENT_COLUMNS, merge_records
resource.setrlimit(resource.RLIMIT_NOFILE, (64, resource.getrlimit(resource.RLIMIT_NOFILE)[1]))
d = Path({str(tmp_path)!r})
parts = []
for agent in range(200, 0, -1):                          # listed in reverse agent order
    part = d / f"agent_{{agent}}.csv"
    rows = "".join(f"{{k}},{{0.1 * k!r}},{{agent}},{{agent + k / 7!r}},0.5,0.5,0.5,0.5,0.5,0,0\\n" for k in range(5))
    part.write_text(",".join(AGENT_COLUMNS) + "\\n" + rows + "{{torn")
    parts.append(part)
print(merge_records(parts, d / "run.csv", {{a: a / 3 for a in range(1, 201)}}))
"""
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "1000", done.stderr[-2000:]
    from passcoord_ros.core.record import read_record
    data = read_record(tmp_path / "run.csv")
    order = list(zip(data["step"].tolist(), data["agent"].tolist()))
    assert order == [(k, a) for k in range(5) for a in range(1, 201)]
    assert data["y_star"].tolist() == [a / 3 for _, a in order]          # each row's own y_star, bit-exact
    assert data["y"].tolist() == [a + k / 7 for k, a in order]


# -- stability of the sampled step -------------------------------------------------

def test_the_nyquist_refusal_is_one_exact_product():
    from passcoord_ros.core.stability import check_nyquist
    dt = 0.01
    below = np.nextafter(np.pi / dt, 0.0)
    while below * dt >= np.pi:                           # the largest w with w dt < pi in floating point
        below = np.nextafter(below, 0.0)
    check_nyquist(below, dt, "f", 2)                     # accepted
    for w in (np.nextafter(below, np.inf), 1e12):
        with pytest.raises(ModelError) as exc:
            check_nyquist(w, dt, "sensor.disturbance.terms[0].frequency", 2)
        assert exc.value.field == "sensor.disturbance.terms[0].frequency"
        assert exc.value.message.startswith(f"agent 2: frequency {w:g} rad/s is not below the Nyquist rate "
                                            f"pi/dt = {np.pi / dt:.6g} rad/s")


def test_an_observer_frequency_above_nyquist_is_refused_where_it_is_given(tmp_path):
    import yaml
    raw = yaml.safe_load((CONFIG / "inventory.yaml").read_text())
    raw["graph"] = str(CONFIG / "graphs" / "fig1.yaml")
    raw["agents"][2]["observer"] = {"frequencies": [1.0, 400.0]}
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(Exception) as exc:
        load_scenario(path)
    assert str(exc.value).startswith("s.yaml: agents[2].observer.frequencies[1]: agent 3: frequency 400 rad/s "
                                     "is not below the Nyquist rate")


def test_a_modes_condition_is_the_closed_form_and_decides_only_what_it_can():
    from passcoord_ros.core.stability import EPS_JACOBIAN, Mode, _verdict, modes_with_radius
    a, c, b = -1.0, -3.0, 40.0        # upper triangular: kappa(a) = kappa(c) = sqrt(1 + (b / (a - c))^2)
    modes = sorted(modes_with_radius(np.array([[a, b], [0.0, c]])), key=lambda m: m.value.real)
    kappa = np.sqrt(1 + (b / (a - c)) ** 2)
    assert [m.condition for m in modes] == pytest.approx([kappa, kappa], rel=1e-9)
    norm = np.linalg.norm([[a, b], [0.0, c]], 2)
    assert modes[0].radius == pytest.approx(kappa * EPS_JACOBIAN * norm, rel=1e-9)
    assert all(m.condition == pytest.approx(1.0) for m in modes_with_radius(np.diag([-1.0, -2.0])))
    # RK4 on the real axis is stable down to q = -2.785...; at dt = 1: -2 is stable, -3 unstable, and a
    # disc around -2.785 of radius 0.1 cannot be decided
    assert _verdict(Mode(-2.0, 1e-6, 1.0), 1.0) is False
    assert _verdict(Mode(-3.0, 1e-6, 1.0), 1.0) is True
    assert _verdict(Mode(-2.785, 0.1, 1e7), 1.0) is None
