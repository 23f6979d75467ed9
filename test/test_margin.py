"""Issue 28: the delayed reference, the delay margin from the linearization, its confirmation on simulate runs.

No timing is asserted, and no digit that a BLAS kernel could move: margins are integers
(the spectral radii either side of them are checked to lie farther than 1e-9 from 1, so
they are not knife edges), other figures are compared with tolerances.
"""
from __future__ import annotations

import dataclasses
import doctest
import json
import os
import shutil

import numpy as np
import pytest

from passcoord_ros.cli import main
from passcoord_ros.core.errors import UsageError
from passcoord_ros.core.linearize import linearize, root_near, spectral_radius
from passcoord_ros.core.margin import KNIFE_EDGE, age_watch, delay_margin, judge, margin_of_file, simulated_margin
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.core.simulate import simulate, simulate_sampled

from conftest import CONFIG

INVENTORY = CONFIG / "inventory.yaml"
#: The margins of the paper's examples at their dt = 0.01 (README, "Delay margin").
MARGINS = {"inventory": 113, "chua_consensus": 126, "nonminimum_phase": 115}
FIELDS = ("y", "lam", "z")


def same_run(a, b) -> bool:
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in FIELDS) and \
        all(np.array_equal(a.states[i], b.states[i]) for i in a.states)


# -- the delayed reference ----------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(MARGINS))
def test_no_delay_is_simulate_sampled_to_the_bit(name):
    scn = load_scenario(CONFIG / f"{name}.yaml").with_t_final(3.0)
    ref = simulate_sampled(scn)
    assert same_run(simulate(scn, delay_steps=0), ref)
    assert same_run(simulate_sampled(scn, delay_steps=0), ref)
    assert same_run(simulate(scn, "batched", delay_steps=0), ref)


def delayed_by_hand(scn, delay: int):
    """The delayed reference written out: agent i steps at k with lambda_j, z_j of step max(k - K, 0)."""
    states = {a.id: scn.initial[a.id].copy() for a in scn.agents}
    history = [{a.id: (states[a.id][a.plant.n_states], states[a.id][a.plant.n_states + 1]) for a in scn.agents}]
    ys = [[a.plant.output(states[a.id][:a.plant.n_states]) for a in scn.agents]]
    for k in range(scn.steps):
        old = history[max(k - delay, 0)]
        states = {a.id: a.step(k * scn.dt, states[a.id], scn.dt, a.coupling(old)) for a in scn.agents}
        history.append({a.id: (states[a.id][a.plant.n_states], states[a.id][a.plant.n_states + 1])
                        for a in scn.agents})
        ys.append([a.plant.output(states[a.id][:a.plant.n_states]) for a in scn.agents])
    return np.array(ys)


@pytest.mark.parametrize("name", sorted(MARGINS))
@pytest.mark.parametrize("delay", [1, 5, 20])
def test_the_delayed_reference_steps_with_the_values_of_step_k_minus_k(name, delay):
    scn = load_scenario(CONFIG / f"{name}.yaml").with_t_final(1.0)
    run = simulate(scn, delay_steps=delay)
    assert np.array_equal(run.y, delayed_by_hand(scn, delay))
    assert same_run(simulate(scn, "batched", delay_steps=delay), run)      # the batch takes them too
    assert run.delay_steps == delay and run.summary()["delay_steps"] == delay
    assert not np.array_equal(run.y, simulate(scn).y)


@pytest.mark.parametrize("bad", [-1, 1.5, True, "3", None])
def test_a_bad_delay_is_one_usage_error(bad):
    scn = load_scenario(INVENTORY).with_t_final(0.1)
    with pytest.raises(UsageError, match=r"^delay_steps: must be an integer >= 0 \(got "):
        simulate(scn, delay_steps=bad)


def test_the_exact_scheme_has_no_steps_to_delay():
    with pytest.raises(UsageError, match="the exact scheme integrates the continuous loop"):
        simulate(load_scenario(INVENTORY).with_t_final(0.1), "exact", delay_steps=3)


def test_simulate_delay_steps_on_the_command_line(capsys):
    scn = load_scenario(INVENTORY).with_t_final(2.0)
    assert main(["simulate", str(INVENTORY), "--t-final", "2", "--delay-steps", "7", "--json"]) in (0, 1)
    out = json.loads(capsys.readouterr().out)
    ref = simulate(scn, delay_steps=7)
    assert out["delay_steps"] == 7 and out["steps"] == 200
    assert out["y"] == [float(v) for v in ref.y[-1]]
    assert main(["simulate", str(INVENTORY), "--t-final", "2", "--delay-steps", "7"]) in (0, 1)
    assert "neighbours' values 7 steps old" in capsys.readouterr().out
    for argv, fragment in ((["--delay-steps", "-1"], "--delay-steps: must be an integer >= 0 (got -1)"),
                           (["--delay-steps", "2.5"], "--delay-steps: not an integer: '2.5'"),
                           (["--delay-steps", "3", "--scheme", "exact"], "--delay-steps: the exact scheme")):
        assert main(["simulate", str(INVENTORY), "--t-final", "1", *argv]) == 2
        err = capsys.readouterr().err
        assert len(err.splitlines()) == 1 and fragment in err, err


# -- the linearization --------------------------------------------------------------------------

def network_step(scn, delay: int):
    """The delayed network's one-step map on the augmented state (s, p(k-1), ..., p(k-K)), written out."""
    agents = scn.agents
    sizes = [a.n_state for a in agents]
    cut = np.cumsum([0] + sizes)
    n = cut[-1]

    def step(x):
        s = [x[cut[q]:cut[q + 1]] for q in range(len(agents))]
        own = np.concatenate([[si[a.plant.n_states], si[a.plant.n_states + 1]] for a, si in zip(agents, s)])
        hist = x[n:].reshape(delay, -1) if delay else own[None, :]
        old = hist[-1]
        values = {a.id: (old[2 * q], old[2 * q + 1]) for q, a in enumerate(agents)}
        new = np.concatenate([a.step(scn.t_final, si, scn.dt, a.coupling(values)) for a, si in zip(agents, s)])
        return np.concatenate([new, own, hist[:-1].ravel()]) if delay else new
    return step


def test_the_augmented_matrix_is_the_jacobian_of_the_delayed_network_step():
    scn = load_scenario(INVENTORY)
    lin = linearize(scn)
    assert lin.residual < 1e-12
    for delay in (0, 3):
        rest = np.concatenate([lin.equilibrium[i] for i in scn.ids])
        pz = np.concatenate([[v[a.plant.n_states], v[a.plant.n_states + 1]]
                             for a, v in zip(scn.agents, lin.equilibrium.values())])
        x0 = np.concatenate([rest, np.tile(pz, delay)])
        step = network_step(scn, delay)
        assert np.max(np.abs(step(x0) - x0)) < 1e-12                   # the equilibrium is a fixed point
        jac = np.empty((x0.size, x0.size))
        for k in range(x0.size):
            up, down = x0.copy(), x0.copy()
            up[k] += 1e-5
            down[k] -= 1e-5
            jac[:, k] = (step(up) - step(down)) / 2e-5
        assert np.allclose(lin.augmented(delay), jac, rtol=0, atol=1e-8)
        v = lin.augmented_neutral(delay)                            # the common z shift: eigenvalue 1
        assert np.allclose(lin.augmented(delay) @ v, v, rtol=0, atol=1e-9)


def test_newton_finds_the_eigenvalues_of_the_augmented_matrix():
    lin = linearize(load_scenario(INVENTORY))
    values = np.linalg.eigvals(lin.augmented(30))
    top = values[np.argsort(-np.abs(values))][:6]
    for mu in top:                                   # Newton stays on each (a root of the n x n determinant)
        got = root_near(lin, 30, mu)
        assert got is not None and abs(got - mu) < 1e-9
    got = root_near(lin, 30, top[0] * (1 + 1e-6))    # and comes back to the dominant one from nearby
    assert got is not None and abs(got - top[0]) < 1e-9


def test_the_baseline_is_linearized_at_its_own_equilibrium():
    scn = dataclasses.replace(load_scenario(INVENTORY), regulator=False)
    lin = linearize(scn)
    y_rest = [a.plant.output(lin.equilibrium[a.id][:a.plant.n_states]) for a in scn.agents]
    assert np.allclose(y_rest, simulate(scn).y[-1], atol=1e-6)         # the paper's dashed lines: (5.53, ...)
    assert y_rest[0] == pytest.approx(5.53, abs=5e-3)
    assert spectral_radius(lin, 0) < 1


# -- the margin -----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def margins():
    return {name: delay_margin(load_scenario(CONFIG / f"{name}.yaml")) for name in MARGINS}


@pytest.mark.parametrize("name", sorted(MARGINS))
def test_the_margins_of_the_paper_examples(margins, name):
    m = margins[name]
    assert m.status == "bounded" and m.steps == MARGINS[name]
    assert m.seconds == pytest.approx(MARGINS[name] * 0.01, abs=1e-12)
    assert m.radius_at_margin < 1 - KNIFE_EDGE and m.radius_past_margin > 1 + KNIFE_EDGE    # no knife edge
    assert not m.knife_edge
    assert m.radius(0) < 1 and dict(m.evaluations)[m.steps] == m.radius_at_margin
    # cubic zero dynamics: 2 marginal modes per plant, beside the z shift, at every delay
    assert m.left_out == (9 if name == "nonminimum_phase" else 1)


def test_check_prints_the_margin(margins, capsys):
    assert main(["check", str(INVENTORY)]) == 0
    line = capsys.readouterr().out.splitlines()[-1]
    assert line == margins["inventory"].describe()
    assert line.startswith("delay margin: 113 steps (1.13 s at dt = 0.01): locally stable")


def test_half_the_margin_converges_and_twice_the_margin_diverges(margins):
    scn = load_scenario(INVENTORY)
    m = margins["inventory"].steps
    half, twice = simulate(scn, delay_steps=m // 2), simulate(scn, delay_steps=2 * m)
    assert half.converged and half.max_abs_error <= scn.tolerance
    start = np.max(np.abs(twice.y[0] - twice.y_star))
    assert twice.diverged is not None or twice.max_abs_error > 1e3 * start     # its error grows
    assert not judge(twice).settled and judge(half).settled


@pytest.fixture(scope="module")
def at_the_margin():
    """The simulate bisection's last bracket on the inventory example, run for real: K = 113 and 114.

    ``simulated_margin(scn, 113, 114)`` settles the bracket's ends first: if 113 did not settle it
    would widen the bracket down (and find a smaller margin), if 114 did it would widen it up.
    """
    return simulated_margin(load_scenario(INVENTORY), 113, 114)


def test_the_delayed_runs_settle_at_the_margin_and_grow_one_step_past_it(at_the_margin):
    """The largest K whose delayed simulate run settles is the linearization's margin, 113 (README's table).

    With half the margin settling and twice it growing (the test above), these two runs are the
    bisection's verdict: K = 113 settles, K = 114 grows by 1.125 per window of 30 s, seen over 240 s.
    """
    assert at_the_margin.steps == MARGINS["inventory"]
    at, past = at_the_margin.run(113), at_the_margin.run(114)
    assert at.decided and at.settled and not at.diverged and max(at.ratios[-3:]) < 1
    assert past.decided and not past.settled and not past.diverged and min(past.ratios[-3:]) > 1
    assert past.horizon_s == 240.0 and past.ratios[-1] == pytest.approx(1.125, abs=5e-3)
    assert past.end_error > past.final_error                         # its error grows past t_final


def test_margin_json_and_the_simulate_bisection_agree_within_one_step(at_the_margin, monkeypatch, capsys,
                                                                      tmp_path):
    """``passcoord margin --json --plot``: the linearization's margin, a bisection between half and twice it.

    The linearization is the command's (``delay_margin``, computed once for both calls here). The
    delayed runs the command makes are those of ``delayed_run``: K = 113 and 114 are the real runs
    above, every other K stands in for its real run by the verdict the real runs give at half and
    twice the margin and at 113 and 114 (K settles exactly when K <= 113). The bisection, its
    bracket, the agreement, the exit status, the JSON and the plot are the command's own.
    """
    from passcoord_ros.core import margin as module
    real = {r.delay_steps: r for r in at_the_margin.runs}
    calls = []

    def delayed_run(scn, k, longest=module.LONGEST_HORIZON):
        calls.append((k, longest))
        if k in real and longest == module.LONGEST_HORIZON:
            return real[k]
        settles = k <= MARGINS["inventory"]
        ratio = 0.9 if settles else 1.1
        return module.DelayedRun(k, scn.t_final, 1e-3 * ratio ** 8, 1e-3 * ratio ** 8, (ratio,) * 7,
                                 False, True, settles)
    monkeypatch.setattr(module, "delayed_run", delayed_run)
    linear = []                                                          # the linearization, computed once
    real_margin = module.delay_margin
    monkeypatch.setattr(module, "delay_margin",
                        lambda scn, max_order: linear[0] if linear else linear.append(real_margin(scn, max_order))
                        or linear[0])
    png = tmp_path / "margin.png"
    assert main(["margin", str(INVENTORY), "--json", "--plot", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["margin_steps"] == 113 and out["margin_s"] == pytest.approx(1.13, abs=1e-12)
    assert out["status"] == "bounded" and out["knife_edge"] is False
    assert abs(out["simulated_margin_steps"] - out["margin_steps"]) <= 1 and out["agrees"] is True
    assert out["simulated_margin_steps"] == 113 and out["simulated"]["margin_steps"] == 113
    runs = {r["delay_steps"]: r for r in out["simulated"]["runs"]}
    bisection = [k for k, longest in calls if longest == module.LONGEST_HORIZON]
    assert bisection[:2] == [56, 226] and sorted(runs) == sorted(bisection)       # half and twice the margin
    assert len(bisection) == 9                                                  # README: 9 or 10 runs
    assert runs[56]["settled"] and not runs[226]["settled"]
    assert runs[113]["settled"] and not runs[114]["settled"] and runs[114]["horizon_s"] == 240.0
    grid = {k for k, longest in calls if longest == 1.0}                    # the plot's own runs, at t_final
    assert grid == {0, 28, 85, 170, 198} and png.is_file() and png.stat().st_size > 10_000

    monkeypatch.setattr(module, "delayed_run", lambda scn, k, longest=module.LONGEST_HORIZON: dataclasses.replace(
        delayed_run(scn, k, longest), settled=k <= 110))                  # a bisection that disagrees: exit 1
    assert main(["margin", str(INVENTORY), "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["simulated_margin_steps"] == 110 and out["agrees"] is False


def test_margin_refuses_bad_input_in_one_line(capsys, tmp_path):
    assert main(["margin", str(tmp_path / "nope.yaml")]) == 2
    assert capsys.readouterr().err.strip() == "error: nope.yaml: no such file"
    assert main(["margin", str(INVENTORY), "--max-order", "0"]) == 2
    assert "--max-order: must be a positive integer (got 0)" in capsys.readouterr().err
    assert main(["margin", str(INVENTORY), "--max-order", "20", "--no-simulate"]) == 3
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "error: inventory.yaml: delay margin: the augmented matrix would " \
                                          "have order 24 at one step of delay, beyond 20" in err, err


def test_margin_stops_at_the_largest_matrix_and_says_so(capsys):
    assert main(["margin", str(INVENTORY), "--max-order", "200", "--no-simulate", "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "beyond" and out["margin_steps"] is None and out["searched_steps"] == 23


# -- for the monitor ------------------------------------------------------------------------------

def test_age_watch_levels():
    assert [age_watch(a, 113) for a in (0, 5, 56, 56.5, 57, 113, 113.5, 114)] == \
        ["ok", "ok", "ok", "ok", "past_half", "past_half", "past_margin", "past_margin"]
    assert age_watch(None, 113) == "ok" and age_watch(1000, None) == "ok"
    assert age_watch(0, 0) == "ok" and age_watch(1, 0) == "past_margin"
    for ages, margin in ((-1, 10), (float("nan"), 10), (True, 10), (1, -1), (1, 2.5)):
        with pytest.raises(UsageError, match="^age_watch: "):
            age_watch(ages, margin)
    from passcoord_ros.core import margin as module
    for test in doctest.DocTestFinder().find(module.age_watch):
        assert doctest.DocTestRunner().run(test).failed == 0


def test_margin_of_file_is_computed_once_per_version_of_the_file(tmp_path, monkeypatch):
    from passcoord_ros.core import margin as module
    shutil.copytree(CONFIG, tmp_path / "cfg")
    path = tmp_path / "cfg" / "inventory.yaml"
    calls = []
    monkeypatch.setattr(module, "delay_margin", lambda scn, max_order: calls.append(scn.name) or len(calls))
    assert margin_of_file(path) == 1 and margin_of_file(str(path)) == 1 and calls == ["inventory"]
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    assert margin_of_file(path) == 2 and margin_of_file(path) == 2 and len(calls) == 2
    with pytest.raises(UsageError, match="nope.yaml: cannot read"):
        margin_of_file(tmp_path / "nope.yaml")
