"""Lockstep runs of the network through :func:`spawn_network`, as ``passcoord spawn`` runs it.

* the paper's 4-agent network with 1, 2 and 4 agents per process, each with
  the agent node's EventsExecutor (the shipped default) and, for comparison,
  ``-p executor:=single`` (``RunOptions.extra_params``);
* N agents on random graphs with spawn's own grouping and defaults, and with
  2 processes per core where spawn would start more (``--agents-per-process``);
* the largest N through spawn up to a little past the time the reference needs
  to converge, against the 2-minute target.

Every run gets its own domain and its own copy of the scenario (the path marks
its processes for the sampler); spawn's run directory, kept when a run fails,
is read for the reason and removed.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import time
from pathlib import Path

from ..core.record import last_complete_line
from ..network.plan import RunOptions, choose_groups, network_plan
from ..protocol import Cause
from ..network.spawn import RunFailed, spawn_network
from .procs import INTERRUPTS, Domains, ProcSampler, kill_leftovers, log
from .scenarios import copy_scenario, reference_convergence, scale_scenario

LOCKSTEP_K = (1, 2, 4)
#: The scale table's name of a grouping run with ``--no-bundles``.
UNBUNDLED = "4/core, no bundles"
LOCKSTEP_EXECUTORS = ("waitset", "events", "single")
LOCKSTEP_REPEATS = 3
#: Seconds of stepping allowed to one scale run; larger N get fewer steps to fit.
SCALE_BUDGET_S = 70.0
MIN_STEPS = 200
#: The converge run goes this far past the reference's convergence time (and 1 s more):
#: just enough for the sampled network to be inside the tolerance at its last step, so the
#: run's wall time is the time to converge (the sampled and the continuous loop differ by O(dt)).
CONVERGE_MARGIN = 1.02
CONVERGE_EXTRA_S = 1.0


def run_network(scn, domains: Domains, label: str, per_process: int | None = None,
                executor: str | None = None, timeout: float | None = None, attempts: int = 1,
                monitor: bool = True, insecure: bool = False, bundles: bool = True) -> dict:
    """One lockstep run (retried ``attempts - 1`` times if it fails, e.g. under load).

    Signed with a fresh key as spawn's default, or unsigned with ``insecure`` (``--insecure``);
    the result's ``signed`` says which the plan was.
    """
    errors = []
    for attempt in range(attempts):
        res = _run_once(scn, domains, label, per_process, executor, timeout, monitor, insecure, bundles)
        if res["ok"]:
            break
        errors.append({k: res.get(k) for k in ("error", "steps_reached", "wall_s")})
        if attempt + 1 < attempts:
            log(f"{label}: run failed ({res['error'].splitlines()[0]}); retrying once")
            time.sleep(2.0)
    res["attempts"] = attempt + 1
    if errors:
        res["failed_attempts"] = errors
    return res


def _run_once(scn, domains: Domains, label: str, per_process: int | None, executor: str | None,
              timeout: float | None, monitor: bool = True, insecure: bool = False, bundles: bool = True) -> dict:
    domain = domains.take()
    marker = str(scn.path.parent)
    plan = network_plan(scn, RunOptions(mode="lockstep", per_process=per_process, domain_id=domain, quiet=True,
                                        timeout=timeout, extra_params={"executor": executor} if executor else {},
                                        monitor=monitor, insecure=insecure, bundles=bundles))
    k = choose_groups(len(scn.ids), per_process)
    res = {"label": label, "agents": len(scn.ids), "agents_per_process": k, "executor": executor or "default",
           "processes": math.ceil(len(scn.ids) / k), "steps_asked": scn.steps, "domain": domain,
           "signed": plan.key is not None, "loadavg_before": os.getloadavg()[0]}
    t0 = time.monotonic()
    summary = err = None
    with ProcSampler(marker) as sampler:
        try:
            summary = spawn_network(plan).run_summary
        except KeyboardInterrupt:  # outside spawn's own handler (its start, its summary)
            err = "interrupted"
        except RunFailed as exc:
            err = exc.reason
            INTERRUPTS.seen |= exc.interrupted
        except Exception as exc:  # noqa: BLE001 - one failed run must not lose the others
            err = f"{type(exc).__name__}: {exc}"
    res["leftovers_killed"] = kill_leftovers(marker)
    res.update(ok=summary is not None, wall_s=time.monotonic() - t0)
    if summary is None:
        if err is None and timeout and res["wall_s"] >= timeout:
            err = f"timeout: the run took longer than {timeout:g} s"
        res.update(_failure(sampler.record_dir(), err, scn.ids))
        res["procs"] = sampler.report(None, len(scn.ids))
        INTERRUPTS.check()  # after _failure, which removes what spawn kept
        return res
    steps_per_s = summary.steps_per_s
    run_s = summary.steps / steps_per_s if steps_per_s else None
    res.update(steps=summary.steps, steps_per_s=steps_per_s, run_s=run_s,
               startup_and_teardown_s=summary.wall_s - (run_s or 0.0),
               agent_steps_per_s=steps_per_s * len(scn.ids), converged=summary.converged,
               max_abs_error=summary.max_abs_error, tolerance=scn.tolerance, rejected=summary.rejected,
               cpu_us_per_agent_step=summary.cpu_us_per_agent_step,
               coupling_messages_per_step=summary.coupling_messages_per_step, bundles=bundles)
    res["procs"] = sampler.report(run_s, len(scn.ids), steps_per_s)
    fill_cpu_from_agents(res["procs"], res["cpu_us_per_agent_step"], steps_per_s, len(scn.ids))
    return res


def fill_cpu_from_agents(procs: dict, cpu_us: float | None, steps_per_s: float | None, n_agents: int) -> None:
    """A run too short for the 0.1 s sampler takes the CPU per agent-step the agents counted themselves."""
    a = procs.get("agent")
    if a is None or a.get("cpu_us_per_agent_step") is not None or not (cpu_us and steps_per_s and n_agents):
        return
    a.update(cpu_us_per_agent_step=cpu_us, cpu_cores_steady=cpu_us * steps_per_s * n_agents / 1e6,
             cpu_source="agents")


def _failure(record_dir: str | None, err: str | None, ids: tuple[int, ...]) -> dict:
    """Why the run failed and how far it got, from what spawn kept (then removed)."""
    path = Path(record_dir) if record_dir else None
    if path is None or not path.is_dir():
        return {"error": err or "spawn reported a failed run"}
    facts, last = _kept_facts(path), _kept_last_steps(path)
    reasons = _failure_reasons(path, facts, ids, last)
    text = "; ".join(reasons[:2]) + (f" (+{len(reasons) - 2} more)" if len(reasons) > 2 else "")
    if path.name.startswith("passcoord-") and path.parent == Path(tempfile.gettempdir()):
        shutil.rmtree(path, ignore_errors=True)
        log(f"removed {path} again; the failure is in the table and the JSON")
    return {"error": "; ".join(x for x in (err, text) if x) or "spawn reported a failed run",
            "steps_reached": min(last.values()) if last else 0}


def _kept_facts(path: Path) -> dict[int, dict]:
    """The agents' facts files of a kept run directory, by agent id (unreadable ones skipped)."""
    facts = {}
    for part in path.glob("agent_*.json"):
        try:
            f = json.loads(part.read_text())
            facts[f["agent"]] = f
        except (OSError, ValueError, KeyError):
            continue
    return facts


def _kept_last_steps(path: Path) -> dict[int, int]:
    """The last complete step of each agent's CSV record in a kept run directory."""
    last = {}
    for part in path.glob("agent_*.csv"):
        line = last_complete_line(part)
        last[int(part.stem.split("_")[1])] = int(line.split(",")[0]) if line and line[0].isdigit() else 0
    return last


def _failure_reasons(path: Path, facts: dict[int, dict], ids: tuple[int, ...], last: dict[int, int]) -> list[str]:
    """The agents' own failures (stalls after their cause), else a log's last error, else who did not finish."""
    failed = sorted((i for i, f in facts.items() if f.get("failure")),
                    key=lambda i: (facts[i].get("cause") == Cause.STALLED, i))
    reasons = [f"agent {i}: {facts[i]['failure']}" for i in failed]
    if not reasons:
        reasons = _log_error(path)
    unfinished = [i for i in ids if not facts.get(i, {}).get("done")]
    if not reasons and unfinished:
        at = ", ".join(f"{i} at step {last.get(i, 0)}" for i in unfinished[:6])
        reasons.append(f"not finished: agent {at}" + (f" (+{len(unfinished) - 6} more)" if len(unfinished) > 6 else ""))
    return reasons


def _log_error(path: Path) -> list[str]:
    """The last line mentioning an error in the first agents log that has one."""
    for agents_log in sorted(path.glob("agents_*.log")):
        tail = [ln for ln in agents_log.read_text(errors="replace").splitlines() if "error" in ln.lower()]
        if tail:
            return [f"{agents_log.name}: {tail[-1].strip()}"]
    return []


def run_lockstep(inventory: Path, steps: int, domains: Domains, work: Path) -> dict:
    """The 4-agent network, K = 1, 2, 4 agents per process, both executors, interleaved, best of the repeats."""
    from ..core.scenario import load_scenario
    runs = []
    for rep in range(LOCKSTEP_REPEATS):
        for kk in LOCKSTEP_K:
            for ex in LOCKSTEP_EXECUTORS:
                scn = load_scenario(copy_scenario(inventory, work / f"lockstep_{ex}_k{kk}_{rep}"))
                scn = scn.with_t_final(round(steps * scn.dt, 9))
                r = run_network(scn, domains, f"K={kk} {ex}", kk, ex, timeout=120.0 + 0.05 * steps, attempts=2)
                runs.append(r)
                a = r["procs"].get("agent", {})
                log(f"lockstep K={kk} {ex:6s} #{rep + 1}: " + (
                    f"{r['steps_per_s']:.0f} steps/s, {a.get('rss_peak_mb_mean', 0):.1f} MB/process, "
                    f"load {r['loadavg_before']:.1f}" if r["ok"] else "FAILED: " + r["error"]))
    best = {}
    for kk in LOCKSTEP_K:
        for ex in LOCKSTEP_EXECUTORS:
            ok = [r for r in runs if r["ok"] and r["agents_per_process"] == kk and r["executor"] == ex]
            if ok:
                best[f"{ex}/k{kk}"] = max(ok, key=lambda r: r["steps_per_s"])
    return {"runs": runs, "best": best}


def _scale_steps(n: int, steps: int, prev: dict | None) -> int:
    """``steps``, or fewer when the previous size's throughput says it would not fit the budget."""
    if not prev or not prev.get("agent_steps_per_s"):
        return steps
    fit = int(SCALE_BUDGET_S * 0.8 * prev["agent_steps_per_s"] / n) // 100 * 100
    return max(MIN_STEPS, min(steps, fit))


def _timeout_for(steps: int, n: int, prev_runs: list[dict]) -> float:
    """A run's guard: 4x what the slowest grouping of the previous size would take at this size.

    The slowest, not the best: many processes of several agents run 20x slower than one.
    """
    rates = [r["agent_steps_per_s"] for r in prev_runs if r.get("ok") and r.get("agent_steps_per_s")]
    if rates:
        return 90.0 + 4.0 * steps * n / min(rates)
    return 120.0 + 0.05 * steps * max(1.0, n / 4)


#: The grouping measured once more with a message per cut edge (``--no-bundles``), from this N on.
UNBUNDLED_FROM_N = 128


def _groupings(n: int, cores: int) -> list[tuple[str, int | None]]:
    """Groupings to measure: spawn's, and what shows what the process count costs.

    From N = 16 one process per core too (the default before batching), from N = 64 also
    4 per core (with bundles, spawn's default between processes of several agents, and from
    :data:`UNBUNDLED_FROM_N` also without), and a single process where spawn's is not that already.
    """
    out: list[tuple[str, int | None]] = [("spawn", None)]
    spawn_k = choose_groups(n, None)
    candidates = [("1/core", math.ceil(n / cores))] if n >= 16 else []
    if n >= 64:
        candidates.append(("4/core", math.ceil(n / (4 * cores))))
    candidates.append(("1 proc", n))                     # no DDS between agents at all
    for name, k in candidates:
        if k != spawn_k and math.ceil(n / k) > 0 and all(k != kk for _, kk in out[1:]):
            out.append((name, k))
            if name == "4/core" and n >= UNBUNDLED_FROM_N:
                out.append((UNBUNDLED, k))
    return out


def _bundle_floor(scn, k: int, domains: Domains, work: Path, rounds: int) -> dict:
    """The raw floor of ``scn`` grouped by ``k``: one process each, one bundle-sized message per process and round."""
    from ..network.plan import agent_groups
    from .floor import ProcessGraph, run_floor
    graph = ProcessGraph(scn, agent_groups(scn, tuple(scn.ids), k))
    log(f"scale: raw floor of the bundled exchange, {len(graph.ids)} processes, rows {sorted(graph.rows.values())} ...")
    f = run_floor(graph, domains, work, str(scn.path.parent), rounds, timeout=120.0, rows=graph.rows)
    out = {k: f.get(k) for k in ("ok", "rounds_per_s", "cpu_us_per_round", "error")}
    log("scale: the same floor, each process also stepping its agents' batch every round ...")
    fm = run_floor(graph, domains, work, str(scn.path.parent), rounds, timeout=120.0, rows=graph.rows,
                   extras=("model",), groups=graph.groups)
    out["with_model"] = {k: fm.get(k) for k in ("ok", "rounds_per_s", "cpu_us_per_round", "error")}
    return out


def run_scale(sizes: list[int], steps: int, domains: Domains, work: Path) -> list[dict]:
    """Run N agents on a random connected graph through spawn, for each grouping.

    Spawn's grouping (and 2 processes per core where spawn starts more); the
    projected wall time to converge of each run.
    """
    from ..core.scenario import load_scenario
    cores = len(os.sched_getaffinity(0))
    out, prev, prev_runs = [], None, []
    for n in sizes:
        scn0 = load_scenario(scale_scenario(n, seed=n, path=work / f"scale_n{n}" / f"bench_n{n}.yaml"))
        ref = reference_convergence(scn0, scn0.tolerance, scn0.t_final)
        st = _scale_steps(n, steps, prev)
        scn = scn0.with_t_final(round(st * scn0.dt, 9))
        done = []
        for grouping, per_process in _groupings(n, cores):
            k = choose_groups(n, per_process)
            log(f"scale: N={n}, {len(scn.graph.edges)} edges, {st} steps, {math.ceil(n / k)} processes x {k} "
                f"({grouping}) ...")
            r = run_network(scn, domains, f"N={n} ({grouping})", per_process, timeout=_timeout_for(st, n, prev_runs),
                            attempts=2 if math.ceil(n / k) <= 16 else 1, bundles=grouping != UNBUNDLED)
            if grouping == UNBUNDLED:   # the raw rclpy floor of the bundled exchange, same processes and sizes
                r["floor"] = _bundle_floor(scn, k, domains, work, st)
            r.update(grouping=grouping, edges=len(scn.graph.edges), steps_reduced=st < steps, reference=ref,
                     algebraic_connectivity=scn.graph.algebraic_connectivity(), seed=n, scenario=str(scn0.path))
            if r["ok"] and ref.get("converged") and r["steps_per_s"]:
                r["projected_wall_to_converge_s"] = r["startup_and_teardown_s"] + ref["steps"] / r["steps_per_s"]
            done.append(r)
            log(f"scale N={n} ({grouping}): " + (
                f"{r['steps_per_s']:.1f} steps/s ({r['agent_steps_per_s']:.0f} agent-steps/s), wall {r['wall_s']:.1f} s"
                if r["ok"] else "FAILED: " + r["error"]))
        ok = [r for r in done if r["ok"]]
        prev = max(ok, key=lambda r: r["agent_steps_per_s"]) if ok else prev
        prev_runs = ok or prev_runs
        out += done
    return out


def run_converge(scale: list[dict], domains: Domains, cap_s: float) -> dict:
    """The largest scale network through spawn to ``CONVERGE_MARGIN`` x the reference's convergence time.

    Grouped as spawn groups it, or as the fastest scale run of that N when spawn's grouping failed.
    Its whole wall time (start, stepping, teardown) bounds the time to converge from above;
    converged means every agent ends within the tolerance of y*.
    """
    from ..core.scenario import load_scenario
    rows = [r for r in scale if r["agents"] == max(r["agents"] for r in scale)]
    ok = [r for r in rows if r["ok"]]
    scale_row = rows[0] if rows[0]["ok"] or not ok else max(ok, key=lambda r: r["steps_per_s"])
    per_process = None if scale_row["grouping"] == "spawn" else scale_row["agents_per_process"]
    scn0 = load_scenario(scale_row["scenario"])
    ref = scale_row.get("reference") or {}
    t = scn0.t_final
    if ref.get("converged"):
        t = min(t, math.ceil((CONVERGE_MARGIN * ref["t_converge_s"] + CONVERGE_EXTRA_S) / scn0.dt) * scn0.dt)
    scn = scn0.with_t_final(round(t, 9))
    n = len(scn.ids)
    log(f"converge: N={n}, {scn.steps} steps (t = {scn.t_final:g} s; reference converges at "
        f"{ref.get('t_converge_s', '?')} s), wall cap {cap_s:g} s ...")
    r = run_network(scn, domains, f"converge N={n}", per_process, timeout=cap_s)
    r.update(reference=ref, cap_s=cap_s, t_final=scn.t_final, horizon_steps=scn.steps,
             grouping=scale_row["grouping"])
    if r["ok"]:
        r["outcome"] = "converged" if r["converged"] else "not converged at the end"
    else:
        r["outcome"] = ("cap reached" if "timeout" in r["error"] else "failed") + \
            f" at step {r.get('steps_reached', 0)} of {scn.steps}"
    log(f"converge N={n}: {r['outcome']}, wall {r['wall_s']:.0f} s")
    return r


#: The large network: 1024 agents (the scenario limit) in spawn's default single process, seed 2,
#: on a random connected graph of average degree about 10 (a spanning tree plus 4 N chords), run
#: to LARGE_T_FINAL: its continuous closed loop is within the tolerance of y* from 41.5 s on
#: (matrix exponential, ``reference_convergence``; a tree plus N/2 chords would take 4211 s).
LARGE_N = 1024
LARGE_SEED = 2
LARGE_CHORDS_PER_AGENT = 4
LARGE_T_FINAL = 45.0

_SIMULATE_CHILD = """
import json, resource, sys, time
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.core.simulate import simulate
scn = load_scenario(sys.argv[1]).with_t_final(float(sys.argv[2]))
t0 = time.monotonic()
run = simulate(scn, sys.argv[3])
wall = time.monotonic() - t0
use = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"wall_s": wall, "steps": scn.steps, "y": [float(v) for v in run.y[-1]],
                  "max_abs_error": float(run.max_abs_error), "converged": bool(run.converged),
                  "rss_peak_mb": use.ru_maxrss / 1024, "cpu_s": use.ru_utime + use.ru_stime}))
"""


def run_simulate(scenario: Path, t_final: float, timeout: float, scheme: str = "sampled") -> dict:
    """``simulate`` of the scenario in a child process: wall time, steps/s, its peak RSS and CPU seconds."""
    import subprocess
    import sys
    from .procs import popen
    from ..network.supervisor import child_env
    env = child_env(0, scenario.parent)
    proc = popen([sys.executable, "-c", _SIMULATE_CHILD, str(scenario), repr(t_final), scheme], env,
                 stdout=subprocess.PIPE)
    t0 = time.monotonic()
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        return {"ok": False, "error": f"timeout: simulate took longer than {timeout:g} s"}
    wall = time.monotonic() - t0
    try:
        res = json.loads(out.decode().strip().splitlines()[-1])
    except (IndexError, ValueError):
        return {"ok": False, "error": f"simulate failed (exit {proc.returncode})", "process_wall_s": wall}
    res.update(ok=proc.returncode == 0, process_wall_s=wall, steps_per_s=res["steps"] / res["wall_s"])
    return res


def _timing(run_dir: Path) -> dict:
    """The agent processes' ``timing_<id>.json`` (agent_node): the earliest start, the latest of the rest."""
    parts = []
    for path in run_dir.glob("timing_*.json"):
        try:
            parts.append(json.loads(path.read_text()))
        except (OSError, ValueError):
            continue
    if not parts:
        return {}
    out = {"processes": len(parts)}
    for key, pick in (("process_start", min), ("built", max), ("stepping_from", min), ("stepping_to", max),
                      ("results_on_disk", max), ("torn_down", max)):
        values = [p[key] for p in parts if p.get(key)]
        out[key] = pick(values) if values else None
    return out


def _phases(t0: float, t1: float, tm: dict) -> dict:
    """Start-up, stepping and teardown (seconds) from spawn's call and return and the agents' timing."""
    def span(a, b):
        return tm[b] - (tm[a] if isinstance(a, str) else a) if tm.get(b) and (not isinstance(a, str) or tm.get(a)) \
            else None
    return {"startup_s": span(t0, "stepping_from"), "build_s": span("process_start", "built"),
            "stepping_s": span("stepping_from", "stepping_to"),
            "teardown_s": span("stepping_to", "torn_down"), "results_on_disk_s": span("stepping_to", "results_on_disk"),
            "end_s": t1 - tm["stepping_to"] if tm.get("stepping_to") else None, "wall_s": t1 - t0}


def run_large_network(scn, domains: Domains, timeout: float) -> dict:
    """The network of ``scn`` through spawn (its default grouping, signed): phases, memory, steps/s."""
    domain = domains.take()
    plan = network_plan(scn, RunOptions(mode="lockstep", domain_id=domain, quiet=True, keep_dir=True,
                                        timeout=timeout))
    res = {"agents": len(scn.ids), "steps_asked": scn.steps, "domain": domain, "processes": len(plan.agent_processes),
           "signed": plan.key is not None, "loadavg_before": os.getloadavg()[0]}
    summary = err = None
    t0 = time.time()
    with ProcSampler(str(scn.path.parent)) as sampler:
        try:
            summary = spawn_network(plan, signals=False).run_summary
        except RunFailed as exc:
            err = exc.reason
            INTERRUPTS.seen |= exc.interrupted
        except Exception as exc:  # noqa: BLE001 - one failed run must not lose the others
            err = f"{type(exc).__name__}: {exc}"
    t1 = time.time()
    res["leftovers_killed"] = kill_leftovers(str(scn.path.parent))
    res.update(_phases(t0, t1, _timing(plan.run_dir)))
    res["procs"] = sampler.report(res.get("stepping_s"), len(scn.ids))
    if summary is None:
        res.update(ok=False, exit_code=3, **_failure(plan.run_dir, err, scn.ids))
        INTERRUPTS.check()
        return res
    shutil.rmtree(plan.run_dir, ignore_errors=True)
    res.update(ok=True, exit_code=0, steps=summary.steps, steps_per_s=summary.steps_per_s,
               y=list(summary.y), converged=summary.converged, max_abs_error=summary.max_abs_error,
               cpu_us_per_agent_step=summary.cpu_us_per_agent_step, rejected=summary.rejected)
    return res


def run_large(domains: Domains, work: Path, n: int = LARGE_N, steps: int | None = None,
              seed: int = LARGE_SEED) -> dict:
    """N agents (the scenario limit) in spawn's default grouping against ``simulate`` of the same scenario.

    To LARGE_T_FINAL (or ``steps``): start-up, stepping and teardown wall times, peak RSS and
    steps/s of both, whether the network converged; its last y against simulate's (equal to the
    bit: they step the same floating-point operations).
    """
    from ..core.scenario import load_scenario
    path = scale_scenario(n, seed=seed, path=work / f"large_n{n}" / f"bench_n{n}.yaml", t_final=LARGE_T_FINAL,
                          chords=LARGE_CHORDS_PER_AGENT * n)
    scn = load_scenario(path)
    if steps:
        scn = scn.with_t_final(round(steps * scn.dt, 9))
    log(f"large: N={n}, {len(scn.graph.edges)} edges, {scn.steps} steps through spawn ...")
    net = run_large_network(scn, domains, timeout=900.0 + 2.0 * scn.steps)
    log("large: network " + (f"{net['steps_per_s']:.1f} steps/s, start-up {net['startup_s']:.1f} s, "
                             f"teardown {_fmt(net.get('teardown_s'))} s" if net["ok"] else "FAILED: " + net["error"]))
    log(f"large: simulate of the same scenario, {scn.steps} steps ...")
    sim = run_simulate(path, scn.t_final, timeout=1800.0)
    log(f"large: simulate, batched (one vectorized batch, as the network's process steps), {scn.steps} steps ...")
    batched = run_simulate(path, scn.t_final, timeout=1800.0, scheme="batched")
    out = {"agents": n, "edges": len(scn.graph.edges), "seed": seed, "steps": scn.steps, "t_final": scn.t_final,
           "tolerance": scn.tolerance, "network": net, "simulate": sim, "simulate_batched": batched}
    if net["ok"] and sim.get("ok"):
        out["ratio"] = net["steps_per_s"] / sim["steps_per_s"]
        out["max_abs_y_difference"] = max(abs(a - b) for a, b in zip(net["y"], sim["y"]))
    if net["ok"] and batched.get("ok"):
        out["ratio_batched"] = net["steps_per_s"] / batched["steps_per_s"]
        out["max_abs_y_difference_batched"] = max(abs(a - b) for a, b in zip(net["y"], batched["y"]))
    log(f"large: simulate {_fmt(sim.get('steps_per_s'))} steps/s; network / simulate {_fmt(out.get('ratio'))}")
    return out


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.2f}"
