"""The floor against the network: interleaved pairs and the factor table of ``passcoord bench``.

Each pair runs the raw rclpy floor (:mod:`.floor`) and the paper's network through spawn
(:mod:`.network`), signed and ``--insecure``, one after the other, so a drift of the
machine's load shows in both; the factor runs add to the floor what the network adds, one
factor at a time. Neither :mod:`.floor` nor :mod:`.network` imports this module.
"""
from __future__ import annotations

import statistics
from pathlib import Path

from ..core.scenario import load_scenario
from .floor import EXTRAS, ROUNDS, run_floor
from .network import run_network
from .procs import log
from .scenarios import copy_scenario

#: Pairs of floor and network runs, by default.
PAIRS = 5


def _median(values) -> float | None:
    """The median of the values that are there (None and 0 are runs that failed), or None."""
    values = [v for v in values if v]
    return statistics.median(values) if values else None


def _ratio(a: dict, a_key: str, b: dict, b_key: str) -> float | None:
    """``a[a_key] / b[b_key]`` when both runs succeeded, else None."""
    return a[a_key] / b[b_key] if a.get("ok") and b.get("ok") and b.get(b_key) else None


def _networks(n: int, net_scn, domains) -> dict[str, dict]:
    """Pair ``n``'s two networks, signed (spawn's default, a fresh key) and ``--insecure``.

    Which goes first alternates from pair to pair, so a drift of the machine's load does not
    favour one of them.
    """
    order = (True, False) if n % 2 else (False, True)
    nets = {}
    for insecure in order:
        kind = "insecure" if insecure else "signed"
        nets[kind] = run_network(net_scn, domains, f"pair {n + 1} network ({kind})", 1, timeout=120.0,
                                 attempts=2, insecure=insecure)
    nets["order"] = "insecure first" if order[0] else "signed first"
    return nets


def _pair(n: int, scn, net_scn, domains, work: Path, rounds: int) -> dict:
    """One pair: the floor, the floor plus model, the signed and the unsigned network."""
    f = run_floor(scn, domains, work, str(work), rounds)
    fm = run_floor(scn, domains, work, str(work), rounds, extras=("model",))
    nets = _networks(n, net_scn, domains)
    return pair_figures(f, fm, nets["signed"], nets["insecure"], nets["order"])


def pair_figures(floor: dict, floor_with_model: dict, network: dict, network_insecure: dict,
                 order: str = "") -> dict:
    """One pair's runs and ratios.

    ``ratio``: the signed network's steps/s over the floor's rounds/s; ``floor_with_model_ratio``:
    the floor plus model over the floor; ``auth_ratio``: signed over ``--insecure`` steps/s.
    A ratio with a failed run is None.
    """
    return {"floor": floor, "floor_with_model": floor_with_model, "network": network,
            "network_insecure": network_insecure, "order": order,
            "ratio": _ratio(network, "steps_per_s", floor, "rounds_per_s"),
            "floor_with_model_ratio": _ratio(floor_with_model, "rounds_per_s", floor, "rounds_per_s"),
            "auth_ratio": _ratio(network, "steps_per_s", network_insecure, "steps_per_s")}


def _pair_line(n: int, pairs: int, p: dict) -> str:
    """The progress line of one pair."""
    def rate(run: dict, key: str, unit: str = "") -> str:
        return f"{run[key]:.0f}{unit}" if run.get("ok") else "FAILED"
    f, fm, r, ri = p["floor"], p["floor_with_model"], p["network"], p["network_insecure"]
    return (f"pair {n + 1}/{pairs}: floor {rate(f, 'rounds_per_s', ' rounds/s')}, floor + model "
            f"{rate(fm, 'rounds_per_s')}, network signed {rate(r, 'steps_per_s', ' steps/s')}, insecure "
            f"{rate(ri, 'steps_per_s', ' steps/s')}" + (f", ratio {p['ratio']:.2f}" if p["ratio"] else "")
            + (f", signed/insecure {p['auth_ratio']:.3f}" if p["auth_ratio"] else ""))


def run_pairs(inventory: Path, domains, work: Path, pairs: int = PAIRS, rounds: int = ROUNDS) -> dict:
    """Floor and network in turn, ``pairs`` times: each pair's ratios, and their medians.

    The network is the paper's 4 agents through spawn as a user runs it (lockstep, one
    process per agent, monitor on), ``rounds`` steps, signed with a fresh key (spawn's
    default): ``ratio`` is that network over the floor (which signs nothing). Each pair
    also runs the same network ``--insecure``: ``auth_ratio`` is signed over unsigned steps/s.
    """
    scn = load_scenario(copy_scenario(inventory, work / "floor_pairs"))
    net_scn = scn.with_t_final(round(rounds * scn.dt, 9))
    out: list[dict] = []
    for n in range(pairs):
        out.append(_pair(n, scn, net_scn, domains, work, rounds))
        log(_pair_line(n, pairs, out[-1]))
    res = {"pairs": out, "rounds": rounds, **pair_medians(out),
           "network_signed": all(p["network"].get("signed") for p in out if p["network"]["ok"])}
    if res["median_auth_ratio"]:
        log(f"signed / insecure network, median of {pairs} pairs: {res['median_auth_ratio']:.3f}")
    return res


def pair_medians(pairs: list[dict]) -> dict:
    """The medians over the pairs (of :func:`pair_figures`) whose runs succeeded."""
    res = {"median_ratio": _median(p["ratio"] for p in pairs),
           "median_floor_with_model_ratio": _median(p["floor_with_model_ratio"] for p in pairs),
           "median_floor_rounds_per_s": _median(p["floor"].get("rounds_per_s") for p in pairs if p["floor"]["ok"]),
           "median_auth_ratio": _median(p["auth_ratio"] for p in pairs)}
    for kind in ("network", "network_insecure"):
        ok = [p[kind] for p in pairs if p[kind]["ok"]]
        res[f"median_{kind}_steps_per_s"] = _median(r.get("steps_per_s") for r in ok)
        res[f"median_{kind}_cpu_us_per_agent_step"] = _median(r.get("cpu_us_per_agent_step") for r in ok)
    return res


#: The factor runs: the floor, each extra alone, all of them; then the network without its monitor.
FACTORS = ((), ("model",), ("events",), ("profile",), EXTRAS)


def _factor_runs(scn, net_scn, domains, work: Path, repeats: int, rounds: int) -> dict[str, list[dict]]:
    """Every factor's runs, interleaved: the floor variants, then the network without its monitor (signed)."""
    runs: dict[str, list[dict]] = {}
    for _ in range(repeats):
        for extras in FACTORS:
            name = "+".join(extras) or "floor"
            runs.setdefault(name, []).append(run_floor(scn, domains, work, str(work), rounds, extras=extras))
        r = run_network(net_scn, domains, "network without monitor", 1, timeout=120.0, monitor=False)
        cpu = r.get("cpu_us_per_agent_step")
        runs.setdefault("network, no monitor", []).append(
            {"ok": r["ok"], "rounds_per_s": r.get("steps_per_s"), "error": r.get("error"),
             "cpu_us_per_round": len(scn.ids) * cpu if cpu else None})
    return runs


def run_factors(inventory: Path, domains, work: Path, repeats: int = 2, rounds: int = ROUNDS) -> dict:
    """The floor with what the network adds, one factor at a time, interleaved ``repeats`` times.

    Each figure is the median of its runs, also as a fraction of the plain floor's median; the
    network without its monitor (``--no-monitor``, signed as spawn's default) closes the table,
    so the monitor's share shows against the pairs' network (monitor on).
    """
    scn = load_scenario(copy_scenario(inventory, work / "floor_factors"))
    net_scn = scn.with_t_final(round(rounds * scn.dt, 9))
    out = {}
    for name, rs in _factor_runs(scn, net_scn, domains, work, repeats, rounds).items():
        ok = [r for r in rs if r["ok"]]
        out[name] = {"rounds_per_s": _median(r["rounds_per_s"] for r in ok),
                     "cpu_us_per_round": _median(r.get("cpu_us_per_round") for r in ok),
                     "runs": [r.get("rounds_per_s") for r in rs], "failed": [r.get("error") for r in rs if not r["ok"]]}
    base = out["floor"]["rounds_per_s"]
    for v in out.values():
        v["of_floor"] = v["rounds_per_s"] / base if base and v["rounds_per_s"] else None
    log("factors: " + ", ".join(f"{k} {v['of_floor']:.2f}" for k, v in out.items() if v["of_floor"]))
    return out
