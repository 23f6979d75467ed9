"""The Python API: the README's block runs as shown; results carry every signal."""
from __future__ import annotations

import dataclasses
import os
import re
import sys

import numpy as np
import pytest

from rosutil import ROOT


def readme_block() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Python API", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_python_block_runs_as_shown(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "config").symlink_to(ROOT / "config")
    namespace: dict = {}
    exec(compile(readme_block(), "README.md", "exec"), namespace)
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "(1, 2, 3, 4) [4.57 2.41 1.69 1.33]"
    assert out[1] == "True 3.0e-08"
    assert out[2] == "(12001, 4) (12001, 4) (12001, 1) (12001, 1)"
    assert out[3] == "True"
    assert out[4].startswith("[1.5 1.5]")
    assert np.allclose(namespace["simulate"](namespace["pair"]).y[-1], 1.5, atol=1e-6)
    assert (tmp_path / "inventory_api.png").stat().st_size > 10_000
    assert (tmp_path / "pair.yaml").is_file()
    df = namespace["df"]
    assert list(df.columns) == ["t", "agent", "y", "y_star", "lambda", "z", "u", "d", "d0_hat"]
    assert len(df) == 4 * 12001


def test_signals_are_the_models_own(tmp_path):
    from passcoord_ros import load_scenario, simulate
    scn = load_scenario(ROOT / "config" / "chua_consensus.yaml").with_t_final(5.0)
    run = simulate(scn)
    a = scn.agents[1]
    k = 250
    s = run.states[a.id][k]
    tel = a.telemetry(float(run.t[k]), s)
    assert run.u[k, 1] == tel.u and run.d[k, 1] == tel.d and run.d0_hat[k, 1] == tel.d0_hat
    assert np.array_equal(run.x[a.id][k], s[:a.plant.n_states]) and run.y[k, 1] == a.plant.output(s[:3])
    assert run.lam[k, 1] == s[3] and run.z[k, 1] == s[4]


def test_replace_changes_gamma_everywhere_it_acts():
    from passcoord_ros import load_scenario
    scn = load_scenario(ROOT / "config" / "inventory.yaml")
    other = dataclasses.replace(scn, gamma=50.0, regulator=False)
    assert all(a.gamma == 50.0 and a.regulator is False for a in other.agents)
    assert all(a.gamma == 1.0 and a.regulator is True for a in scn.agents)   # the original is untouched
    assert other.agents[0].control(2.0, 0.5) == -50.0 * scn.agents[0].cost.grad(2.0) + 0.5


def test_a_dict_is_validated_like_a_file():
    from passcoord_ros import ScenarioError, scenario_from_dict
    raw = {"version": 1, "name": "pair", "graph": {"edges": [[1, 2]]}, "controller": {"gamma": 1.0},
           "time": {"dt": 0.01, "t_final": 1.0},
           "agents": [{"id": i, "plant": {"type": "integrator"}, "resource": 1.0,
                       "cost": {"type": "quadratic", "a": -1.0}} for i in (1, 2)]}
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(raw)
    assert str(err.value) == "<dict>: agents[0].cost.a: must be > 0 (got -1)"


def test_the_library_never_switches_the_matplotlib_backend(tmp_path):
    import subprocess
    code = ("import matplotlib; matplotlib.use('svg'); "
            "from passcoord_ros import load_scenario, simulate; "
            "from passcoord_ros.core.plot import plot_record; "
            f"r = simulate(load_scenario({str(ROOT / 'config' / 'inventory.yaml')!r}).with_t_final(1.0), "
            f"record={str(tmp_path / 'r.csv')!r}); r.plot(); plot_record({str(tmp_path / 'r.csv')!r}, "
            f"{str(tmp_path / 'r.png')!r}); print(matplotlib.get_backend())")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env=dict(os.environ, MPLBACKEND=""))
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "svg"


def test_public_names_and_their_examples():
    import passcoord_ros
    for name in passcoord_ros.__all__:
        obj = getattr(passcoord_ros, name)
        assert obj.__doc__, name
    for fn in (passcoord_ros.load_scenario, passcoord_ros.scenario_from_dict, passcoord_ros.simulate):
        assert "Examples\n    --------" in fn.__doc__ and "Parameters\n    ----------" in fn.__doc__


def test_the_docstring_examples_hold(monkeypatch):
    import doctest
    import passcoord_ros
    from passcoord_ros.core import simulate as sim
    monkeypatch.chdir(ROOT)
    globs = {"load_scenario": passcoord_ros.load_scenario, "simulate": passcoord_ros.simulate}
    for obj in (passcoord_ros.load_scenario, passcoord_ros.scenario_from_dict, passcoord_ros.simulate,
                sim.RunResult.to_dataframe):
        for test in doctest.DocTestFinder().find(obj, globs=dict(globs)):
            result = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE).run(test)
            assert result.failed == 0 and result.attempted > 0, obj.__name__


def test_the_network_runs_from_python_and_reads_as_simulate(network, tmp_path):
    """spawn_network(plan) returns RunResult's signals (bit-equal to simulate's) and the network's figures."""
    from passcoord_ros import NetworkResult, RunOptions, load_scenario, network_plan, simulate, spawn_network
    from rosutil import fresh_domain
    scn = load_scenario(network / "inventory.yaml").with_t_final(1.0)
    plan = network_plan(scn, RunOptions(domain_id=fresh_domain(), quiet=True, record=tmp_path / "run.csv"))
    run = spawn_network(plan)
    ref = simulate(scn)
    assert isinstance(run, NetworkResult) and run.mode == "lockstep" and run.ids == ref.ids
    assert run.y.shape == ref.y.shape == (101, 4)
    assert np.array_equal(run.y, ref.y) and np.array_equal(run.lam, ref.lam) and np.array_equal(run.z, ref.z)
    assert np.array_equal(run.u, ref.u) and np.array_equal(run.d0_hat, ref.d0_hat)
    assert run.max_abs_error == ref.max_abs_error and run.converged is False and run.steps == 100
    assert run.steps_per_s > 0 and run.rejected == 0 and run.impostors == []
    assert list(run.to_dataframe().columns) == list(ref.to_dataframe().columns)
    assert run.plot().axes[0].lines
    assert run.summary() == run.run_summary.to_dict() and run.summary()["steps"] == run.run_summary.steps == 100
