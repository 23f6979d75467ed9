"""The bench's scenarios and the reference it measures convergence against.

* the paper's 4-agent inventory network (``config/inventory.yaml``), copied
  into the run's work directory so its path marks the run's processes;
* N inventories on a random connected graph (a tree plus N/2 chords);
* the continuous closed loop's time to converge, by its matrix exponential.
"""
from __future__ import annotations

import math
import shutil
from pathlib import Path

#: Horizon of the generated scenarios (the --converge run goes up to it at most).
T_FINAL = 1500.0
TOLERANCE = 1e-3


def find_inventory() -> Path:
    """The paper's 4-agent inventory scenario of this checkout."""
    root = Path(__file__).resolve().parents[2]
    for cand in (root / "config" / "inventory.yaml", Path.cwd() / "config" / "inventory.yaml"):
        if cand.is_file():
            return cand
    raise FileNotFoundError("config/inventory.yaml not found (run from a checkout)")


def copy_scenario(src: Path, dst_dir: Path) -> Path:
    """Copy a scenario and its graph file into ``dst_dir`` (a run-unique path for the /proc scan)."""
    import yaml
    dst_dir.mkdir(parents=True, exist_ok=True)
    dst = dst_dir / src.name
    shutil.copyfile(src, dst)
    raw = yaml.safe_load(src.read_text(encoding="utf-8"))
    if isinstance(raw, dict) and isinstance(raw.get("graph"), str):
        g_dst = dst_dir / raw["graph"]
        g_dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src.parent / raw["graph"], g_dst)
    return dst


def scale_scenario(n: int, seed: int, path: Path, t_final: float = T_FINAL, dt: float = 0.01,
                   chords: int | None = None) -> Path:
    """An inventory network of ``n`` agents on a random connected graph, parameters from ``seed``.

    The graph is a random spanning tree plus ``chords`` random edges (default n/2).
    """
    import numpy as np
    import yaml

    from ..core.graph import random_connected_graph
    rng = np.random.default_rng(seed)
    ids = list(range(1, n + 1))
    graph = random_connected_graph(ids, extra_edges=n // 2 if chords is None else chords, seed=seed)

    def u(lo: float, hi: float) -> float:
        return round(float(rng.uniform(lo, hi)), 4)

    agents = []
    for i in ids:
        agents.append({"id": i, "plant": {"type": "inventory", "theta": u(1, 4), "demand": u(1, 4)},
                       "cost": {"type": "quadratic", "a": u(0.1, 0.4), "b": u(-0.2, 0.0), "c": 1.0},
                       "resource": u(1, 4)})
    doc = {"version": 1, "name": f"bench_n{n}",
           "description": f"benchmark: {n} inventories on a random connected graph ({len(graph.edges)} edges, "
                          f"seed {seed})",
           "graph": {"edges": [[a, b] for a, b in sorted(graph.edges)]},
           "time": {"dt": dt, "t_final": t_final},
           "controller": {"gamma": 1.0, "regulator": True},
           "initial": {"seed": seed, "range": [0.0, 6.0]},
           "convergence": {"tolerance": TOLERANCE},
           "agents": agents}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None), encoding="utf-8")
    return path


def reference_convergence(scn, tol: float, horizon: float) -> dict:
    """Time to within ``tol`` of y* of the continuous closed loop, by its matrix exponential.

    Valid for an affine, time-invariant closed loop (inventory plants, quadratic costs, no
    disturbance); anything else gives ``{"available": False}``.
    """
    import numpy as np
    from scipy.linalg import expm
    agents = scn.agents
    sizes = [a.n_state for a in agents]
    off = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    nx = [a.plant.n_states for a in agents]
    dim = int(off[-1])

    def rhs(t: float, big: np.ndarray) -> np.ndarray:
        parts = [big[off[n]:off[n + 1]] for n in range(len(agents))]
        values = {a.id: (p[nx[n]], p[nx[n] + 1]) for n, (a, p) in enumerate(zip(agents, parts))}
        return np.concatenate([a.derivative(t, p, a.coupling(values)) for a, p in zip(agents, parts)])

    def outputs(big: np.ndarray) -> np.ndarray:
        return np.array([a.plant.output(big[off[n]:off[n] + nx[n]]) for n, a in enumerate(agents)])

    t_ref = 1.0
    b = rhs(t_ref, np.zeros(dim))
    cols = [rhs(t_ref, e) - b for e in np.eye(dim)]
    A = np.array(cols).T
    c0 = outputs(np.zeros(dim))
    C = np.array([outputs(e) - c0 for e in np.eye(dim)]).T
    z0 = np.concatenate([scn.initial[a.id] for a in agents])
    probe = np.random.default_rng(0).uniform(-3, 3, dim)
    if not (np.allclose(rhs(t_ref, probe), A @ probe + b, atol=1e-8)
            and np.allclose(rhs(t_ref + 7.3, probe), A @ probe + b, atol=1e-8)
            and np.allclose(outputs(probe), C @ probe + c0, atol=1e-10)):
        return {"available": False}
    M = np.zeros((dim + 1, dim + 1))
    M[:dim, :dim], M[:dim, dim] = A, b
    y_star = np.asarray(scn.optimum.y_star)
    coarse = 1.0
    phi = expm(M * coarse)
    z = np.append(z0, 1.0)
    last_bad, t, err = None, 0.0, math.inf
    states = [(0.0, z.copy())]
    while t < horizon - 1e-9:
        z = phi @ z
        t += coarse
        err = float(np.max(np.abs(C @ z[:dim] + c0 - y_star)))
        if err > tol:
            last_bad = t
        states.append((t, z.copy()))
    if err > tol:
        return {"available": True, "converged": False, "horizon_s": horizon, "error_at_horizon": err}
    if last_bad is None:
        return {"available": True, "converged": True, "t_converge_s": 0.0}
    # refine inside the last coarse interval that still had an error above tol
    t, z = next((tt, zz) for tt, zz in states if abs(tt - last_bad) < 1e-9)
    fine = expm(M * scn.dt)
    while True:
        z = fine @ z
        t += scn.dt
        if float(np.max(np.abs(C @ z[:dim] + c0 - y_star))) <= tol:
            break
    eig = np.linalg.eigvals(A)
    slow = max((float(v.real) for v in eig if v.real < -1e-9), default=0.0)
    return {"available": True, "converged": True, "t_converge_s": round(t, 6),
            "steps": int(round(t / scn.dt)), "slowest_decay_rate": -slow}
