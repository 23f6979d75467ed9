"""The bench's verdict follows its targets, from the figures of the runs (no ROS traffic here)."""
from __future__ import annotations

import pytest

from passcoord_ros.bench import floor as bench_floor
from passcoord_ros.bench import pairs as bench_pairs
from passcoord_ros.bench import report


def _pair(floor: float, network: float, insecure: float | None = None) -> dict:
    unsigned = {"ok": False, "error": "spawn failed"} if insecure is None else \
        {"ok": True, "steps_per_s": insecure, "cpu_us_per_agent_step": 150.0, "signed": False}
    return bench_pairs.pair_figures({"ok": True, "rounds_per_s": floor, "cpu_us_per_round": 600.0},
                                    {"ok": True, "rounds_per_s": 0.9 * floor},
                                    {"ok": True, "steps_per_s": network, "cpu_us_per_agent_step": 160.0,
                                     "signed": True}, unsigned)


def _out(ratios: list[float], rt_age: int, rt_p99: float, converge_wall: float,
         insecure: list[float | None] | None = None) -> dict:
    pairs = [_pair(3000.0, 3000.0 * r, 3000.0 * r / a if a else None)
             for r, a in zip(ratios, insecure or [1.0] * len(ratios))]
    return {"machine": {"nproc": 2, "cpu_model": "test", "mem_total_mb": 1, "python": "3", "rclpy": "x", "rmw": "y",
                        "loadavg_at_start": [0, 0, 0], "loadavg_at_end": [0, 0, 0]},
            "args": {"steps": 2000},
            "floor": {"pairs": pairs, "rounds": 5000, **bench_pairs.pair_medians(pairs)},
            "converge": {"ok": True, "converged": True, "wall_s": converge_wall, "agents": 128, "t_final": 577.0,
                         "label": "converge N=128", "grouping": "spawn", "processes": 1, "agents_per_process": 128,
                         "horizon_steps": 57700, "outcome": "converged", "steps_per_s": 1500.0, "max_abs_error": 9e-4},
            "realtime": [{"rate_hz": 1000.0, "seconds": 60.0, "ok": True, "steps_per_s": 1000.0,
                          "max_age_steps": rt_age + 7, "age_steps": {"p99": 1, "p99.9": rt_age, "max": rt_age + 7},
                          "converged": True, "max_abs_error": 1e-4, "tolerance": 1e-3,
                          "step_period_ms": {"p50": 1.0, "p99": rt_p99, "max": 3.0}}]}


def _verdict(out: dict) -> dict[str, bool]:
    report.summarize(out)
    return {v["figure"]: v["ok"] for v in out["verdict"]}


def test_targets_met_and_missed_are_told_apart():
    good = _verdict(_out([0.95, 0.92, 0.88], rt_age=2, rt_p99=1.6, converge_wall=80.0))
    assert good["4 agents, lockstep, 1/process: network / raw floor, median of pairs"] is True   # median 0.92
    assert all(ok for name, ok in good.items() if "realtime" in name or "N=128" in name)
    bad = _verdict(_out([0.95, 0.85, 0.80], rt_age=3, rt_p99=2.4, converge_wall=130.0))
    assert bad["4 agents, lockstep, 1/process: network / raw floor, median of pairs"] is False   # median 0.85
    # judged: the p99.9 age (3 > 2) and the p99 period; the max age (10) is reported, not judged
    assert [ok for name, ok in bad.items() if "realtime" in name] == [False, True, True, False]
    assert [ok for name, ok in bad.items() if "N=128" in name] == [False]


def test_the_table_shows_every_pair_and_the_median():
    out = _out([0.5, 0.7, 0.6], rt_age=1, rt_p99=1.2, converge_wall=60.0)
    report.summarize(out)
    text = report.format_table(out)
    assert "median ratio 0.60" in text
    assert sum(1 for line in text.splitlines() if line.strip().startswith(("1 ", "2 ", "3 "))) >= 3
    assert "1000" in text and "p99" in text


AUTH = "4 agents, lockstep: signed / --insecure steps/s, median of pairs"


def test_the_signed_network_is_judged_against_the_unsigned_one_of_its_pairs():
    # signed / insecure per pair 0.97, 0.93, 0.96: median 0.96 >= 0.95, whatever the floor ratios
    out = _out([0.5, 0.7, 0.6], rt_age=1, rt_p99=1.2, converge_wall=60.0, insecure=[0.97, 0.93, 0.96])
    assert out["floor"]["median_auth_ratio"] == pytest.approx(0.96)
    assert _verdict(out)[AUTH] is True
    text = report.format_table(out)
    assert "median signed / insecure 0.960" in text
    rows = [ln.split() for ln in text.splitlines() if ln.split()[:1] in (["1"], ["2"], ["3"]) and "." in ln]
    assert [r[-1] for r in rows] == ["0.970", "0.930", "0.960"]
    # 0.97, 0.90, 0.94: median 0.94 misses; an unsigned run that failed drops its pair and is listed
    out = _out([0.5, 0.7, 0.6, 0.6], rt_age=1, rt_p99=1.2, converge_wall=60.0, insecure=[0.97, 0.90, 0.94, None])
    assert out["floor"]["median_auth_ratio"] == pytest.approx(0.94)
    assert out["floor"]["pairs"][3]["auth_ratio"] is None
    assert _verdict(out)[AUTH] is False
    assert "floor pair 4" in out["failed_runs"]


def _large(ratio: float, startup: float, teardown: float, ok: bool = True, error: float = 4e-4) -> dict:
    net = {"ok": ok, "exit_code": 0 if ok else 3, "processes": 1, "startup_s": startup, "stepping_s": 100.0,
           "converged": error <= 1e-3, "max_abs_error": error,
           "teardown_s": teardown, "wall_s": startup + 100.0 + teardown, "build_s": startup / 2,
           "results_on_disk_s": 0.5, "end_s": teardown + 2.0, "steps_per_s": 10.0 * ratio, "loadavg_before": 1.0,
           "procs": {"agent": {"rss_peak_mb_max": 600.0, "cpu_s_total": 130.0}}}
    if not ok:
        net.update(error="timeout: the run took longer than 900 s")
    sim = {"ok": True, "wall_s": 100.0, "process_wall_s": 103.0, "steps_per_s": 10.0, "rss_peak_mb": 400.0,
           "cpu_s": 100.0}
    batched = dict(sim, steps_per_s=40.0, wall_s=25.0)
    return {"agents": 1024, "edges": 5119, "seed": 2, "steps": 4500, "t_final": 45.0, "tolerance": 1e-3,
            "network": net, "simulate": sim, "simulate_batched": batched, "ratio_batched": ratio / 4,
            "max_abs_y_difference_batched": 0.0,
            **({"ratio": ratio, "max_abs_y_difference": 0.0} if ok else {})}


def test_the_large_run_has_its_own_section_and_verdicts():
    out = _out([0.95] * 5, 1, 1.0, 60.0)
    out["large"] = _large(1.4, 20.0, 4.0)
    got = _verdict(out)
    large = {k: v for k, v in got.items() if k.startswith("N=1024")}
    assert len(large) == 5 and all(large.values()), large
    table = report.format_table(out)
    assert "8. large: N=1024" in table and "network / simulate steps/s 1.40" in table
    assert "network converged: max |y - y*| at the end 4.0e-04 (tolerance 0.001)" in table
    assert "not judged) 0.35; max |y_network - y_batched| 0.0e+00" in table
    out["large"] = _large(0.3, 90.0, 40.0, error=2e-3)
    large = {k: v for k, v in _verdict(out).items() if k.startswith("N=1024")}
    assert sum(large.values()) == 1, large          # exit 0 only: convergence, ratio, start-up and teardown missed
    assert "network NOT converged" in report.format_table(out)
    out["large"] = _large(1.0, 20.0, 4.0, ok=False)
    got = _verdict(out)
    exit_row = "N=1024, 4500 steps, spawn's grouping: exit code (0 = finished)"
    assert "large N=1024" in out["failed_runs"] and not got[exit_row]
    assert "FAILED after" in report.format_table(out)


def test_the_paced_raw_floor_is_printed_and_reported_beside_the_1khz_network_not_judged():
    out = _out([0.95], rt_age=9, rt_p99=4.0, converge_wall=80.0)
    row = out["realtime"][0]
    row["floor"] = {"ok": True, "rounds_per_s": 1000.0, "age_steps": {"p99.9": 50, "max": 60},
                    "step_period_ms": {"p50": 1.0, "p99": 1.86, "max": 13.7}, "cpu_us_per_agent_round": 404.0}
    row["floor_model"] = {"ok": False, "error": "exits [0, 3, 0, 0]: floor agent 2: TimeoutError"}
    report.summarize(out)
    verdict = {v["figure"]: v for v in out["verdict"]}
    beside = {name: v for name, v in verdict.items() if "beside" in name}
    assert beside["realtime 1000 Hz, raw rclpy floor: p99.9 age (steps), beside"]["value"] == 50
    assert beside["realtime 1000 Hz, raw rclpy floor: p99 period (ms), beside"]["value"] == 1.86
    assert all(v["target"] == "-" for v in beside.values())
    assert beside["realtime 1000 Hz, floor + model: p99 period (ms), beside"]["value"] is None
    text = report.format_table(out)
    floor_line = next(line for line in text.splitlines() if "raw rclpy floor" in line and "404" in line)
    assert "50" in floor_line and "1.86" in floor_line
    assert "floor + model: FAILED: exits [0, 3, 0, 0]" in text


def test_a_paced_floor_pools_its_agents_ages_and_keeps_the_slowest_rate_and_worst_periods():
    ages_a, ages_b = [0] * 64, [0] * 64
    ages_a[1], ages_b[1], ages_b[5] = 990, 995, 5          # 1990 ages of 1, 5 of 5 (p99.9 -> 5)
    lines = [{"rounds": 1000, "run_s": 1.0, "joined_at": 0, "age_counts": ages_a,
              "step_period_ms": {"p50": 1.0, "p99": 1.5, "max": 3.0}},
             {"rounds": 1000, "run_s": 1.25, "joined_at": 2, "age_counts": ages_b,
              "step_period_ms": {"p50": 1.0, "p99": 2.5, "max": 9.0}}]
    f = bench_floor.paced_figures(lines, 1000.0)
    assert f["rounds_per_s"] == 800.0 and f["joined_at"] == 2
    assert f["age_steps"] == {"n": 1990, "p50": 1, "p99": 1, "p99.9": 5, "max": 5}
    assert f["step_period_ms"] == {"p50": 1.0, "p99": 2.5, "max": 9.0}


def _scale_row(grouping: str, processes: int, steps_per_s: float, messages: float) -> dict:
    return {"agents": 128, "edges": 191, "grouping": grouping, "agents_per_process": 128 // processes,
            "processes": processes, "ok": True, "steps": 2000, "steps_reduced": False, "steps_per_s": steps_per_s,
            "agent_steps_per_s": 128 * steps_per_s, "wall_s": 10.0, "startup_and_teardown_s": 3.0,
            "max_abs_error": 0.5, "procs": {}, "reference": {}, "coupling_messages_per_step": messages,
            "label": f"N=128 ({grouping})"}


@pytest.mark.parametrize("bundled,ok", [(600.0, True), (400.0, False)])
def test_processes_that_send_bundles_are_judged_against_one_process(bundled, ok):
    out = _out([0.9], rt_age=1, rt_p99=1.2, converge_wall=60.0)
    out["scale"] = [_scale_row("spawn", 1, 1000.0, 0.2), _scale_row("4/core", 8, bundled, 56.0),
                    _scale_row("4/core, no bundles", 8, 55.0, 180.0)]
    out["scale"][2]["floor"] = {"ok": True, "rounds_per_s": 410.0, "cpu_us_per_round": 4700.0,
                                "with_model": {"ok": True, "rounds_per_s": 290.0, "cpu_us_per_round": 6900.0}}
    report.summarize(out)
    verdict = {v["figure"]: v for v in out["verdict"]}
    row = verdict["N=128, 8 procs (bundles) / 1 proc, steps/s"]
    assert row["value"] == pytest.approx(bundled / 1000.0) and row["ok"] is ok
    floor = verdict["  raw rclpy floor of those 8 procs / 1 proc's network"]
    assert floor["value"] == pytest.approx(0.41) and floor["target"] == "-"      # reported, not judged
    with_model = verdict["  the same floor + each process's batch step / 1 proc's network"]
    assert with_model["value"] == pytest.approx(0.29) and with_model["target"] == "-"
    text = report.format_table(out)
    assert "4/core, no bundles" in text and "180.0" in text     # the messages per step, beside
    assert "raw rclpy floor of the bundled exchange, N=128, 8 processes" in text and "410 rounds/s" in text
    assert "(floor + model): 290 rounds/s, CPU 6900 us/round" in text


def test_the_bundled_floor_runs_one_process_per_group_with_a_bundle_sized_message():
    from passcoord_ros.core.scenario import load_scenario
    from pathlib import Path
    scn = load_scenario(Path(__file__).resolve().parent.parent / "config" / "inventory.yaml")   # 1-2, 2-3, 2-4, 3-4
    graph = bench_floor.ProcessGraph(scn, ((1, 2), (3, 4)))
    assert graph.ids == (1, 3)
    assert graph.agent(1).neighbours == [(3, 1.0)] and graph.agent(3).neighbours == [(1, 1.0)]
    assert graph.rows == {1: 1, 3: 2}          # agent 2 is read outside its process; 3 and 4 both are
    assert graph.groups == {1: [1, 2], 3: [3, 4]}                  # with the model: each steps its own batch
    m = bench_floor._BatchModel(str(scn.path), graph.groups[3])
    assert m.batch.ids == [3, 4] and sorted(m.remote) == [2]
    assert bench_floor._head(2)[-8:-4] == (14).to_bytes(4, "little")   # the CDR length: 2 rows of 7 doubles


def test_a_scale_runs_guard_allows_for_the_slowest_grouping_of_the_size_before():
    from passcoord_ros.bench.network import _timeout_for
    # N = 64 on the 2-core Xeon of 2026-12-19: 1 process 38482 agent-steps/s, 8 processes 1709.
    n64 = [{"ok": True, "agent_steps_per_s": 38482.0}, {"ok": True, "agent_steps_per_s": 10121.0},
           {"ok": True, "agent_steps_per_s": 1709.0}, {"ok": False, "agent_steps_per_s": 5.0}]
    expected_8_procs = 2000 * 128 / 1709.0          # 150 s if N = 128 in 8 processes scales as N = 64 did
    assert _timeout_for(2000, 128, n64) >= 2 * expected_8_procs
    assert _timeout_for(2000, 128, []) == pytest.approx(120.0 + 0.05 * 2000 * 32)


def test_the_machine_line_gives_a_cpu_speed_to_compare_machines_by(monkeypatch):
    from types import SimpleNamespace
    from passcoord_ros.bench import procs
    # the thread's CPU clock (not the wall's) around each of 3 rounds: 5, 2 and 3 ms for 1000 iterations
    cpu = iter([10.0, 10.005, 20.0, 20.002, 30.0, 30.003])
    monkeypatch.setattr(procs, "time", SimpleNamespace(thread_time=lambda: next(cpu)))
    ns = procs.python_loop_ns(iterations=1000, repeats=3)
    assert ns == pytest.approx(2000.0)               # the best round's CPU time per iteration
    out = _out([0.5], 1, 1.0, 30.0)
    out["machine"]["python_loop_ns"] = ns
    report.summarize(out)
    assert f"CPU speed: {ns:.1f} ns of CPU per iteration" in report.format_table(out)


def test_a_run_too_short_to_sample_takes_the_cpu_the_agents_counted():
    from passcoord_ros.bench.network import fill_cpu_from_agents
    # K = 4 in one process at 9943 steps/s: 2000 steps in 0.2 s, too short for the 0.1 s sampler.
    procs = {"agent": {"cpu_cores_steady": None}}
    fill_cpu_from_agents(procs, 25.0, 10000.0, 4)
    assert procs["agent"]["cpu_us_per_agent_step"] == 25.0
    assert procs["agent"]["cpu_cores_steady"] == pytest.approx(1.0)    # 25 us x 4 agents x 10^4 steps/s
    sampled = {"agent": {"cpu_cores_steady": 1.6, "cpu_us_per_agent_step": 375.0}}
    fill_cpu_from_agents(sampled, 25.0, 10000.0, 4)
    assert sampled["agent"]["cpu_us_per_agent_step"] == 375.0           # a sampled figure stands
