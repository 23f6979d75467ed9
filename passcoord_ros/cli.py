"""``passcoord``: check, optimum, simulate, margin, spawn, plant, key, plot, bench (docs/SCENARIO.md, README).

Exit status: 0 done and converged; 1 done, not converged; 2 invalid input;
3 the run failed. Bad input is one ``error: ...`` line on stderr, never a traceback.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from .core.errors import (EXIT_FAILED, EXIT_INVALID, EXIT_NOT_CONVERGED, EXIT_OK, ModelError, PasscoordError,
                          ScenarioError, UsageError)
from .node_params import ALL, DOMAIN_RANGE, FOXGLOVE_PORT, MODES, ON_DEATH, PORT_MAX
from .protocol import RUN_ID_LIMIT


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, not argparse's usage block
        raise UsageError(f"{self.prog}: {message} (see {self.prog.split()[0]} --help)")


def _checked(convert, ok, rule: str):
    """An argparse type: ``convert`` the text, then require ``ok(value)``; the message says ``rule``."""
    def parse(text: str):
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not {'an integer' if convert is int else 'a number'}: "
                                             f"{text!r}") from None
        if not ok(value):
            raise argparse.ArgumentTypeError(f"must be {rule} (got {text})")
        return value
    return parse


def _in_schema(name: str, convert, ok=None, rule: str = ""):
    """An argparse type checked against the node parameter ``name``'s range (one schema: node_params)."""
    param = ALL[name]
    base = _checked(convert, ok or (lambda v: True), rule)

    def parse(text: str):
        value = base(text)
        try:
            param.check(float(value) if param.kind == "double" else value)
        except UsageError as exc:
            raise argparse.ArgumentTypeError(str(exc).split(": ", 1)[-1]) from None
        return value
    return parse


def _range(name: str) -> str:
    """`` (range [low, high])`` of a node parameter, for --help."""
    return f" (range {ALL[name].range_text})"


_positive_float = _checked(float, lambda v: 0 < v < float("inf"), "a positive finite number")
_nonnegative_float = _checked(float, lambda v: 0 <= v < float("inf"), "a finite number >= 0")
_probability = _checked(float, lambda v: 0 <= v < 1, "a probability in [0, 1)")
_positive_int = _checked(int, lambda v: v > 0, "a positive integer")
_nonnegative_int = _checked(int, lambda v: v >= 0, "an integer >= 0")
_fifo_priority = _checked(int, lambda v: 1 <= v <= 99, "an integer from 1 to 99")
_domain_id = _checked(int, lambda v: DOMAIN_RANGE[0] <= v <= DOMAIN_RANGE[1],
                      f"a ROS domain id in [{DOMAIN_RANGE[0]}, {DOMAIN_RANGE[1]}]")
_run_id = _checked(int, lambda v: 0 <= v < RUN_ID_LIMIT, f"an integer in [0, 2**{RUN_ID_LIMIT.bit_length() - 1})")
_port = _checked(int, lambda v: 1 <= v <= PORT_MAX, f"a TCP port in [1, {PORT_MAX}]")


def _id_list(text: str) -> tuple[int, ...]:
    try:
        ids = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be agent ids separated by commas (got {text!r})") from None
    if not ids or min(ids) <= 0 or len(set(ids)) != len(ids):
        raise argparse.ArgumentTypeError(f"must be distinct positive agent ids (got {text!r})")
    return ids


def _progress_printer(label: str):
    """A progress callback that redraws one stderr line, only on a terminal."""
    if not sys.stderr.isatty():
        return None
    start = time.monotonic()

    def show(k: int, total: int) -> None:
        frac = k / total if total else 1.0
        sys.stderr.write(f"\r{label}: {100 * frac:5.1f}%  step {k}/{total}  {time.monotonic() - start:6.1f} s")
        if k >= total:
            sys.stderr.write("\n")
        sys.stderr.flush()
    return show


def _load(path: str, t_final: float | None = None):
    from .core.scenario import load_scenario
    scn = load_scenario(path)
    try:
        scn = scn.with_t_final(t_final)
    except ModelError as exc:
        raise UsageError(str(exc)) from None
    return scn


def _warn(scn) -> None:
    for w in scn.warnings:
        print(f"warning: {scn.path.name}: {w}", file=sys.stderr)


def check_arguments(parser: argparse.ArgumentParser) -> None:
    """``passcoord check``'s arguments: the scenario."""
    parser.add_argument("scenario")


def cmd_check(args) -> int:
    """``passcoord check``: validate a scenario, print its checks."""
    from .core.scenario import describe_checks
    scn = _load(args.scenario)
    _warn(scn)
    print(f"{scn.path.name}: {scn.name}: valid" + (f" ({scn.description})" if scn.description else ""))
    print(describe_checks(scn))
    print(_margin_line(scn))
    return EXIT_OK


def _margin_line(scn) -> str:
    """``check``'s delay-margin line, or why there is none (never an error: the scenario is valid)."""
    from .core.margin import delay_margin
    try:
        return delay_margin(scn).describe()
    except PasscoordError as exc:       # the loop cannot be linearized, or the network is too large
        return f"delay margin: not computed: {exc}"


def optimum_arguments(parser: argparse.ArgumentParser) -> None:
    """``passcoord optimum``'s arguments: the scenario, ``--json``."""
    parser.add_argument("scenario")
    parser.add_argument("--json", action="store_true")


def cmd_optimum(args) -> int:
    """``passcoord optimum``: the centralized optimum y*."""
    scn = _load(args.scenario)
    opt = scn.optimum
    if args.json:
        print(json.dumps({"ids": list(scn.ids), "y_star": [float(v) for v in opt.y_star],
                          "multiplier": opt.multiplier, "total": opt.total}))
        return EXIT_OK
    _warn(scn)
    print(f"optimum of {scn.name}: sum y_i = sum d_i^0 = {opt.total:.10g}, multiplier nu = {opt.multiplier:.10g}")
    for agent_id, y in zip(scn.ids, opt.y_star):
        print(f"  y*_{agent_id} = {y:.10g}")
    return EXIT_OK


def _report(summary: dict, scn, as_json: bool, extra: str = "") -> int:
    from .core.simulate import strict
    from .network.run_summary import verdict_line
    div = summary.get("divergence")
    if div:
        value = "non-finite" if div["value"] is None else f"{div['value']:g}"
        print(f"error: {scn.path.name}: diverged at t = {div['t']:g}, agent {div['agent']} "
              f"({div['quantity']} = {value})", file=sys.stderr)
    if as_json:
        print(json.dumps(strict(summary), allow_nan=False))
    elif div:
        return EXIT_NOT_CONVERGED
    else:
        print(f"{scn.name}: t = {summary['t']:g} s, {summary['steps']} steps{extra}")
        for agent_id, y, ys in zip(summary["ids"], summary["y"], summary["y_star"]):
            print(f"  y_{agent_id} = {y:.8g}   y*_{agent_id} = {ys:.8g}   error {abs(y - ys):.3g}")
        print(verdict_line(summary["max_abs_error"], summary["converged"], scn.tolerance))
    return EXIT_OK if summary["converged"] else EXIT_NOT_CONVERGED


def _plot(record: Path, png: str, title: str) -> None:
    from .core.plot import plot_record
    plot_record(record, png, title)
    print(f"plot: {png}", file=sys.stderr)


def _check_outputs(args, scn) -> None:
    """--record, --bag and --plot are writable (and the record and bag fit) before anything starts."""
    from .core.files import check_output
    from .network.plan import SPAWN_FLAGS, check_outputs
    check_outputs(scn, args.record or None, getattr(args, "bag", None) or None, SPAWN_FLAGS)
    if args.plot:
        check_output(args.plot, "--plot")


def _run_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags simulate and spawn share."""
    parser.add_argument("scenario")
    parser.add_argument("--t-final", type=_positive_float, metavar="T", help="horizon instead of the scenario's")
    parser.add_argument("--record", metavar="CSV", help="one row per agent per step")
    parser.add_argument("--plot", metavar="PNG", help="draw the run")
    parser.add_argument("--json", action="store_true", help="one JSON summary on stdout")


def simulate_arguments(parser: argparse.ArgumentParser) -> None:
    """``passcoord simulate``'s flags: the run's (``_run_arguments``), the scheme, the delay."""
    _run_arguments(parser)
    parser.add_argument("--scheme", choices=("sampled", "split", "batched", "exact"), default="sampled",
                        help="sampled: the network's own scheme, agent by agent (default); split: the same with "
                             "external plants held as a plant node holds them; batched: sampled, vectorized over "
                             "the agents (the same numbers, faster for large networks); exact: the continuous loop")
    parser.add_argument("--delay-steps", type=_nonnegative_int, default=0, metavar="K",
                        help="the delayed reference: every agent steps at k with its neighbours' lambda, z of step "
                             "k - K (their initial values before), as a realtime agent with stale values (default 0)")


def cmd_simulate(args) -> int:
    """``passcoord simulate``: the centralized reference run."""
    from .core.simulate import ModelFailure, simulate
    if args.delay_steps and args.scheme == "exact":
        raise UsageError("--delay-steps: the exact scheme integrates the continuous loop, which has no steps to "
                         "delay (use --scheme sampled, split or batched)")
    scn = _load(args.scenario, args.t_final)
    _check_outputs(args, scn)
    if not args.json:
        _warn(scn)
    record = Path(args.record) if args.record else None
    tmp = None
    if args.plot and record is None:
        import tempfile
        tmp = Path(tempfile.mkdtemp(prefix="passcoord-")) / "run.csv"
        record = tmp
    try:
        result = simulate(scn, args.scheme, record, None if args.json else _progress_printer(args.scheme),
                          delay_steps=args.delay_steps)
    except ModelFailure as exc:
        print(f"error: {scn.path.name}: {exc}" + (f"; record so far in {record}" if args.record else ""),
              file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("interrupted" + (f"; record so far in {record}" if record else ""), file=sys.stderr)
        return EXIT_FAILED
    if args.plot:
        _plot(record, args.plot, f"{scn.name} ({args.scheme} reference)")
    if tmp:
        import shutil
        shutil.rmtree(tmp.parent, ignore_errors=True)
    delayed = f", neighbours' values {args.delay_steps} steps old" if args.delay_steps else ""
    return _report(result.summary(), scn, args.json, f", scheme {args.scheme}{delayed}")


def _margin_runs(scn, lin_margin, as_json: bool):
    """The simulate bisection around the linear margin (its half and double), or None and why not."""
    from .core.margin import simulated_margin
    if lin_margin.steps is None:
        return None, f"no bounded margin to confirm ({lin_margin.status})"

    def show(run) -> None:
        verdict = "settles" if run.settled else "does not settle"
        sys.stderr.write(f"margin: K = {run.delay_steps}: {verdict} ({run.horizon_s:g} s simulated)\n")
    m = lin_margin.steps
    return simulated_margin(scn, m // 2, max(2 * m, 1), show if not as_json and sys.stderr.isatty() else None), ""


def _margin_plot(scn, lin_margin, sim, png: str) -> None:
    """Error at t_final against K: the bisection's runs and a grid from 0 to twice the margin."""
    from .core.margin import delayed_run
    from .core.plot import plot_margin
    m = lin_margin.steps or lin_margin.searched
    runs = {r.delay_steps: r for r in (sim.runs if sim else ())}
    for k in sorted({round(m * f / 4) for f in range(9)} | {m, m + 1}):
        if k not in runs:
            runs[k] = delayed_run(scn, k, longest=1.0)
    points = [(k, r.final_error, r.settled) for k, r in runs.items()]
    plot_margin(points, lin_margin.steps, png, f"{scn.name}: error at t = {scn.t_final:g} s against the delay",
                scn.dt, sim.steps if sim else None)
    print(f"plot: {png}", file=sys.stderr)


def _margin_report(scn, lin_margin, sim, agrees, why: str) -> None:
    """``passcoord margin``'s text: the linearization's line, each run of the bisection, its result."""
    print(f"{scn.path.name}: {scn.name}: {lin_margin.describe()}")
    if sim is None:
        print(f"simulate bisection: not run ({why})")
        return
    for r in sorted(sim.runs, key=lambda r: r.delay_steps):
        verdict = "settles" if r.settled else ("diverges" if r.diverged else "does not settle")
        print(f"  K = {r.delay_steps}: {verdict}; error {r.final_error:.3g} at t = {scn.t_final:g} s"
              + ("" if r.decided else " (undecided: the last ratio decides)")
              + (f" (simulated {r.horizon_s:g} s)" if r.horizon_s > scn.t_final else ""))
    found = "none" if sim.steps is None else f"{sim.steps} steps ({sim.steps * scn.dt:.4g} s)"
    print(f"simulate bisection: {found}" + (f" ({sim.note})" if sim.note else "")
          + ("" if agrees is None else (": agrees within one step" if agrees else ": DISAGREES")))


def _margin_json(scn, lin_margin, sim, agrees, why: str) -> dict:
    """``passcoord margin --json``: the linearization's figures, the bisection's, and whether they agree."""
    found = sim.steps if sim else None
    return dict(lin_margin.as_dict(), simulated_margin_steps=found,
                simulated_margin_s=None if found is None else float(f"{found * scn.dt:.12g}"), agrees=agrees,
                simulated=sim.as_dict() if sim else {"margin_steps": None, "note": why, "runs": []})


def margin_arguments(parser: argparse.ArgumentParser) -> None:
    """``passcoord margin``'s flags."""
    parser.add_argument("scenario")
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout (margin_steps, margin_s, ...)")
    parser.add_argument("--plot", metavar="PNG", help="draw the error at t_final against the delay, the margin marked")
    parser.add_argument("--no-simulate", action="store_true",
                        help="only the linearization (no bisection on delayed simulate runs)")
    parser.add_argument("--t-final", type=_positive_float, metavar="T",
                        help="horizon of the simulate runs instead of the scenario's (undecided runs go on longer)")
    parser.add_argument("--max-order", type=_positive_int, default=None, metavar="N",
                        help="the largest augmented matrix the search forms (default 2048; its eig costs N^3)")


def cmd_margin(args) -> int:
    """``passcoord margin``: the delay margin, from the linearization and from delayed simulate runs.

    Exit 0 when the margin is bounded and (unless --no-simulate) the bisection agrees within
    one step; 1 when there is no bounded margin or they disagree.
    """
    from .core.files import check_output
    from .core.linearize import LinearizationError
    from .core.margin import MAX_ORDER, delay_margin
    scn = _load(args.scenario, args.t_final)
    if args.plot:
        check_output(args.plot, "--plot")
    if not args.json:
        _warn(scn)
    try:
        lin_margin = delay_margin(scn, args.max_order or MAX_ORDER)
    except LinearizationError as exc:
        raise PasscoordError(f"{scn.path.name}: delay margin: {exc}") from None
    sim, why = (None, "--no-simulate") if args.no_simulate else _margin_runs(scn, lin_margin, args.json)
    agrees = None if sim is None or sim.steps is None else abs(sim.steps - lin_margin.steps) <= 1
    if args.plot:
        _margin_plot(scn, lin_margin, sim, args.plot)
    if args.json:
        print(json.dumps(_margin_json(scn, lin_margin, sim, agrees, why), allow_nan=False))
    else:
        _margin_report(scn, lin_margin, sim, agrees, why)
    confirmed = agrees is True or (args.no_simulate and agrees is None)
    return EXIT_OK if lin_margin.status == "bounded" and confirmed else EXIT_NOT_CONVERGED


def spawn_arguments(parser: argparse.ArgumentParser) -> None:
    """``passcoord spawn``'s flags: the run's (``_run_arguments``) and the network's.

    Each is declared by what it sets (its flag from :data:`~.plan.SPAWN_ARGUMENTS`, the one definition).
    """
    from .network.plan import SPAWN_FLAG, RunOptions
    _run_arguments(parser)

    def flag(name: str, **how) -> None:
        parser.add_argument(SPAWN_FLAG[name].flag, **how)
    flag("mode", choices=MODES, default=RunOptions.mode)
    flag("per_process", type=_positive_int, default=None, metavar="K",
         help="nodes per process (default: 1 for up to 4 per core; beyond, lockstep puts all into one process, "
              "realtime one process per core; raised past the discovery limit)")
    flag("batch", action="store_true",
         help="lockstep: agents sharing a process step one by one (through an in-process queue) instead of as one "
              "vectorized batch; the same numbers, slower")
    flag("bundles", action="store_true",
         help="lockstep, several processes of grouped agents: a message per cut edge and step instead of one "
              "bundle per neighbouring process and step; the same numbers, slower")
    flag("domain_id", type=_domain_id, default=None, metavar="D",
         help="ROS domain (default: a free one chosen for this run)")
    flag("priority", type=_fifo_priority, default=None, metavar="P",
         help="realtime: run the agent processes under SCHED_FIFO at priority P (1-99; needs CAP_SYS_NICE or "
              "ulimit -r)")
    flag("speed", type=_in_schema("speed", float), default=RunOptions.speed,
         help=f"realtime: simulated seconds per wall second (default {RunOptions.speed:g})" + _range("speed"))
    flag("timeout", type=_positive_float, default=None, metavar="S",
         help="wall-clock limit of the run (default: generous, from the horizon)")
    flag("on_death", choices=ON_DEATH, default=RunOptions.on_death,
         help=f"realtime: what to do when an agent dies (default {RunOptions.on_death})")
    flag("auth_key", metavar="FILE",
         help="the run's key file, signing every message (default: a fresh random key per run; the parts of a run "
              "split across hosts share one: passcoord key FILE)")
    flag("insecure", action="store_true",
         help="run without a key: nothing is signed, anyone in the domain can forge the run's messages (takeovers "
              "are flagged, not prevented)")
    flag("telemetry_every", type=_in_schema("telemetry_every", int, lambda v: v > 0, "positive"), default=None,
         metavar="N", help="publish telemetry every N steps (default: about 20 per simulated second)"
         + _range("telemetry_every"))
    flag("only", type=_id_list, default=None, metavar="I,J,...",
         help="start only these agents here; the others run on other hosts (same domain)")
    flag("run_id", type=_run_id, default=None, metavar="N",
         help="the run's identity (default: a random one; with --agents and a key: required, one fresh N given to "
              "every part; --insecure: derived from the scenario's name)")
    flag("monitor", action="store_true", help="do not start the monitor on this host")
    flag("monitor_elsewhere", action="store_true",
         help="with --agents: the run's monitor runs with another part (another host); none here, and these agents "
              "start once it reads their telemetry, so its verdict has their final samples")
    flag("foxglove", type=_port, nargs="?", const=FOXGLOVE_PORT, default=None, metavar="PORT",
         help=f"serve every topic of the run live to Foxglove on ws://127.0.0.1:PORT (default {FOXGLOVE_PORT})")
    flag("bag", metavar="DIR", default=None,
         help="record every topic of the run as a rosbag2 (MCAP storage) in DIR (a new directory)")
    flag("neighbour_delay_steps", type=_in_schema("neighbour_delay_steps", int), default=0, metavar="K",
         help="lockstep: every agent steps k with its neighbours' values of step k - K, the delayed reference "
              "(equal to simulate --delay-steps K to the bit)" + _range("neighbour_delay_steps"))
    flag("drop_probability", type=_probability, default=0.0, metavar="P",
         help="testing: each agent discards this share of incoming coupling messages")
    flag("start_timeout", type=_in_schema("start_timeout", float), default=None, metavar="S",
         help="seconds each agent waits for its neighbours (and the recorder and monitor spawn plans) to appear "
              "before it fails (default 30; the parts of a run split across hosts must start within it)"
         + _range("start_timeout"))
    flag("delay_s", type=_in_schema("delay_s", float), default=0.0, metavar="S",
         help="testing (realtime): extra delay of incoming coupling messages, seconds" + _range("delay_s"))
    flag("nan_every", type=_in_schema("nan_every", int, lambda v: v > 0, "positive"), default=None, metavar="N",
         help="testing: simulated external plants send NaN as every N-th output")
    flag("noise", type=_in_schema("noise", float), default=0.0, metavar="S",
         help="testing: Gaussian noise of standard deviation S on simulated plants' outputs")


def cmd_spawn(args) -> int:
    """``passcoord spawn``: run the ROS 2 network on this host."""
    from .network.spawn import RunFailed, run_spawn
    scn = _load(args.scenario, args.t_final)
    _check_outputs(args, scn)
    if not args.json:
        _warn(scn)
    tmp = None
    if args.plot and not args.record:
        import tempfile
        tmp = Path(tempfile.mkdtemp(prefix="passcoord-"))
        args.record = str(tmp / "run.csv")
    try:
        try:
            summary = run_spawn(scn, args)
        except RunFailed as exc:
            print(f"spawn: run failed: {exc.reason}", file=sys.stderr)
            if exc.record is not None:
                print(f"spawn: record of the steps every agent reached: {exc.record} ({exc.rows} rows)",
                      file=sys.stderr)
            print(f"spawn: logs kept in {exc.logs}", file=sys.stderr)
            return EXIT_FAILED
        if args.plot:
            _plot(Path(args.record), args.plot, f"{scn.name} (ROS 2 network, {args.mode})")
    finally:
        if tmp:
            import shutil
            shutil.rmtree(tmp, ignore_errors=True)
    extra = f", {summary.mode} over ROS 2, {summary.wall_s:.1f} s wall, {summary.steps_per_s:.0f} steps/s"
    return _report(summary.to_dict(), scn, args.json, extra)


def plant_arguments(parser: argparse.ArgumentParser) -> None:
    """``passcoord plant``'s flags: whose plant, and the run's mode, speed, domain, key and id."""
    parser.add_argument("scenario")
    parser.add_argument("--agent", type=_positive_int, required=True, metavar="I", help="whose plant")
    parser.add_argument("--mode", choices=MODES, default="realtime")
    parser.add_argument("--speed", type=_in_schema("speed", float), default=1.0,
                        help="realtime: simulated s per wall s" + _range("speed"))
    parser.add_argument("--domain-id", type=_domain_id, default=None, metavar="D",
                        help=f"ROS domain ({DOMAIN_RANGE[0]}-{DOMAIN_RANGE[1]})")
    parser.add_argument("--auth-key", metavar="FILE", help="the run's key file (as the agents have it)")
    parser.add_argument("--run-id", type=_run_id, default=None, metavar="N",
                        help="the run's identity (as spawn printed it)")


def cmd_plant(args) -> int:
    """``passcoord plant``: the plant node of one agent, in the foreground, until Ctrl-C."""
    import os
    scn = _load(args.scenario)
    if args.agent not in scn.ids or not scn.agent(args.agent).plant.external:
        raise UsageError(f"--agent: agent {args.agent}'s plant is not of type topic in {scn.path.name}")
    if args.domain_id is not None:
        os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)
    from .nodes.plant_node import main as plant_main
    extra = []
    if args.auth_key:
        from .core.files import read_key
        read_key(args.auth_key)
        extra += ["-p", f"auth_key_file:={Path(args.auth_key).resolve()}"]
    if args.run_id is not None:
        extra += ["-p", f"run_id:={args.run_id}"]
    return plant_main(["--ros-args", "-p", f"scenario:={scn.path}", "-p", f"agent_id:={args.agent}",
                       "-p", f"mode:={args.mode}", "-p", f"speed:={float(args.speed)}", *extra])


def key_arguments(parser: argparse.ArgumentParser) -> None:
    """``passcoord key``'s argument: the new key file."""
    parser.add_argument("file")


def cmd_key(args) -> int:
    """``passcoord key FILE``: a fresh random key (64 hex digits), mode 0600; an existing file is kept."""
    import os
    import secrets
    path = Path(args.file)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise UsageError(f"{path}: exists; a key file is never overwritten") from None
    except OSError as exc:
        raise UsageError(f"{path}: cannot write: {exc.strerror or exc}") from None
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(32) + "\n")
    print(f"key: {path} (mode 0600): give it to every part of the run with --auth-key", file=sys.stderr)
    return EXIT_OK


def plot_arguments(parser: argparse.ArgumentParser) -> None:
    """``passcoord plot``'s arguments: the record or bag, ``-o PNG``."""
    parser.add_argument("csv")
    parser.add_argument("-o", "--output", required=True, metavar="PNG")


def cmd_plot(args) -> int:
    """``passcoord plot``: draw a record or a bag."""
    from .core.plot import plot_record
    if not Path(args.csv).is_file() and not (Path(args.csv) / "metadata.yaml").is_file():
        raise UsageError(f"{args.csv}: no such record file or bag directory")
    try:
        plot_record(args.csv, args.output)
    except (ValueError, KeyError) as exc:
        raise UsageError(f"{args.csv}: not a passcoord record ({exc})") from None
    print(f"plot: {args.output}", file=sys.stderr)
    return EXIT_OK


def bench_arguments(parser: argparse.ArgumentParser) -> None:
    """``passcoord bench``'s flags (docs/BENCHMARK.md)."""
    b = parser
    b.add_argument("--sizes", default="4,16,64,128", metavar="N,N,...",
                   help="agent counts of the scale runs (default 4,16,64,128)")
    b.add_argument("--steps", type=_positive_int, default=2000, metavar="N",
                   help="lockstep steps per run (default 2000; large N get fewer to fit about 70 s)")
    b.add_argument("--json-out", metavar="FILE", default="bench.json", help="all figures (default bench.json)")
    b.add_argument("--pairs", type=_positive_int, default=None, metavar="N",
                   help="interleaved floor/network pairs (default 5)")
    b.add_argument("--no-converge", action="store_true",
                   help="skip running the largest N through spawn until it converges (the 2-minute target)")
    b.add_argument("--converge-cap", type=_positive_float, default=None, metavar="S",
                   help="wall-clock limit of the converge run (default 600 s)")
    b.add_argument("--no-realtime", action="store_true", help="skip the realtime rates (about 3 minutes)")
    b.add_argument("--large", type=int, default=None, metavar="N",
                   help="agents of the large run against simulate (default 1024, the scenario limit; 0 skips it)")
    b.add_argument("--large-steps", type=_positive_int, default=None, metavar="N",
                   help="steps of the large run (default: to t = 45 s, where it converges)")


def cmd_bench(args) -> int:
    """``passcoord bench``: the benchmark (docs/BENCHMARK.md)."""
    from .bench import run_bench
    return run_bench(args)


@dataclass(frozen=True)
class Verb:
    """One ``passcoord`` command, as a ros2cli verb: its help line, its flags and what runs it."""

    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


#: The commands, in ``--help`` order: each verb's flags sit beside its run function above.
VERBS = {
    "check": Verb("validate a scenario; print M_i, h_i, gain condition, observer eigenvalues, delay margin",
                  check_arguments, cmd_check),
    "optimum": Verb("the centralized optimum y*", optimum_arguments, cmd_optimum),
    "simulate": Verb("centralized reference run", simulate_arguments, cmd_simulate),
    "margin": Verb("the delay margin: how many steps old the neighbours' values may be", margin_arguments,
                   cmd_margin),
    "spawn": Verb("run the ROS 2 network on this machine", spawn_arguments, cmd_spawn),
    "plant": Verb("run an agent's external plant (type: topic) as a stand-in node", plant_arguments, cmd_plant),
    "key": Verb("write a fresh random key file (mode 0600) for runs split across hosts", key_arguments, cmd_key),
    "plot": Verb("draw a run record (CSV) or bag (spawn --bag)", plot_arguments, cmd_plot),
    "bench": Verb("benchmark the network against raw rclpy (see docs/BENCHMARK.md)", bench_arguments, cmd_bench),
}


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``passcoord``: one subcommand per verb (:data:`VERBS`), each with its flags."""
    p = _Parser(prog="passcoord", description="Distributed optimal coordination of passive agents "
                "(Tang & Yi) on ROS 2.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, verb in VERBS.items():
        verb.add_arguments(sub.add_parser(name, help=verb.help))
        sub.choices[name].set_defaults(func=verb.run)
    return p


def _reader_gone() -> int:
    """End quietly when stdout's reader closed the pipe (``| head``), as ``cat`` does, with nothing more to say."""
    import os
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())    # the interpreter's last flush must not fail again
    except (OSError, ValueError):
        pass
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``passcoord`` with ``argv``; returns the exit status (0-3, see the module)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        code = args.func(args)
        sys.stdout.flush()      # a reader that has gone (| head) is found here, not at exit
        return code
    except BrokenPipeError:
        return _reader_gone()
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_INVALID
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_INVALID
    except PasscoordError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_FAILED
    except OSError as exc:
        print(f"error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
