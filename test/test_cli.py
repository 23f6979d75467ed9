"""The ``passcoord`` command line against independently known numbers.

Reference values are the paper's (Tang & Yi, Section 5.1: y* = (4.57, 2.41,
1.69, 1.33), baseline ending at (5.53, 2.37, 1.32, 0.79)) and closed forms
derived here from the scenario's own parameters, read with plain ``yaml``:

* optimum: the KKT conditions of min sum a_i y^2 + b_i y + c_i s.t. sum y_i = D
  give 2 a_i y_i + b_i = mu for all i, so y_i = (mu - b_i) / (2 a_i) and
  mu = (D + sum b_i / (2 a_i)) / sum 1 / (2 a_i); the paper's nu is -mu.
* baseline (no regulator term u_i(y_i)): at an equilibrium lambda_i = lambda for
  all i, sum y_i = sum d_i^0, and the inventory -theta_i y_i + u_i - D_i = 0 with
  u_i = -gamma (2 a_i y_i + b_i) + lambda, so
  y_i = (lambda - gamma b_i - D_i) / (theta_i + 2 gamma a_i).

Commands run in-process through ``main([...])``; ``capfd`` captures at the file
descriptor level, so anything a library writes to stdout would be caught too.
"""
from __future__ import annotations

import csv
import json
import math
import re
import shutil
from pathlib import Path

import pytest
import yaml

from passcoord_ros.cli import main

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config"
INVENTORY = CONFIG / "inventory.yaml"
CHUA = CONFIG / "chua_consensus.yaml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

PAPER_Y_STAR = (4.57, 2.41, 1.69, 1.33)
PAPER_BASELINE = (5.53, 2.37, 1.32, 0.79)


def raw(path: Path) -> dict:
    return yaml.safe_load(path.read_text())


def inventory_agents() -> list[dict]:
    return sorted(raw(INVENTORY)["agents"], key=lambda a: a["id"])


def kkt_optimum() -> tuple[list[float], float, float]:
    """(y*, mu, total) of the quadratic costs of inventory.yaml, in closed form."""
    agents = inventory_agents()
    a = [ag["cost"]["a"] for ag in agents]
    b = [ag["cost"].get("b", 0.0) for ag in agents]
    total = sum(ag["resource"] for ag in agents)
    mu = (total + sum(bi / (2 * ai) for ai, bi in zip(a, b))) / sum(1 / (2 * ai) for ai in a)
    return [(mu - bi) / (2 * ai) for ai, bi in zip(a, b)], mu, total


def baseline_equilibrium(gamma: float) -> list[float]:
    """Where the law without u_i(y_i) settles, in closed form (see the module docstring)."""
    agents = inventory_agents()
    th = [ag["plant"]["theta"] for ag in agents]
    dem = [ag["plant"]["demand"] for ag in agents]
    a = [ag["cost"]["a"] for ag in agents]
    b = [ag["cost"].get("b", 0.0) for ag in agents]
    total = sum(ag["resource"] for ag in agents)
    k = [1 / (t + 2 * gamma * ai) for t, ai in zip(th, a)]
    lam = (total + sum(ki * (gamma * bi + di) for ki, bi, di in zip(k, b, dem))) / sum(k)
    return [ki * (lam - gamma * bi - di) for ki, bi, di in zip(k, b, dem)]


def run_json(capfd, argv: list[str]) -> tuple[int, dict]:
    """Run ``main(argv)``; stdout must be exactly one JSON object and nothing else."""
    rc = main(argv)
    out, err = capfd.readouterr()
    assert out.endswith("\n") and out.count("\n") == 1, f"stdout is not one line:\n{out}"
    data = json.loads(out)
    assert isinstance(data, dict)
    assert "Traceback" not in err
    return rc, data


def within_paper_rounding(value: float, printed: float) -> bool:
    """``printed`` is ``value`` rounded to 2 decimals (ties either way: 1.315 -> 1.32)."""
    return abs(value - printed) <= 0.005 + 1e-9


# ------------------------------------------------------------------ optimum

def test_optimum_json_matches_paper_and_closed_form_kkt(capfd):
    rc, data = run_json(capfd, ["optimum", str(INVENTORY), "--json"])
    assert rc == 0
    assert set(data) == {"ids", "y_star", "multiplier", "total"}
    assert data["ids"] == [1, 2, 3, 4]
    assert [round(y, 2) for y in data["y_star"]] == list(PAPER_Y_STAR)

    y_kkt, mu, total = kkt_optimum()
    assert total == pytest.approx(10.0)
    assert data["total"] == pytest.approx(10.0, abs=1e-12)
    assert data["y_star"] == pytest.approx(y_kkt, abs=1e-9)
    assert sum(data["y_star"]) == pytest.approx(10.0, abs=1e-9)
    assert data["multiplier"] == pytest.approx(-mu, abs=1e-9)
    assert mu == pytest.approx(0.864)  # 9 / (5 * (1 + 1/2 + 1/3 + 1/4)), by hand


def test_optimum_text_output(capfd):
    assert main(["optimum", str(INVENTORY)]) == 0
    out, _ = capfd.readouterr()
    y_kkt, mu, _ = kkt_optimum()
    for agent_id, y in zip((1, 2, 3, 4), y_kkt):
        m = re.search(rf"y\*_{agent_id} = (\S+)", out)
        assert m and float(m.group(1)) == pytest.approx(y, abs=1e-8)
    m = re.search(r"multiplier nu = (\S+)", out)
    assert m and float(m.group(1)) == pytest.approx(-mu, abs=1e-8)


# ------------------------------------------------------------------ simulate

def test_simulate_json_summary(capfd):
    rc, data = run_json(capfd, ["simulate", str(INVENTORY), "--json", "--t-final", "20"])
    assert set(data) == {"ids", "t", "steps", "y", "y_star", "max_abs_error", "converged", "diverged"}
    assert data["diverged"] is False
    assert data["ids"] == [1, 2, 3, 4]
    assert data["t"] == 20
    assert data["steps"] == 2000
    assert isinstance(data["converged"], bool)
    assert rc == (0 if data["converged"] else 1)

    y_kkt, _, _ = kkt_optimum()
    assert data["y_star"] == pytest.approx(y_kkt, abs=1e-9)
    err = max(abs(y - ys) for y, ys in zip(data["y"], data["y_star"]))
    assert data["max_abs_error"] == pytest.approx(err, rel=1e-9, abs=1e-15)
    assert data["converged"] == (err <= raw(INVENTORY)["convergence"]["tolerance"])
    # Heading for y* (the closed loop is exponentially stable), not there yet at 20 s.
    assert err < 0.5
    assert math.isclose(sum(data["y"]), 10.0, abs_tol=0.05)


def test_simulate_text_output_agrees_with_exit_status(capfd):
    rc = main(["simulate", str(INVENTORY), "--t-final", "1"])
    out, err = capfd.readouterr()
    assert rc == 1  # 1 s is far from converged
    assert "NOT converged" in out
    assert "100 steps" in out
    assert "Theorem 1" not in err  # Corollary 1 covers the inventories: no warning


def test_baseline_without_regulator_ends_at_the_papers_dashed_lines(tmp_path, capfd):
    shutil.copytree(CONFIG / "graphs", tmp_path / "graphs")
    scn = raw(INVENTORY)
    assert scn["graph"] == "graphs/fig1.yaml"
    scn["controller"]["regulator"] = False
    path = tmp_path / "inventory_baseline.yaml"
    path.write_text(yaml.safe_dump(scn, sort_keys=False))

    rc, data = run_json(capfd, ["simulate", str(path), "--json"])
    assert data["t"] == 120
    assert data["converged"] is False
    assert rc == 1
    assert all(within_paper_rounding(y, p) for y, p in zip(data["y"], PAPER_BASELINE)), data["y"]
    assert data["y"] == pytest.approx(baseline_equilibrium(scn["controller"]["gamma"]), abs=1e-6)
    # ... and the optimum is what it always was: the baseline misses it by about 1.
    assert data["y_star"] == pytest.approx(kkt_optimum()[0], abs=1e-9)
    assert data["max_abs_error"] > 0.9


def test_record_and_plot(tmp_path, capfd):
    record, png = tmp_path / "r.csv", tmp_path / "p.png"
    rc, data = run_json(capfd, ["simulate", str(INVENTORY), "--record", str(record), "--plot", str(png),
                                "--t-final", "2", "--json"])
    assert rc == 1 and data["steps"] == 200

    with record.open(newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    assert ",".join(header).startswith("step,t,agent,y")
    assert {"lambda", "z"} <= set(header)
    assert len(body) == 4 * 201  # steps 0..200, one row per agent
    assert all(len(r) == len(header) for r in body)
    col = {name: n for n, name in enumerate(header)}
    for k in range(201):
        chunk = body[4 * k: 4 * k + 4]
        assert [int(r[col["step"]]) for r in chunk] == [k] * 4
        assert sorted(int(r[col["agent"]]) for r in chunk) == [1, 2, 3, 4]
        assert all(float(r[col["t"]]) == pytest.approx(0.01 * k, abs=1e-9) for r in chunk)
    last = {int(r[col["agent"]]): float(r[col["y"]]) for r in body[-4:]}
    assert [last[i] for i in (1, 2, 3, 4)] == pytest.approx(data["y"], abs=1e-9)
    lo, hi = raw(INVENTORY)["initial"]["range"]  # step 0: the seeded uniform draw of the initial states
    assert all(lo <= float(r[col[c]]) <= hi for r in body[:4] for c in ("y", "lambda", "z"))

    assert png.read_bytes()[:8] == PNG_MAGIC

    replot = tmp_path / "q.png"
    assert main(["plot", str(record), "-o", str(replot)]) == 0
    out, err = capfd.readouterr()
    assert out == ""
    assert "Traceback" not in err
    assert replot.read_bytes()[:8] == PNG_MAGIC


def test_plot_refuses_a_csv_that_is_not_a_record(tmp_path, capfd):
    bogus = tmp_path / "bogus.csv"
    bogus.write_text("a,b\n1,2\n")
    assert main(["plot", str(bogus), "-o", str(tmp_path / "x.png")]) == 2
    out, err = capfd.readouterr()
    assert out == ""
    assert len(err.splitlines()) == 1 and err.startswith("error: ")


# ------------------------------------------------------------------ check

def table_rows(out: str) -> dict[int, dict[str, str]]:
    """The per-agent table of ``check``: columns are separated by two or more spaces."""
    lines = out.splitlines()
    start = next(n for n, line in enumerate(lines) if line.startswith("agent "))
    header = re.split(r"\s{2,}", lines[start].strip())
    rows = {}
    for line in lines[start + 1:]:
        if not line.strip():
            break
        cells = re.split(r"\s{2,}", line.strip())
        assert len(cells) == len(header), line
        rows[int(cells[0])] = dict(zip(header, cells))
    return rows


def test_check_inventory_table_and_gain_warning(capfd):
    assert main(["check", str(INVENTORY)]) == 0
    out, err = capfd.readouterr()
    rows = table_rows(out)
    assert sorted(rows) == [1, 2, 3, 4]
    bounds = []
    for ag in inventory_agents():
        row = rows[ag["id"]]
        m_i, h_i = ag["plant"]["theta"], 2 * ag["cost"]["a"]  # M_i = theta_i, h_i = 2 a_i
        assert float(row["M_i"]) == pytest.approx(m_i)
        assert float(row["h_i"]) == pytest.approx(h_i)
        assert float(row["(1+M_i)/h_i"]) == pytest.approx((1 + m_i) / h_i, rel=1e-3)
        assert float(row["d_i^0"]) == pytest.approx(ag["resource"])
        bounds.append((1 + m_i) / h_i)
    assert max(bounds) == pytest.approx(10.0)
    # gamma = 1 misses Theorem 1's gamma > 10, but the inventories are exponentially passive
    assert "Corollary 1 applies" in out and "1 > 10: not needed" in out
    assert "Theorem 1" not in err and "error" not in err


def test_check_warns_once_when_no_result_covers_gamma(tmp_path, capfd):
    """Chua plants are passive, not exponentially: gamma = 1 < 2 is covered by nothing."""
    shutil.copytree(CONFIG / "graphs", tmp_path / "graphs")
    scn = raw(CONFIG / "chua_consensus.yaml")
    scn["controller"]["gamma"] = 1.0
    path = tmp_path / "chua.yaml"
    path.write_text(yaml.safe_dump(scn))
    assert main(["check", str(path)]) == 0
    out, err = capfd.readouterr()
    assert "FAILS" in out and "1 > 2" in out
    warnings = [line for line in err.splitlines() if "Theorem 1" in line]
    assert len(warnings) == 1 and warnings[0].startswith("warning: chua.yaml: "), err


def test_check_chua_gain_condition_holds(capfd):
    assert main(["check", str(CHUA)]) == 0
    out, err = capfd.readouterr()
    assert re.search(r"gamma > max_i \(1 \+ M_i\) / h_i: 3 > 2: holds", out), out
    assert "Theorem 1" not in err
    rows = table_rows(out)
    for agent_id in (1, 2, 3, 4):
        assert float(rows[agent_id]["M_i"]) == 1 and float(rows[agent_id]["h_i"]) == 1  # M = 1, f'' = 2 * 0.5
    # Agents 1-3 observe one frequency (3 states, default poles -2, -3, -4); agent 4 none.
    assert rows[1]["observer eig(S - L D)"] == "(-4, -3, -2)"
    assert rows[4]["observer eig(S - L D)"] == "(-2)"


# ------------------------------------------------------------------ --json purity

@pytest.mark.parametrize("argv", [
    ["optimum", str(INVENTORY), "--json"],
    ["simulate", str(INVENTORY), "--json", "--t-final", "0.5"],
    ["simulate", str(CHUA), "--json", "--t-final", "0.5", "--scheme", "exact"],
], ids=["optimum", "simulate-sampled", "simulate-exact"])
def test_json_prints_nothing_but_the_json(argv, capfd):
    rc, data = run_json(capfd, argv)
    assert rc in (0, 1)
    assert data["ids"] == [1, 2, 3, 4]


# -- flags: one schema, ranges checked before anything starts (issue 20) -------------------------------

@pytest.mark.parametrize("argv, flag", [
    (["spawn", str(INVENTORY), "--telemetry-every", str(2 ** 31)], "--telemetry-every"),
    (["spawn", str(INVENTORY), "--mode", "realtime", "--speed", "1e9"], "--speed"),
    (["spawn", str(INVENTORY), "--mode", "realtime", "--inject-delay", "1e9"], "--inject-delay"),
    (["plant", str(INVENTORY), "--agent", "2", "--domain-id", "999"], "--domain-id"),
    (["plant", str(INVENTORY), "--agent", "2", "--domain-id", "-1"], "--domain-id"),
], ids=["telemetry-2^31", "speed-1e9", "delay-1e9", "domain-999", "domain--1"])
def test_a_flag_out_of_its_range_is_refused_in_one_line_before_anything_starts(argv, flag, capfd, monkeypatch):
    import subprocess
    started = []
    monkeypatch.setattr(subprocess, "Popen", lambda *a, **k: started.append(a) or pytest.fail("a process started"))
    assert main(argv) == 2
    err = capfd.readouterr().err
    assert len(err.splitlines()) == 1 and f"argument {flag}: must be" in err and "(got " in err, err
    assert not started


def test_each_spawn_flag_range_is_the_node_parameters_range(capfd):
    """One schema: --help shows each flag's range as node_params declares it for the nodes."""
    from passcoord_ros.node_params import ALL
    with pytest.raises(SystemExit):
        main(["spawn", "--help"])
    text = " ".join(capfd.readouterr().out.split())
    for name in ("speed", "telemetry_every", "delay_s"):
        assert f"(range {ALL[name].range_text})" in text, name


def test_a_reader_that_closes_the_pipe_gets_no_error_line():
    """``passcoord check ... | head``: the reader goes away; no ``error: : Broken pipe``."""
    import subprocess
    import sys
    proc = subprocess.Popen([sys.executable, "-m", "passcoord_ros.cli", "check", str(CHUA)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()                           # gone before the first line is written
    err = proc.stderr.read().decode()
    assert proc.wait(60) == 0 and err == "", err


def test_bag_refuses_a_dangling_symlink_and_an_existing_path(tmp_path, capfd):
    link = tmp_path / "bag"
    link.symlink_to(tmp_path / "gone" / "target")
    assert main(["spawn", str(INVENTORY), "--bag", str(link)]) == 2
    assert capfd.readouterr().err.strip() == f"error: --bag: {link}: is a dangling symbolic link " \
                                             f"(a bag is a new directory)"
    assert not (tmp_path / "gone").exists()
    assert main(["spawn", str(INVENTORY), "--bag", str(tmp_path)]) == 2
    assert "exists (a bag is a new directory)" in capfd.readouterr().err


def test_a_failure_headline_names_each_reporter_once(tmp_path):
    """Agents 2 and 3 blame agent 1; agent 2's plant node shares its id: "(reported by agents 2, 3)"."""
    from passcoord_ros.agent.facts import AgentFacts
    from passcoord_ros.network.plan import RunOptions, network_plan
    from passcoord_ros.protocol import Cause
    from passcoord_ros.network.supervisor import Policy, Supervisor
    from test_plan import external
    from passcoord_ros.core.scenario import load_scenario
    plan = network_plan(load_scenario(external(tmp_path, agents=(2,))), RunOptions(domain_id=3),
                        run_dir=tmp_path)
    for i in (2, 3):
        AgentFacts(agent=i, failure="agent 1 lost: liveliness lease expired at step 81", cause=Cause.LOST,
                   culprit=1).write(tmp_path)
    sup = Supervisor(plan, Policy(culprit_wait_s=0.5))
    assert [c.label for c in sup.children if 2 in c.ids] == ["plant of agent 2", "agent 2"]
    headline = sup.culprit(sup.agents[1], "exit code 3").split(";")[0]
    assert headline == "agent 1 lost: liveliness lease expired at step 81 (reported by agents 2, 3)"


def test_a_key_file_is_written_once_private_and_never_overwritten(tmp_path, capfd):
    key = tmp_path / "run.key"
    assert main(["key", str(key)]) == 0
    first = key.read_bytes()
    assert key.stat().st_mode & 0o777 == 0o600 and len(first) >= 32
    said = "".join(capfd.readouterr())                              # the key itself is never printed
    assert first.hex() not in said and first.decode(errors="replace").strip() not in said
    assert main(["key", str(key)]) == 2 and key.read_bytes() == first
    assert capfd.readouterr().err.splitlines() == [f"error: {key}: exists; a key file is never overwritten"]


def test_insecure_and_a_shared_key_together_are_refused_before_anything_starts(tmp_path, capfd, monkeypatch):
    key = tmp_path / "run.key"
    assert main(["key", str(key)]) == 0
    capfd.readouterr()
    monkeypatch.setattr("passcoord_ros.network.spawn.spawn_network", lambda *a, **k: pytest.fail("a network started"))
    assert main(["spawn", str(CONFIG / "inventory.yaml"), "--insecure", "--auth-key", str(key)]) == 2
    assert capfd.readouterr().err.splitlines() == ["error: --insecure: a run with --auth-key is signed; "
                                                   "give one or the other"]
