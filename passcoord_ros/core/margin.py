"""The delay margin: how many steps old the neighbours' values may be before the loop is unstable.

:func:`delay_margin` finds the largest K for which the sampled closed loop, every
neighbour value K steps old, stays locally stable at its equilibrium: J_K's spectral
radius (:mod:`.linearize`, the eigenvalues at 1 of every K left out) below 1. It
doubles K until the radius reaches 1, then decides the K where the dominant eigenvalue
crossed the circle: typically ten eigenvalue problems, two of them near order
n + 2N * margin and one of about twice that (about 3 s for the paper's examples). That
stability holds at every K below the margin is assumed between the points it
evaluates (delays can destabilize and stabilize again; they are listed).

:func:`simulated_margin` confirms it from the other side: a bisection over K on
delayed :func:`~.simulate.simulate` runs, a run counting as stable when it settles
(:func:`judge`). :func:`margin_of_file` is the cached form a long-lived process
(the monitor) calls; :func:`age_watch` grades a measured age of neighbour values
against a margin.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np

from .blas import blas_threads
from .divergence import strict
from .errors import UsageError
from .linearize import Linearization, LinearizationError, dominant_eigenvalue, linearize, root_near
from .scenario import Scenario, load_scenario

#: The largest augmented matrix the search forms (order n + 2NK): a dense eig of this takes ~5 s.
MAX_ORDER = 2048
#: A spectral radius this close to 1 at the margin (or one step past it) is a knife edge.
KNIFE_EDGE = 1e-9
#: A delayed run whose error stays below this over its last window has settled (round-off aside).
SETTLED_ERROR = 1e-9
#: Windows a delayed run's error is cut into to judge it (:func:`judge`).
WINDOWS = 8
#: An undecided delayed run is repeated with a doubled horizon, up to this many times t_final.
LONGEST_HORIZON = 16.0

#: :func:`age_watch`'s levels.
AGE_OK, AGE_PAST_HALF, AGE_PAST_MARGIN = "ok", "past_half", "past_margin"


@dataclass(frozen=True)
class DelayMargin:
    """The delay margin of a scenario from its linearization.

    ``status``: ``"bounded"`` (``steps`` is the largest stable K: K = steps + 1 is
    unstable), ``"unstable"`` (not locally stable even undelayed: ``steps`` is None) or
    ``"beyond"`` (stable at every K the search reached, ``searched``; ``steps`` is None).
    ``evaluations`` holds every (K, spectral radius) the search computed, K ascending.
    ``left_out`` eigenvalues at 1 (there at every K) were not counted.
    """

    scenario: str
    dt: float
    status: str
    steps: int | None
    searched: int
    evaluations: tuple[tuple[int, float], ...]
    left_out: int = 1
    note: str = ""

    @property
    def seconds(self) -> float | None:
        """The margin in seconds, steps * dt to 12 digits (None without a bounded margin)."""
        return None if self.steps is None else float(f"{self.steps * self.dt:.12g}")

    def radius(self, k: int) -> float | None:
        """The spectral radius the search computed at K = ``k`` (None if it did not)."""
        return dict(self.evaluations).get(k)

    @property
    def radius_at_margin(self) -> float | None:
        """The spectral radius at K = steps (below 1)."""
        return None if self.steps is None else self.radius(self.steps)

    @property
    def radius_past_margin(self) -> float | None:
        """The spectral radius at K = steps + 1 (1 or more)."""
        return None if self.steps is None else self.radius(self.steps + 1)

    @property
    def knife_edge(self) -> bool:
        """Whether the radius at the margin or one step past it lies within KNIFE_EDGE of 1."""
        near = [r for r in (self.radius_at_margin, self.radius_past_margin) if r is not None]
        return any(abs(r - 1.0) < KNIFE_EDGE for r in near)

    def as_dict(self) -> dict:
        """The margin as ``passcoord margin --json`` gives it."""
        return {"scenario": self.scenario, "dt": self.dt, "status": self.status, "margin_steps": self.steps,
                "margin_s": self.seconds, "searched_steps": self.searched,
                "radius_at_margin": self.radius_at_margin, "radius_past_margin": self.radius_past_margin,
                "knife_edge": self.knife_edge, "left_out_unit_eigenvalues": self.left_out,
                "evaluations": [{"delay_steps": k, "spectral_radius": r} for k, r in self.evaluations]}

    def describe(self) -> str:
        """One line: the margin in steps and seconds, and the radii either side of it."""
        left = "" if self.left_out <= 1 else (f"; {self.left_out} eigenvalues at 1, there at every delay "
                                              f"(the z shift, marginal plant modes), left out")
        if self.status == "unstable":
            return (f"delay margin: none: the loop linearized at its equilibrium is not stable even undelayed "
                    f"(spectral radius {self.radius(0):.9g}){left}")
        if self.status == "beyond":
            return (f"delay margin: at least {self.searched} steps ({self.searched * self.dt:g} s at dt = "
                    f"{self.dt:g}): stable at every delay the search reached{self.note}{left}")
        edge = "; a KNIFE EDGE: the radius is within 1e-9 of 1" if self.knife_edge else ""
        return (f"delay margin: {self.steps} steps ({self.seconds:.4g} s at dt = {self.dt:g}): locally stable with "
                f"neighbours' values up to {self.steps} steps old (spectral radius {self.radius_at_margin:.9f} at "
                f"{self.steps}, {self.radius_past_margin:.9f} at {self.steps + 1}){edge}{left}")


def _largest_delay(lin: Linearization, max_order: int) -> int:
    """The largest K whose augmented matrix has order <= max_order."""
    return max(0, (max_order - lin.order) // lin.channels)


def _next_guess(lo: int, hi: int, r_lo: float, r_hi: float, secant: bool) -> int:
    """A K strictly inside (lo, hi): the secant on log rho through both ends, or the midpoint."""
    mid = (lo + hi) // 2
    if not secant or not (0 < r_lo < 1 <= r_hi) or not math.isfinite(r_hi):
        return mid
    f_lo, f_hi = math.log(r_lo), math.log(r_hi)
    guess = lo + (hi - lo) * (-f_lo) / (f_hi - f_lo) if f_hi > f_lo else mid
    return int(min(hi - 1, max(lo + 1, math.ceil(guess))))


def _followed_crossing(lin: Linearization, lo: int, hi: int, start: complex) -> int | None:
    """The largest K in (lo, hi) where the dominant eigenvalue at hi, followed down K by K, is inside."""
    mu = start
    for k in range(hi - 1, lo, -1):
        mu = root_near(lin, k, mu)
        if mu is None:
            return None
        if abs(mu) < 1.0:
            return k
    return None


def delay_margin(scn: Scenario, max_order: int = MAX_ORDER, lin: Linearization | None = None) -> DelayMargin:
    """The largest K for which the loop, neighbours' values K steps old, stays locally stable.

    K doubles from 1 until J_K's spectral radius reaches 1; the dominant eigenvalue there,
    followed down by Newton's method (:func:`~.linearize.root_near`), says where it crossed
    the circle, and the radius on either side of that K decides (a safeguarded secant on
    log rho narrows the bracket if the guess was wrong). Every radius is a dense ``eig``.

    Parameters
    ----------
    scn : Scenario
        The scenario; its dt makes steps seconds.
    max_order : int
        The largest augmented matrix formed (order n + 2NK): bounds K, hence the cost.
    lin : Linearization, optional
        The scenario's linearization, if already computed.

    Returns
    -------
    DelayMargin

    Raises
    ------
    LinearizationError
        The loop cannot be linearized at its equilibrium, or even K = 1 is beyond ``max_order``.

    Examples
    --------
    >>> m = delay_margin(load_scenario("config/inventory.yaml"))
    >>> m.steps, m.seconds
    (113, 1.13)
    """
    order = sum(a.n_state for a in scn.agents) + 2 * len(scn.agents)
    if order > max_order:
        raise LinearizationError(f"the augmented matrix would have order {order} at one step of delay, beyond "
                                 f"{max_order} (passcoord margin --max-order raises the bound; the cost grows as "
                                 f"its cube)")
    with blas_threads(1):       # faster on shared cores, and the same rounding every time (see .blas)
        return _search(scn, lin if lin is not None else linearize(scn), max_order)


def _search(scn: Scenario, lin: Linearization, max_order: int) -> DelayMargin:
    """:func:`delay_margin`'s search, the linearization done."""
    name = scn.path.name if scn.path is not None else scn.name
    top = _largest_delay(lin, max_order)
    seen: dict[int, complex] = {}

    def rho(k: int) -> float:
        if k not in seen:
            seen[k] = dominant_eigenvalue(lin, k)
        return abs(seen[k])

    def result(status: str, steps: int | None, searched: int, note: str = "") -> DelayMargin:
        return DelayMargin(name, scn.dt, status, steps, searched,
                           tuple((k, abs(v)) for k, v in sorted(seen.items())), lin.unit, note)

    if not rho(0) < 1.0:
        return result("unstable", None, 0)
    if not np.any(lin.b):
        return result("beyond", None, top, " (no agent has a neighbour: the delay does not enter)")
    lo, hi, k = 0, None, 1
    while hi is None:
        if rho(k) < 1.0:
            lo = k
            if k >= top:
                return result("beyond", None, lo, f" (the largest matrix it forms, order {max_order}, "
                                                  f"stops it at K = {top})")
            k = min(2 * k, top)
        else:
            hi = k
    guess = _followed_crossing(lin, lo, hi, seen[hi])
    for k in ([] if guess is None else [guess, guess + 1]):
        if lo < k < hi:
            lo, hi = (k, hi) if rho(k) < 1.0 else (lo, k)
    secant = True
    while hi - lo > 1:
        width = hi - lo
        k = _next_guess(lo, hi, rho(lo), rho(hi), secant)
        if rho(k) < 1.0:
            lo = k
        else:
            hi = k
        secant = (hi - lo) <= width // 2    # the secant halved the bracket: keep it, else halve once
    return result("bounded", lo, max(seen))


# -- the confirmation on simulate runs -------------------------------------------------------------

@dataclass(frozen=True)
class DelayedRun:
    """One delayed simulate run and its verdict (:func:`judge`).

    ``final_error``: max_i |y_i - y_i*| at the scenario's t_final (the plot's ordinate);
    ``horizon_s``: how long the run went (longer when the verdict needed it), ``end_error``
    the error there; ``ratios``: the error envelope's ratios between its last windows.
    """

    delay_steps: int
    horizon_s: float
    final_error: float
    end_error: float
    ratios: tuple[float, ...]
    diverged: bool
    decided: bool
    settled: bool

    def as_dict(self) -> dict:
        """The run as the ``--json`` output lists it (non-finite numbers as None)."""
        return strict({"delay_steps": self.delay_steps, "horizon_s": self.horizon_s,
                       "final_error": self.final_error, "end_error": self.end_error,
                       "last_window_ratio": self.ratios[-1] if self.ratios else None,
                       "diverged": self.diverged, "decided": self.decided, "settled": self.settled})


def judge(run, final_step: int | None = None) -> DelayedRun:
    """Whether a delayed run settles: its error envelope shrinks, steadily, at the end.

    The run's error max_i |y_i - y_i*| is cut into WINDOWS equal windows and each one's
    largest value kept; past the transients they shrink or grow by one factor per window,
    rho^(window) of the loop's slowest mode, below 1 exactly when rho is. The verdict is
    *decided* when the last three ratios lie on one side of 1 and the last two differ by
    less than a quarter of the last one's distance to 1 (the ratios still drift while
    faster modes die out), or when the run diverged, or when its last window is below
    SETTLED_ERROR (round-off's business). A fixed threshold on the final error would not
    do: near the margin the slowest mode changes by a factor of order one over the
    horizon, and the boundary would fall wherever the initial error happens to put it.
    ``final_step``: the step whose error is ``final_error`` (default: the last).
    """
    err = np.max(run.errors, axis=1) if run.errors.size else np.array([math.inf])
    steps = len(err) - 1
    final = final_step if final_step is not None and final_step <= steps else steps
    final_error = float(err[final]) if run.diverged is None or final < steps else math.inf
    horizon = float(run.t[-1]) if len(run.t) else 0.0
    k = int(getattr(run, "delay_steps", 0))
    if run.diverged is not None:
        return DelayedRun(k, horizon, final_error, math.inf, (), True, True, False)
    count = max(1, min(WINDOWS, steps))
    width = max(1, steps // count)
    base = len(err) - count * width                  # the windows end with the run
    env = np.array([np.max(err[base + w * width:base + (w + 1) * width]) for w in range(count)])
    with np.errstate(all="ignore"):
        ratios = tuple(float(v) for v in env[1:] / env[:-1])
    end = float(err[-1])
    if env[-1] <= SETTLED_ERROR:
        return DelayedRun(k, horizon, final_error, end, ratios, False, True, True)
    last = ratios[-3:]
    steady = len(last) == 3 and all(math.isfinite(r) for r in last) and \
        len({r < 1.0 for r in last}) == 1 and abs(last[2] - last[1]) <= abs(1.0 - last[2]) / 4
    settled = bool(last and last[-1] < 1.0)
    return DelayedRun(k, horizon, final_error, end, ratios, False, steady, settled)


@dataclass(frozen=True)
class SimulatedMargin:
    """The largest K whose delayed simulate run settles, by bisection; every run it made."""

    steps: int | None
    runs: tuple[DelayedRun, ...] = field(default=())
    note: str = ""

    def run(self, k: int) -> DelayedRun | None:
        """The run at K = ``k``, if one was made."""
        return next((r for r in self.runs if r.delay_steps == k), None)

    def as_dict(self) -> dict:
        """The bisection as ``--json`` gives it: its margin and its runs, K ascending."""
        return {"margin_steps": self.steps, "note": self.note or None,
                "runs": [r.as_dict() for r in sorted(self.runs, key=lambda r: r.delay_steps)]}


def _scheme(scn: Scenario) -> str:
    """The fastest scheme equal to the sampled one to the bit: batched when every agent vectorizes."""
    from .batch import vectorizable
    return "batched" if all(vectorizable(a) for a in scn.agents) else "sampled"


def delayed_run(scn: Scenario, delay_steps: int, longest: float = LONGEST_HORIZON) -> DelayedRun:
    """Simulate ``scn`` with every neighbour value ``delay_steps`` old and judge it (:func:`judge`).

    The run goes to the scenario's t_final; while the verdict is undecided the horizon
    doubles, up to ``longest`` times t_final (then the last ratio decides, undecided).
    """
    from .simulate import simulate
    horizon, scheme = scn.t_final, _scheme(scn)
    while True:
        run = judge(simulate(scn.with_t_final(horizon), scheme, delay_steps=delay_steps), scn.steps)
        if run.decided or horizon >= longest * scn.t_final:
            return run
        horizon *= 2.0


def simulated_margin(scn: Scenario, low: int, high: int,
                     on_run: Callable[[DelayedRun], None] | None = None) -> SimulatedMargin:
    """Bisect on delayed simulate runs for the largest K that settles, within [low, high].

    ``low`` should settle and ``high`` should not (the linear margin's half and double,
    say); if not, the bracket widens (``low`` halves to 0, ``high`` doubles up to 8
    times). Every run is kept, and reported to ``on_run`` as it ends.
    """
    if not 0 <= low < high:
        raise UsageError(f"simulated_margin: needs 0 <= low < high (got {low}, {high})")
    runs: dict[int, DelayedRun] = {}

    def settled(k: int) -> bool:
        if k not in runs:
            runs[k] = delayed_run(scn, k)
            if on_run:
                on_run(runs[k])
        return runs[k].settled

    def done(steps: int | None, note: str = "") -> SimulatedMargin:
        return SimulatedMargin(steps, tuple(runs[k] for k in sorted(runs)), note)

    while not settled(low):
        if low == 0:
            return done(None, "the undelayed run does not settle")
        high, low = low, low // 2
    for _ in range(8):
        if not settled(high):
            break
        low, high = high, 2 * high
    else:
        return done(None, f"every run settled, up to K = {low}")
    while high - low > 1:
        mid = (low + high) // 2
        if settled(mid):
            low = mid
        else:
            high = mid
    return done(low)


# -- for long-lived processes --------------------------------------------------------------------

@lru_cache(maxsize=16)
def _cached_margin(path: str, mtime_ns: int, size: int, max_order: int) -> DelayMargin:
    return delay_margin(load_scenario(path), max_order)


def margin_of_file(path: str | Path, max_order: int = MAX_ORDER) -> DelayMargin:
    """:func:`delay_margin` of a scenario file, computed once per version of the file.

    The cache is keyed by the resolved path, its modification time and size, so an edited
    file is analysed again and a process asking every second pays once. Raises what
    :func:`load_scenario` and :func:`delay_margin` raise.
    """
    resolved = Path(path).resolve()
    try:
        st = os.stat(resolved)
    except OSError as exc:
        raise UsageError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return _cached_margin(str(resolved), st.st_mtime_ns, st.st_size, int(max_order))


def age_watch(ages_p99: float | None, margin_steps: int | None) -> str:
    """Grade a measured age of the neighbour values (steps, a p99) against the delay margin.

    Returns ``"ok"`` (within half the margin, or nothing to compare: no age yet, no bounded
    margin), ``"past_half"`` (above half the margin, within it) or ``"past_margin"`` (above it:
    the linearized loop would be unstable with every value that old).

    Examples
    --------
    >>> age_watch(5, 113), age_watch(60, 113), age_watch(114, 113)
    ('ok', 'past_half', 'past_margin')
    """
    if margin_steps is None or ages_p99 is None:
        return AGE_OK
    if isinstance(margin_steps, bool) or not isinstance(margin_steps, (int, np.integer)) or margin_steps < 0:
        raise UsageError(f"age_watch: margin_steps must be an integer >= 0 or None (got {margin_steps!r})")
    if isinstance(ages_p99, bool) or not isinstance(ages_p99, (int, float, np.integer, np.floating)) \
            or not ages_p99 >= 0:
        raise UsageError(f"age_watch: ages_p99 must be a number >= 0 or None (got {ages_p99!r})")
    if ages_p99 > margin_steps:
        return AGE_PAST_MARGIN
    if 2 * ages_p99 > margin_steps:
        return AGE_PAST_HALF
    return AGE_OK
