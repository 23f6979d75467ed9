"""Realtime rates: 4 agents, one process each, at control rates up to the target's 1 kHz and past it.

At the target's rate the raw rclpy floor of the same pattern (:func:`.floor._paced`: one
wait per round on the grid, every sample taken, the round published), alone and with
the model step, runs beside the network, so its ages and periods show what the middleware
alone allows on the machine.

Each rate runs the bench's 4-agent random inventory (the scale scenario, N = 4)
at dt = 1 / rate and speed 1 through spawn, as a user would. What counts: the
steps made per second against the rate, the oldest neighbour value used
(``max_age_steps``), convergence at the end, and the step period of the
worst agent (p50, p99, longest).
"""
from __future__ import annotations

from pathlib import Path

from ..network.plan import RunOptions, network_plan
from ..network.spawn import RunFailed, spawn_network
from .procs import Domains, ProcSampler, kill_leftovers, log
from .scenarios import scale_scenario

#: (rate Hz, simulated = wall seconds, SCHED_FIFO priority or 0, agents per process). The target's
#: rate runs 60 s: with the normal scheduler, with ``spawn --priority 50``, and with the 4 agents in
#: one process (their samples through the in-process queue, no middleware between them).
RATES = ((100.0, 30.0, 0, 1), (500.0, 30.0, 0, 1), (1000.0, 60.0, 0, 1), (1000.0, 60.0, 50, 1),
         (1000.0, 60.0, 0, 4), (2000.0, 30.0, 0, 1))
TARGET_RATE_HZ = 1000.0


def paced_floors(scn, domains: Domains, work: Path, rate: float, seconds: float) -> dict:
    """The raw rclpy floor of the realtime pattern at ``rate``, alone and with the agents' model step."""
    from .floor import run_floor
    out = {}
    for key, extras in (("floor", ()), ("floor_model", ("model",))):
        log(f"realtime {rate:g} Hz: the raw rclpy floor" + (" + model" if extras else "") + " ...")
        r = run_floor(scn, domains, work, str(work), rounds=scn.steps, timeout=seconds + 60.0, extras=extras,
                      rate=rate)
        out[key] = {k: r.get(k) for k in ("ok", "error", "rounds_per_s", "joined_at", "age_steps", "step_period_ms")}
        if r.get("ok"):
            out[key]["cpu_us_per_agent_round"] = r["cpu_us_per_round"] / len(scn.ids)
    return out


def run_rates(domains: Domains, work: Path, rates=RATES) -> list[dict]:
    """One realtime run per ``(rate, seconds, priority, agents per process)`` of ``rates``, signed (spawn's way)."""
    from ..core.scenario import load_scenario
    out = []
    for rate, seconds, priority, per_process in rates:
        path = scale_scenario(4, seed=4, path=work / f"realtime_{rate:g}" / "bench_n4.yaml", t_final=seconds,
                              dt=1.0 / rate)
        scn = load_scenario(path)
        row = {"rate_hz": rate, "seconds": seconds, "steps_asked": scn.steps, "tolerance": scn.tolerance,
               "priority": priority, "agents_per_process": per_process}
        log(f"realtime {rate:g} Hz for {seconds:g} s" + (f", SCHED_FIFO {priority}" if priority else "")
            + (f", {per_process} agents per process" if per_process > 1 else "") + " ...")
        plan = network_plan(scn, RunOptions(mode="realtime", per_process=per_process, domain_id=domains.take(),
                                            quiet=True, timeout=seconds + 120.0,
                                            extra_params={"priority": priority} if priority else {}))
        row["signed"] = plan.key is not None    # spawn's default: a fresh key
        if rate == TARGET_RATE_HZ and not priority and per_process == 1:   # the raw pattern, beside it
            row.update(paced_floors(scn, domains, path.parent, rate, seconds))
        with ProcSampler(str(path.parent)) as sampler:
            try:
                s = spawn_network(plan).run_summary
                row.update(ok=True, steps=s.steps, steps_per_s=s.steps_per_s, max_age_steps=s.max_age_steps,
                           age_steps=s.age_steps or {}, converged=s.converged, max_abs_error=s.max_abs_error,
                           step_period_ms=s.step_period_ms or {}, cpu_us_per_agent_step=s.cpu_us_per_agent_step)
            except RunFailed as exc:
                row.update(ok=False, error=exc.reason)
        row["leftovers_killed"] = kill_leftovers(str(path.parent))
        row["procs"] = sampler.report(None, 4)
        out.append(row)
        p = row.get("step_period_ms") or {}
        log(f"realtime {rate:g} Hz: " + (
            f"{row['steps_per_s']:.0f} steps/s, age p99.9 {(row.get('age_steps') or {}).get('p99.9', '-')} "
            f"max {row['max_age_steps']} steps, "
            f"p99 period {p.get('p99', 0):.2f} ms, converged {row['converged']}" if row["ok"] else
            "FAILED: " + row["error"]))
    return out
