"""Targets, derived figures, verdict and the printed table of ``passcoord bench``.

:func:`summarize` adds to the result dict what is computed from the runs
(steps per round trip, memory per process and per grouped agent, the verdict,
failed runs); :func:`format_table` renders it.
"""
from __future__ import annotations

#: Targets (docs/BENCHMARK.md): the network against the raw rclpy floor of the same exchange,
#: 128 agents to convergence, realtime at 1 kHz, memory.
TARGET_FLOOR_RATIO = 0.9
#: Issue 17: the signed network (spawn's default, a fresh key) against the same network ``--insecure``.
TARGET_AUTH_RATIO = 0.95
TARGET_RSS_PER_PROCESS_MB = 80.0
TARGET_EXTRA_PER_AGENT_MB = 15.0
TARGET_CONVERGE_WALL_S = 120.0
#: Issue 19: the p99.9 of the age of the neighbour values the 1 kHz steps used (the max is reported beside).
TARGET_P999_AGE_STEPS = 2
TARGET_P99_PERIOD_MS = 2.0
#: The large network (``--large N``, 1024 agents): its steps/s against ``simulate``'s of the same
#: scenario, and its start-up (spawn's call to the first step) and teardown (last step to the agent
#: process's end), which must stay below the supervisor's teardown grace: a finished run never fails.
TARGET_LARGE_OVER_SIMULATE = 0.5
#: Issue 19: 128 agents in 8 processes (4 per core here; one bundle per process pair and step) against one process.
TARGET_BUNDLED_OVER_ONE = 0.5
TARGET_LARGE_STARTUP_S = 60.0
TARGET_LARGE_TEARDOWN_S = 10.0
TARGETS = {"large_network_over_simulate": TARGET_LARGE_OVER_SIMULATE,
           "bundled_over_one_process": TARGET_BUNDLED_OVER_ONE, "large_startup_s": TARGET_LARGE_STARTUP_S,
           "large_teardown_s": TARGET_LARGE_TEARDOWN_S, "network_over_floor_median": TARGET_FLOOR_RATIO,
           "signed_over_insecure_median": TARGET_AUTH_RATIO,
           "rss_per_process_mb": TARGET_RSS_PER_PROCESS_MB,
           "extra_mb_per_grouped_agent": TARGET_EXTRA_PER_AGENT_MB, "converge_wall_s": TARGET_CONVERGE_WALL_S,
           "realtime_1khz_p99_9_age_steps": TARGET_P999_AGE_STEPS, "realtime_1khz_p99_period_ms": TARGET_P99_PERIOD_MS}

EXECUTOR_NAMES = {"waitset": "own wait set (raw take)", "events": "EventsExecutor",
                  "single": "SingleThreadedExecutor"}
SHIPPED = "waitset"


def _lockstep_rss(out: dict, executor: str, k: int) -> float | None:
    """Highest peak RSS per agent process over the runs of one configuration (MB)."""
    values = [r["procs"]["agent"]["rss_peak_mb_mean"] for r in (out.get("lockstep") or {}).get("runs", [])
              if r["ok"] and r["executor"] == executor and r["agents_per_process"] == k and r["procs"].get("agent")]
    return max(values) if values else None


def _memory(out: dict) -> dict:
    mem = {}
    for ex in EXECUTOR_NAMES:
        k1, k2, k4 = (_lockstep_rss(out, ex, k) for k in (1, 2, 4))
        mem[ex] = {"rss_mb_k1": k1, "rss_mb_k2": k2, "rss_mb_k4": k4,
                   "extra_mb_per_agent_k2": k2 - k1 if k1 and k2 else None,
                   "extra_mb_per_agent_k4": (k4 - k1) / 3 if k1 and k4 else None}
    return mem


def _converge_verdict(out: dict) -> dict | None:
    c = out.get("converge")
    if c:
        wall = c["wall_s"] if c.get("ok") else None
        return {"figure": f"N={c['agents']} converged by t = {c['t_final']:g} s, wall (s)",
                "value": wall, "target": f"< {TARGET_CONVERGE_WALL_S:g}",
                "ok": bool(c.get("ok") and c.get("converged") and wall < TARGET_CONVERGE_WALL_S)}
    scale = out.get("scale") or []
    if not scale:
        return None
    n = max(r["agents"] for r in scale)
    rows = [r for r in scale if r["agents"] == n and r.get("projected_wall_to_converge_s")]
    r = min(rows, key=lambda r: r["projected_wall_to_converge_s"]) if rows else None
    how = f", {r['processes']} procs x {r['agents_per_process']}" if r else ""
    return {"figure": f"N={n} projected wall to converge{how} (s)",
            "value": r["projected_wall_to_converge_s"] if r else None, "target": f"< {TARGET_CONVERGE_WALL_S:g}",
            "ok": bool(r and r["projected_wall_to_converge_s"] < TARGET_CONVERGE_WALL_S)}


def _bundle_verdict(out: dict) -> dict | None:
    """Issue 19: N agents in 4 processes per core (bundles between them) against one process, steps/s."""
    scale = out.get("scale") or []
    if not scale:
        return None
    n = max(r["agents"] for r in scale)
    rows = {r["grouping"]: r for r in scale if r["agents"] == n and r["ok"]}
    one = next((r for r in rows.values() if r["processes"] == 1), None)
    many = rows.get("4/core")
    if many is None and not any(r["agents"] == n and r["grouping"] == "4/core" for r in scale):
        return None
    x = many["steps_per_s"] / one["steps_per_s"] if many and one else None
    return {"figure": f"N={n}, {many['processes'] if many else '?'} procs (bundles) / 1 proc, steps/s",
            "value": x, "target": f">= {TARGET_BUNDLED_OVER_ONE:g}",
            "ok": x is not None and x >= TARGET_BUNDLED_OVER_ONE}


def _bundle_floor_rows(out: dict) -> list[dict]:
    """Beside the bundle verdict: the raw floor of the same processes (and with the model) over one process's network.

    Reported, not judged.
    """
    scale = out.get("scale") or []
    floors = [r for r in scale if (r.get("floor") or {}).get("ok")]
    one = next((r for r in scale if floors and r["agents"] == floors[0]["agents"] and r["processes"] == 1
                and r["ok"]), None)
    if not floors or one is None:
        return []
    f = floors[0]
    rows = [{"figure": f"  raw rclpy floor of those {f['processes']} procs / 1 proc's network",
             "value": f["floor"]["rounds_per_s"] / one["steps_per_s"], "target": "-", "ok": True}]
    fm = f["floor"].get("with_model") or {}
    if fm.get("ok"):
        rows.append({"figure": "  the same floor + each process's batch step / 1 proc's network",
                     "value": fm["rounds_per_s"] / one["steps_per_s"], "target": "-", "ok": True})
    return rows


def _spawn_grouping_verdict(out: dict) -> dict | None:
    scale = out.get("scale") or []
    if not scale:
        return None
    r = next(r for r in scale if r["agents"] == max(x["agents"] for x in scale) and r["grouping"] == "spawn")
    return {"figure": f"N={r['agents']} with spawn's grouping ({r['processes']} procs x "
                      f"{r['agents_per_process']}) completed (1 = yes)", "value": float(r["ok"]), "target": "1",
            "ok": bool(r["ok"])}


def _realtime_verdict(out: dict) -> list[dict]:
    from .realtime import TARGET_RATE_HZ
    row = next((r for r in out.get("realtime") or [] if r["rate_hz"] == TARGET_RATE_HZ and not r.get("priority")
                and r.get("agents_per_process", 1) == 1), None)
    if row is None:
        return []
    ok = row["ok"]
    p99 = (row.get("step_period_ms") or {}).get("p99") if ok else None
    age = (row.get("age_steps") or {}).get("p99.9") if ok else None
    oldest = row.get("max_age_steps") if ok else None
    return [{"figure": f"realtime {TARGET_RATE_HZ:g} Hz, 4 agents 1/process, {row['seconds']:g} s: "
                       "p99.9 age of the values used (steps)",
             "value": age, "target": f"<= {TARGET_P999_AGE_STEPS}",
             "ok": age is not None and age <= TARGET_P999_AGE_STEPS},
            {"figure": f"realtime {TARGET_RATE_HZ:g} Hz: max_age_steps (reported beside the p99.9)",
             "value": oldest, "target": "-", "ok": oldest is not None},
            {"figure": f"realtime {TARGET_RATE_HZ:g} Hz: converged to {row['tolerance']:g} (1 = yes)",
             "value": float(bool(ok and row.get("converged"))), "target": "1", "ok": bool(ok and row.get("converged"))},
            {"figure": f"realtime {TARGET_RATE_HZ:g} Hz: p99 step period (ms)", "value": p99,
             "target": f"< {TARGET_P99_PERIOD_MS:g}", "ok": p99 is not None and p99 < TARGET_P99_PERIOD_MS}
            ] + _floor_beside(row)


def _floor_beside(row: dict) -> list[dict]:
    """The paced raw floor's p99.9 age and p99 period at the same rate: reported, not judged."""
    out = []
    for key, name in (("floor", "raw rclpy floor"), ("floor_model", "floor + model")):
        f = row.get(key)
        if f is None:
            continue
        ok = bool(f.get("ok"))
        age = (f.get("age_steps") or {}).get("p99.9") if ok else None
        p99 = (f.get("step_period_ms") or {}).get("p99") if ok else None
        out += [{"figure": f"realtime {row['rate_hz']:g} Hz, {name}: p99.9 age (steps), beside", "value": age,
                 "target": "-", "ok": ok},
                {"figure": f"realtime {row['rate_hz']:g} Hz, {name}: p99 period (ms), beside", "value": p99,
                 "target": "-", "ok": ok}]
    return out


def _large_verdicts(lg: dict | None) -> list[dict]:
    """The large network: completed with exit 0, steps/s against simulate's, start-up and teardown."""
    if not lg:
        return []
    net, n = lg["network"], lg["agents"]
    ratio = lg.get("ratio")
    start, down = net.get("startup_s") if net["ok"] else None, net.get("teardown_s") if net["ok"] else None
    return [{"figure": f"N={n}, {lg['steps']} steps, spawn's grouping: exit code (0 = finished)",
             "value": float(net.get("exit_code", 3)), "target": "0", "ok": net.get("exit_code") == 0},
            {"figure": f"N={n}: max |y - y*| at t = {lg.get('t_final', '?')} s (converged)",
             "value": net.get("max_abs_error") if net["ok"] else None, "target": f"<= {lg.get('tolerance', '?')}",
             "ok": bool(net.get("converged")) if net["ok"] else False},
            {"figure": f"N={n}: network / simulate steps/s", "value": ratio,
             "target": f">= {TARGET_LARGE_OVER_SIMULATE:g}",
             "ok": ratio is not None and ratio >= TARGET_LARGE_OVER_SIMULATE},
            {"figure": f"N={n}: start-up, spawn to the first step (s)", "value": start,
             "target": f"< {TARGET_LARGE_STARTUP_S:g}", "ok": start is not None and start < TARGET_LARGE_STARTUP_S},
            {"figure": f"N={n}: teardown, last step to the process's end (s)", "value": down,
             "target": f"< {TARGET_LARGE_TEARDOWN_S:g}", "ok": down is not None and down < TARGET_LARGE_TEARDOWN_S}]


def _floor_verdicts(fl: dict) -> list[dict]:
    """The pairs' two targets: the signed network over the floor, and signed over ``--insecure``."""
    if not fl:
        return []
    x = fl.get("median_ratio")
    out = [{"figure": "4 agents, lockstep, 1/process: network / raw floor, median of pairs", "value": x,
            "target": f">= {TARGET_FLOOR_RATIO:g}", "ok": x is not None and x >= TARGET_FLOOR_RATIO}]
    if any("auth_ratio" in p for p in fl.get("pairs", [])):
        x = fl.get("median_auth_ratio")
        out.append({"figure": "4 agents, lockstep: signed / --insecure steps/s, median of pairs", "value": x,
                    "target": f">= {TARGET_AUTH_RATIO:g}", "ok": x is not None and x >= TARGET_AUTH_RATIO})
    return out


def _memory_verdicts(mem: dict) -> list[dict]:
    """Peak RSS of one agent process, and what each grouped agent adds."""
    x = mem[SHIPPED]["rss_mb_k1"]
    y = mem[SHIPPED]["extra_mb_per_agent_k4"]
    return [{"figure": "peak RSS per agent process, 1 agent/process (MB)", "value": x,
             "target": f"< {TARGET_RSS_PER_PROCESS_MB:g}", "ok": x is not None and x < TARGET_RSS_PER_PROCESS_MB},
            {"figure": "extra peak RSS per grouped agent, (K=4 - K=1) / 3 (MB)", "value": y,
             "target": f"< {TARGET_EXTRA_PER_AGENT_MB:g}", "ok": y is not None and y < TARGET_EXTRA_PER_AGENT_MB}]


def _pair_failed(p: dict) -> bool:
    """A pair with a run that failed (a pair from before the unsigned network has none of it)."""
    return not (p["floor"]["ok"] and p["network"]["ok"] and p.get("network_insecure", {"ok": True})["ok"])


def _failed_runs(out: dict) -> list[str]:
    """The label of every run that failed."""
    failed = [f"ping-pong {k}" for k, b in (out.get("pingpong") or {}).get("best", {}).items() if b is None]
    failed += [r["label"] for r in (out.get("lockstep") or {}).get("runs", []) if not r["ok"]]
    failed += [r["label"] for r in out.get("scale") or [] if not r["ok"]]
    failed += [f"floor pair {n + 1}" for n, p in enumerate((out.get("floor") or {}).get("pairs", []))
               if _pair_failed(p)]
    failed += [f"realtime {r['rate_hz']:g} Hz" for r in out.get("realtime") or [] if not r["ok"]]
    if out.get("converge") and not out["converge"]["ok"]:
        failed.append(out["converge"]["label"])
    return failed + _large_failed(out.get("large"))


def _large_failed(lg: dict | None) -> list[str]:
    """The large section's failed runs: the network, simulate."""
    if not lg:
        return []
    return ([f"large N={lg['agents']}"] if not lg["network"]["ok"] else []) + \
        ([f"large N={lg['agents']} simulate"] if not lg["simulate"].get("ok") else [])


def summarize(out: dict) -> None:
    """Add ``steps_per_round_trip`` to the lockstep runs, and ``memory``, ``verdict``, ``failed_runs``."""
    rt = (out.get("pingpong") or {}).get("best_round_trips_per_s")
    for r in (out.get("lockstep") or {}).get("runs", []):
        if r["ok"] and rt:
            r["steps_per_round_trip"] = r["steps_per_s"] / rt
    out["memory"] = mem = _memory(out)
    v = _floor_verdicts(out.get("floor") or {})
    v += [x for x in (_spawn_grouping_verdict(out), _converge_verdict(out), _bundle_verdict(out)) if x]
    v += _bundle_floor_rows(out)
    v += _realtime_verdict(out)
    v += _large_verdicts(out.get("large"))
    v += _memory_verdicts(mem)
    if out.get("interrupted"):
        for x in v:
            x["ok"] = x["ok"] if x["value"] is not None else None
    out["verdict"] = v
    out["failed_runs"] = _failed_runs(out)


def _f(v, fmt: str = ".1f") -> str:
    return "-" if v is None else format(v, fmt)


def _ok(flag) -> str:
    return {True: "ok", False: "MISSED", None: "not measured"}[flag]


def _retries(rows: list[dict]) -> list[str]:
    """One line per failed attempt of a run that was retried."""
    return [f"   retried {r['label']}: attempt failed after {a['wall_s']:.0f} s at step "
            f"{a.get('steps_reached') or 0}: {a['error'].replace(chr(10), ' ')[:110]}"
            for r in rows if r["ok"] for a in r.get("failed_attempts", [])]


def _machine(out: dict) -> list[str]:
    m = out["machine"]
    start, end = m["loadavg_at_start"], m.get("loadavg_at_end") or [0, 0, 0]
    return ["", "passcoord bench", "=" * 15,
            f"machine: {m['nproc']} cores ({m['cpu_model']}), {m['mem_total_mb']} MB RAM, Python {m['python']}, "
            f"rclpy {m['rclpy']}, {m['rmw']}",
            *([f"CPU speed: {m['python_loop_ns']:.1f} ns of CPU per iteration of a bare Python loop "
               "(best of 3, to compare machines)"] if m.get("python_loop_ns") else []),
            f"load average (1/5/15 min): {start[0]:.2f} {start[1]:.2f} {start[2]:.2f} at start, "
            f"{end[0]:.2f} {end[1]:.2f} {end[2]:.2f} at end", ""]


def _pair_row(n: int, p: dict) -> str:
    """One pair of the floor table: floor, floor + model, the signed network, the unsigned one, the ratios."""
    f, fm, r, ri = p["floor"], p.get("floor_with_model") or {}, p["network"], p.get("network_insecure") or {}
    cpu, cpu_i = r.get("cpu_us_per_agent_step"), ri.get("cpu_us_per_agent_step")
    agents = r.get("agents", 4)
    bad = [x.get("error", "") for x in (f, fm, r, ri) if x and not x.get("ok")]
    return (f"   {n + 1:4d} {_f(f.get('rounds_per_s'), '.0f'):>9s} {_f(f.get('cpu_us_per_round'), '.0f'):>7s} "
            f"{_f(fm.get('rounds_per_s'), '.0f'):>9s} {_f(p.get('floor_with_model_ratio'), '.2f'):>6s} "
            f"{_f(r.get('steps_per_s'), '.0f'):>9s} {_f(agents * cpu if cpu else None, '.0f'):>7s} "
            f"{_f(p['ratio'], '.2f'):>6s} {_f(ri.get('steps_per_s'), '.0f'):>9s} "
            f"{_f(agents * cpu_i if cpu_i else None, '.0f'):>7s} {_f(p.get('auth_ratio'), '.3f'):>8s}"
            + ("   FAILED: " + bad[0][:100] if bad else ""))


def _floor(fl: dict) -> list[str]:
    lines = [f"1. the network against the raw rclpy floor of the same exchange: 4 processes, Fig. 1 graph, "
             f"{fl['rounds']} rounds, interleaved pairs",
             "   floor: one Float64MultiArray topic per agent, 7 doubles, coupling QoS, own wait set, raw take and",
             "   publish, nothing signed; round k starts when every neighbour's round k-1 is in. network: spawn "
             "lockstep,",
             "   1 agent/process, monitor on, signed with a fresh key (spawn's default); insecure: the same network "
             "with --insecure",
             f"   {'':4s} {'floor':>17s} {'floor+model':>16s} {'network (signed)':>24s} "
             f"{'network --insecure':>17s} {'signed/':>8s}",
             f"   {'pair':>4s} {'rounds/s':>9s} {'CPU us':>7s} {'rounds/s':>9s} {'/floor':>6s} {'steps/s':>9s} "
             f"{'CPU us':>7s} {'/floor':>6s} {'steps/s':>9s} {'CPU us':>7s} {'insecure':>8s}"]
    lines += [_pair_row(n, p) for n, p in enumerate(fl["pairs"])]
    lines.append(f"   median ratio {_f(fl['median_ratio'], '.2f')} (target >= {TARGET_FLOOR_RATIO:g}); medians: floor "
                 f"{_f(fl['median_floor_rounds_per_s'], '.0f')} rounds/s, network "
                 f"{_f(fl['median_network_steps_per_s'], '.0f')} steps/s")
    if any("auth_ratio" in p for p in fl["pairs"]):
        lines.append(f"   median signed / insecure {_f(fl.get('median_auth_ratio'), '.3f')} (target >= "
                     f"{TARGET_AUTH_RATIO:g}); medians: insecure network "
                     f"{_f(fl.get('median_network_insecure_steps_per_s'), '.0f')} steps/s; CPU us per agent-step "
                     f"{_f(fl.get('median_network_cpu_us_per_agent_step'), '.0f')} signed, "
                     f"{_f(fl.get('median_network_insecure_cpu_us_per_agent_step'), '.0f')} insecure")
        lines.append("   the two networks of a pair run one after the other, which goes first alternating")
    lines.append("   floor+model: the floor that also steps each agent's model (AgentModel.step) every round: what "
                 "computing the step alone costs;")
    lines.append(f"   median {_f(fl.get('median_floor_with_model_ratio'), '.2f')} of the floor")
    lines.append("   CPU us: all 4 agent processes, all threads, per round/step (the network's from its start barrier)")
    return lines + [""]


def _factors(fx: dict) -> list[str]:
    lines = ["   the gap, one factor at a time: the floor with what the network adds (median of 2 interleaved runs)",
             f"   {'configuration':32s} {'rounds/s':>9s} {'of floor':>9s} {'CPU us/round':>13s}   runs"]
    for name, v in fx.items():
        runs = ", ".join(f"{x:.0f}" for x in v["runs"] if x)
        lines.append(f"   {name:32s} {_f(v['rounds_per_s'], '.0f'):>9s} {_f(v['of_floor'], '.2f'):>9s} "
                     f"{_f(v['cpu_us_per_round'], '.0f'):>13s}   ({runs})")
    lines.append("   model: AgentModel.step every round; events: liveliness handlers taken in the wait set; profile: "
                 "the agents' reader profile")
    return lines + [""]


def _realtime(rows: list[dict]) -> list[str]:
    lines = ["5. realtime: 4 agents (random inventory, N = 4), K agents/process, speed 1, dt = 1 / rate",
             f"   {'rate Hz':>8s} {'FIFO':>4s} {'K':>2s} {'run s':>6s} {'steps/s':>8s} {'age p99.9':>9s} "
             f"{'max age':>8s} "
             f"{'converged':>9s} "
             f"{'err at end':>10s} "
             f"{'p50 ms':>7s} {'p99 ms':>7s} {'max ms':>7s} {'CPU us/ag-step':>14s}"]
    for r in rows:
        if not r["ok"]:
            lines.append(f"   {r['rate_hz']:8.0f} {r.get('priority') or '-':>4} {r.get('agents_per_process', 1):2d} "
                         f"{r['seconds']:6.0f} FAILED: "
                         f"{r['error'][:120]}")
            continue
        p = r.get("step_period_ms") or {}
        lines.append(f"   {r['rate_hz']:8.0f} {r.get('priority') or '-':>4} {r.get('agents_per_process', 1):2d} "
                     f"{r['seconds']:6.0f} {r['steps_per_s']:8.0f} "
                     f"{_f((r.get('age_steps') or {}).get('p99.9'), 'd'):>9s} "
                     f"{r['max_age_steps']:8d} "
                     f"{str(bool(r['converged'])):>9s} {r['max_abs_error']:10.2e} {_f(p.get('p50'), '.2f'):>7s} "
                     f"{_f(p.get('p99'), '.2f'):>7s} {_f(p.get('max'), '.1f'):>7s} "
                     f"{_f(r.get('cpu_us_per_agent_step'), '.0f'):>14s}")
        for key, name in (("floor", "raw rclpy floor"), ("floor_model", "floor + model")):
            f = r.get(key)
            if f is None:
                continue
            if not f.get("ok"):
                lines.append(f"     {name}: FAILED: {(f.get('error') or '')[:120]}")
                continue
            fp, fa = f.get("step_period_ms") or {}, f.get("age_steps") or {}
            lines.append(f"     {name:>22s} {f['rounds_per_s']:8.0f} {_f(fa.get('p99.9'), 'd'):>9s} "
                         f"{_f(fa.get('max'), 'd'):>8s} {'':>9s} {'':>10s} {_f(fp.get('p50'), '.2f'):>7s} "
                         f"{_f(fp.get('p99'), '.2f'):>7s} {_f(fp.get('max'), '.1f'):>7s} "
                         f"{_f(f.get('cpu_us_per_agent_round'), '.0f'):>14s}")
    lines.append("   age: of the oldest neighbour value a step used, in steps (p99.9 over every agent's steps, and "
                 "the max); periods: the worst agent's;")
    lines.append("   raw rclpy floor: the same pattern without the node (4 processes, one wait per round on the "
                 "grid, 7 doubles, coupling QoS), its max age capped at 63;")
    lines.append("   FIFO: spawn --priority P (SCHED_FIFO for every thread of the agent processes); K: agents per "
                 "process (spawn's default 1 here); the verdict uses the '-', K = 1 row")
    return lines + [""]


def _pingpong(pp: dict) -> list[str]:
    from .pingpong import REPEATS, ROUND_TRIPS, WARMUP
    lines = [f"2. (secondary) raw rclpy ping-pong, 2 processes, Float64MultiArray x6, coupling_qos(8); "
             f"{ROUND_TRIPS} round trips after {WARMUP} warm-up, best of {REPEATS}",
             f"   {'executor':24s} {'round trips/s':>14s} {'median RTT us':>14s} {'p99 RTT us':>11s} "
             f"{'ping CPU us/RT':>15s} {'publish() us':>13s} {'RSS MB':>7s}"]
    for kind, name in EXECUTOR_NAMES.items():
        b = pp["best"].get(kind)
        if not b:
            err = next((r.get("error") for r in pp["runs"][kind]), "not run")
            lines.append(f"   {name:24s} FAILED: {err}")
            continue
        runs = ", ".join(f"{r['round_trips_per_s']:.0f}" for r in pp["runs"][kind] if r["ok"])
        lines.append(f"   {name:24s} {b['round_trips_per_s']:14.0f} {b['rtt_us_median']:14.0f} {b['rtt_us_p99']:11.0f} "
                     f"{b['ping_cpu_us_per_round_trip']:15.0f} {b['publish_us_mean']:13.0f} "
                     f"{_f(b.get('rss_peak_mb_mean')):>7s}   (runs: {runs})")
    if pp.get("events_over_single"):
        lines.append(f"   EventsExecutor / SingleThreadedExecutor = {pp['events_over_single']:.2f}x round trips/s")
    return lines + [""]


def _lockstep(out: dict) -> list[str]:
    lock = out["lockstep"]
    lines = [f"3. the paper's inventory network (4 agents, Fig. 1 graph) through spawn, lockstep, "
             f"{out['args']['steps']} steps, monitor on; best of the runs",
             f"   {'agents/process, executor':34s} {'procs':>5s} {'steps/s':>8s} {'/RT/s':>6s} {'':7s}"
             f"{'wall s':>7s} {'RSS MB/proc':>12s} {'CPU cores':>10s} {'CPU us/agent-step':>18s}"]
    for key, r in lock["best"].items():
        ex, k = key.split("/k")
        name = f"K={k} {EXECUTOR_NAMES[ex]}" + (" (default)" if ex == SHIPPED else "")
        a = r["procs"].get("agent", {})
        ratio = r.get("steps_per_round_trip")
        runs = ", ".join(f"{x['steps_per_s']:.0f}" for x in lock["runs"]
                         if x["ok"] and x["executor"] == ex and x["agents_per_process"] == int(k))
        lines.append(f"   {name:34s} {r['processes']:5d} {r['steps_per_s']:8.0f} {_f(ratio, '.2f'):>6s} "
                     f"{'':7s}{r['wall_s']:7.1f} "
                     f"{_f(a.get('rss_peak_mb_mean')):>12s} {_f(a.get('cpu_cores_steady'), '.2f'):>10s} "
                     f"{_f(a.get('cpu_us_per_agent_step'), '.0f'):>18s}   (runs: {runs})")
    for r in lock["runs"]:
        if not r["ok"]:
            lines.append(f"   {r['label']} FAILED: {r['error'][:160]}")
    lines += _retries(lock["runs"])
    for k in (1, 2, 4):
        e, s = lock["best"].get(f"events/k{k}"), lock["best"].get(f"single/k{k}")
        if e and s:
            x = e["steps_per_s"] / s["steps_per_s"]
            lines.append(f"   K={k}: EventsExecutor / SingleThreadedExecutor = {x:.2f}x steps/s")
    lines.append("   /RT/s: steps/s / round trips/s of the fastest ping-pong variant (for comparison; no target)")
    b = lock["best"].get(f"{SHIPPED}/k1")
    cpu = b["procs"].get("agent", {}).get("cpu_us_per_agent_step") if b else None
    if cpu:
        cores = out["machine"]["nproc"]
        lines.append(f"   CPU ceiling, K=1 {EXECUTOR_NAMES[SHIPPED]}: {cores} cores / ({b['agents']} agents x "
                     f"{cpu:.0f} us per agent-step) = {cores * 1e6 / (b['agents'] * cpu):.0f} steps/s")
    mon = next((r["procs"]["monitor"] for r in lock["best"].values() if r["procs"].get("monitor")), None)
    if mon:
        lines.append(f"   monitor process: {mon['rss_peak_mb_mean']:.1f} MB peak RSS, "
                     f"{_f(mon.get('cpu_cores_steady'), '.2f')} cores while stepping")
    return lines + [""]


def _scale(out: dict) -> list[str]:
    from .network import SCALE_BUDGET_S
    from .scenarios import TOLERANCE
    lines = ["4. scale: random connected graph (tree + N/2 chords) through spawn (default executor), lockstep",
             f"   {'N':>4s} {'edges':>5s} {'grouping':18s} {'K':>3s} {'procs':>5s} {'msg/step':>8s} {'steps':>6s} "
             f"{'steps/s':>8s} "
             f"{'agent-steps/s':>13s} {'wall s':>7s} {'start+stop':>10s} {'err at end':>10s} {'RSS MB/proc':>11s} "
             f"{'MB/agent':>8s} {'CPU us/ag-step':>14s} {'ref t_conv s':>12s} {'proj. wall s':>12s}"]
    for r in out["scale"]:
        head = (f"   {r['agents']:4d} {r['edges']:5d} {r['grouping']:18s} {r['agents_per_process']:3d} "
                f"{r['processes']:5d}")
        if not r["ok"]:
            err = r["error"].replace("\n", " ")[:150]
            lines.append(f"{head} FAILED after {r['wall_s']:.0f} s at step {r.get('steps_reached', 0)}: {err}")
            continue
        a = r["procs"].get("agent", {})
        ref = r.get("reference") or {}
        mb_agent = a["pss_peak_mb_total"] / r["agents"] if a.get("pss_peak_mb_total") else None
        lines.append(f"{head} {_f(r.get('coupling_messages_per_step'), '.1f'):>8s} "
                     f"{r['steps']:6d}{'*' if r['steps_reduced'] else ' '}{r['steps_per_s']:7.1f} "
                     f"{r['agent_steps_per_s']:13.0f} {r['wall_s']:7.1f} {r['startup_and_teardown_s']:10.1f} "
                     f"{_f(r.get('max_abs_error'), '10.2e'):>10s} {_f(a.get('rss_peak_mb_mean')):>11s} "
                     f"{_f(mb_agent):>8s} {_f(a.get('cpu_us_per_agent_step'), '.0f'):>14s} "
                     f"{_f(ref.get('t_converge_s') if ref.get('converged') else None):>12s} "
                     f"{_f(r.get('projected_wall_to_converge_s'), '.0f'):>12s}")
    for r in out["scale"]:
        f = r.get("floor")
        if f:
            lines.append(f"   raw rclpy floor of the bundled exchange, N={r['agents']}, {r['processes']} processes "
                         f"(one message of the bundle's size per process and round): " + (
                             f"{f['rounds_per_s']:.0f} rounds/s, CPU {f['cpu_us_per_round']:.0f} us/round (all "
                             f"processes)" if f.get("ok") else f"FAILED: {f.get('error')}"))
            fm = f.get("with_model")
            if fm:
                lines.append("   the same floor, each process also stepping its agents as one batch every round "
                             "(floor + model): " + (f"{fm['rounds_per_s']:.0f} rounds/s, CPU "
                                                    f"{fm['cpu_us_per_round']:.0f} us/round" if fm.get("ok")
                                                    else f"FAILED: {fm.get('error')}"))
    lines += _retries(out["scale"])
    if any(r.get("steps_reduced") for r in out["scale"] if r["ok"]):
        lines.append(f"   * fewer steps than --steps, so the run fits about {SCALE_BUDGET_S:g} s of stepping")
    lines += ["   grouping: spawn = spawn's default (1 agent per process up to 4 per core, else all in one process,",
              "   stepped as one batch); 1/core, 4/core, 1 proc = --agents-per-process K for that many processes",
              "   (between processes of several agents one bundle per process pair and step; 'no bundles':",
              "   --no-bundles, a message per cut edge).  msg/step: coupling messages all processes sent per step",
              "   MB/agent: total PSS of the agent processes (shared pages split) / N.  ref t_conv: simulated time the",
              f"   continuous closed loop needs to stay within {TOLERANCE:g} of y* (matrix exponential).  proj. wall: "
              "start+stop + ref steps / steps/s."]
    c = out.get("converge")
    if c:
        lines.append(f"   converge N={c['agents']} ({c['grouping']}: {c['processes']} processes x "
                     f"{c['agents_per_process']}), "
                     f"{c['horizon_steps']} steps to t = {c['t_final']:g} s: {c['outcome']}, wall {c['wall_s']:.0f} s"
                     + (f", {c['steps_per_s']:.1f} steps/s, max |y - y*| {c['max_abs_error']:.2e}" if c["ok"] else ""))
    return lines + [""]


def _large(lg: dict) -> list[str]:
    """The large network against simulate: phases, memory, steps/s, CPU."""
    net, sim = lg["network"], lg["simulate"]
    a = (net.get("procs") or {}).get("agent", {})
    mon = (net.get("procs") or {}).get("monitor", {})
    lines = [f"8. large: N={lg['agents']} inventories, random connected graph (seed {lg['seed']}, "
             f"{lg['edges']} edges), {lg['steps']} steps (t = {_f(lg.get('t_final'), 'g')} s), lockstep, "
             f"spawn's grouping ({net.get('processes', '?')} agent process(es)), signed",
             f"   {'':10s} {'start-up s':>10s} {'stepping s':>10s} {'teardown s':>10s} {'wall s':>7s} "
             f"{'steps/s':>8s} {'peak RSS MB':>11s} {'CPU s':>7s}  exit"]
    if net["ok"]:
        lines.append(f"   {'network':10s} {_f(net.get('startup_s')):>10s} {_f(net.get('stepping_s')):>10s} "
                     f"{_f(net.get('teardown_s')):>10s} {_f(net.get('wall_s')):>7s} {_f(net['steps_per_s']):>8s} "
                     f"{_f(a.get('rss_peak_mb_max')):>11s} {_f(a.get('cpu_s_total')):>7s}  {net['exit_code']}")
    else:
        lines.append(f"   {'network':10s} FAILED after {_f(net.get('wall_s'), '.0f')} s (exit {net.get('exit_code')}): "
                     f"{net.get('error', '')[:140]}")
    if sim.get("ok"):
        lines.append(f"   {'simulate':10s} {'-':>10s} {_f(sim['wall_s']):>10s} {'-':>10s} "
                     f"{_f(sim['process_wall_s']):>7s} "
                     f"{_f(sim['steps_per_s']):>8s} {_f(sim.get('rss_peak_mb')):>11s} {_f(sim.get('cpu_s')):>7s}  0")
    else:
        lines.append(f"   {'simulate':10s} FAILED: {sim.get('error', '')[:140]}")
    bat = lg.get("simulate_batched")
    if bat and bat.get("ok"):
        lines.append(f"   {'batched':10s} {'-':>10s} {_f(bat['wall_s']):>10s} {'-':>10s} "
                     f"{_f(bat['process_wall_s']):>7s} {_f(bat['steps_per_s']):>8s} "
                     f"{_f(bat.get('rss_peak_mb')):>11s} {_f(bat.get('cpu_s')):>7s}  0")
    elif bat:
        lines.append(f"   {'batched':10s} FAILED: {bat.get('error', '')[:140]}")
    lines.append(f"   network / simulate steps/s {_f(lg.get('ratio'), '.2f')} "
                 f"(target >= {TARGET_LARGE_OVER_SIMULATE:g}); "
                 f"max |y_network - y_simulate| at the end {_f(lg.get('max_abs_y_difference'), '.1e')}")
    if bat:
        lines.append(f"   network / batched simulate (simulate --scheme batched: the computation alone, one batch; "
                     f"not judged) {_f(lg.get('ratio_batched'), '.2f')}; max |y_network - y_batched| "
                     f"{_f(lg.get('max_abs_y_difference_batched'), '.1e')}")
    if net["ok"]:
        lines.append(f"   network {'converged' if net.get('converged') else 'NOT converged'}: max |y - y*| at the end "
                     f"{_f(net.get('max_abs_error'), '.1e')} (tolerance {_f(lg.get('tolerance'), 'g')}); simulate "
                     f"{_f(sim.get('max_abs_error'), '.1e')}")
        lines.append(f"   start-up: spawn's call to the first step (the agent process built its nodes in "
                     f"{_f(net.get('build_s'))} s); teardown: last step to the agent process's end (results on disk "
                     f"after {_f(net.get('results_on_disk_s'))} s); spawn returned {_f(net.get('end_s'))} s after "
                     f"the last step")
        lines.append(f"   monitor process: {_f(mon.get('rss_peak_mb_max'))} MB peak RSS, {_f(mon.get('cpu_s_total'))} "
                     f"CPU s; load average before {net.get('loadavg_before', 0):.2f}")
    return lines + [""]


def _memory_lines(out: dict) -> list[str]:
    lines = ["6. memory: peak RSS (VmHWM) per agent process, max over the lockstep runs"]
    for ex, m in out["memory"].items():
        x = m["extra_mb_per_agent_k4"]
        lines.append(f"   {EXECUTOR_NAMES[ex]:24s} K=1 {_f(m['rss_mb_k1'])} MB, K=2 {_f(m['rss_mb_k2'])} MB, "
                     f"K=4 {_f(m['rss_mb_k4'])} MB; extra per grouped agent {_f(x, '.2f')} MB (K=4), "
                     f"{_f(m['extra_mb_per_agent_k2'], '.2f')} MB (K=2)")
    pp = [b["rss_peak_mb_mean"] for b in (out.get("pingpong") or {}).get("best", {}).values()
          if b and b.get("rss_peak_mb_mean")]
    if pp:
        lines.append(f"   raw rclpy ping-pong process (same message and QoS): {min(pp):.1f} MB peak RSS")
    fp = out.get("import_footprint_mb")
    if fp:
        lines.append("   where an agent process's RSS goes (a fresh process, VmRSS after each layer, MB):")
        prev = None
        for name, value in fp:
            if "modules" in name:
                lines.append(f"     {name:46s} {value:7d}")
            else:
                step = f"   (+{value - prev:.1f})" if prev is not None else ""
                lines.append(f"     {name:46s} {value:7.1f}{step}")
                prev = value
    return lines + [""]


def format_table(out: dict) -> str:
    """The human-readable report."""
    lines = _machine(out)
    if out.get("floor"):
        lines += _floor(out["floor"])
    if out.get("factors"):
        lines += _factors(out["factors"])
    if out.get("pingpong"):
        lines += _pingpong(out["pingpong"])
    if out.get("lockstep"):
        lines += _lockstep(out)
    if out.get("scale"):
        lines += _scale(out)
    if out.get("realtime"):
        lines += _realtime(out["realtime"])
    if out.get("large"):
        lines += _large(out["large"])
    if out.get("lockstep"):
        lines += _memory_lines(out)
    hp = out.get("hot_path_us")
    if hp:
        lines += ["7. hot path of one agent step, in-process, no ROS traffic (us per call, best of 5 batches):",
                  "   " + ", ".join(f"{k} {v:.1f}" for k, v in hp.items()), ""]
    lines.append("verdict")
    for v in out.get("verdict", []):
        lines.append(f"   {v['figure']:62s} {_f(v['value'], '9.2f'):>9s}  target {v['target']:6s} {_ok(v['ok'])}")
    if any("projected" in v["figure"] for v in out.get("verdict", [])):
        lines.append("   (projected: start+stop + reference steps / measured steps/s; --converge measures it)")
    if out.get("failed_runs"):
        lines.append(f"failed runs: {', '.join(out['failed_runs'])}")
    lines.append(f"bench wall time {out.get('bench_wall_s', 0):.0f} s; leftover processes killed: "
                 f"{len(out.get('leftover_processes_killed', []))}")
    return "\n".join(lines)
