"""Start the ROS 2 network without ``ros2 launch``: run a :class:`~.plan.NetworkPlan` to its end.

One process per agent by default (``--agents-per-process K`` groups them); its own ROS
domain and localhost discovery unless the environment says otherwise. The plan
(:mod:`.plan`) says what runs; the supervisor (:mod:`.supervisor`) starts it, watches it,
and stops everything on completion, on a signal and when a part of the run dies.
"""
from __future__ import annotations

import shutil
import sys

from ..core.errors import UsageError
from ..core.scenario import Scenario
from .plan import (MAX_PROCESSES, SPAWN_ARGUMENTS, SPAWN_FLAG, SPAWN_FLAGS, NetworkPlan, RunOptions, forget_key,
                   network_plan)
from .run_summary import RunSummary
from .supervisor import Policy, RunFailed, Supervisor


def insecure_line(plan: NetworkPlan, who: str = "spawn") -> str | None:
    """The first line of an unsigned run (spawn's, or a launch's with ``who="launch"``); None if it is signed."""
    if plan.key is not None:
        return None
    return (f"{who}: INSECURE: no key, nothing is signed: anyone in ROS domain {plan.domain} can forge this "
            "run's messages (takeovers are flagged, not prevented)")


def _announce(plan: NetworkPlan, log) -> None:
    scn = plan.scenario
    if plan.key is None:   # said even with --json: the first line of every insecure run
        print(insecure_line(plan), file=sys.stderr)
    if plan.asked_per_process and plan.per_process != plan.asked_per_process:
        log(f"spawn: {len(plan.ids)} agents need {plan.per_process} agents per process to stay within "
            f"{MAX_PROCESSES} processes (LOCALHOST discovery)")
    log(f"spawn: {scn.name}: ROS domain {plan.domain} ({plan.domain_source}); watch it with "
        f"ROS_DOMAIN_ID={plan.domain} ros2 topic echo /{scn.name}/max_error")
    n_procs = len(plan.agent_processes) + len(plan.role("plant"))
    signed = ("signed with a fresh key" if plan.fresh_key else f"signed with {plan.key}") if plan.key else "unsigned"
    log(f"spawn: {len(plan.ids)} agents in {n_procs} processes, {plan.mode}, run {plan.run_id} ({signed}), "
        f"{scn.steps} steps of {scn.dt:g} s; the run's parts and logs: {plan.run_dir}")
    if plan.foxglove is not None:
        log(f"spawn: live view: open Foxglove and connect to ws://127.0.0.1:{plan.foxglove}")


def _warn_intruders(plan: NetworkPlan, summary: RunSummary) -> None:
    name = plan.scenario.name
    if summary.other_runs:
        print(f"spawn: another run of {name} was active in domain {plan.domain} (run ids "
              f"{', '.join(map(str, summary.other_runs))}); its samples were refused, the runs kept apart",
              file=sys.stderr)
    if summary.impostors:
        print(f"spawn: someone other than agents {list(summary.impostors)} wrote on their topics (an impostor: "
              "a new epoch while they lived, two samples of one step, or a second stream behind; see "
              "rejected_by_reason)" + ("" if plan.key is not None else
                                       ": unsigned, the values used may be its; run with a key"), file=sys.stderr)


def spawn_network(plan: NetworkPlan | Scenario, policy: Policy = Policy(), signals: bool = True, **options):
    """Run a network plan to its end on this host and return its result.

    Parameters
    ----------
    plan : NetworkPlan or Scenario
        The run, planned by :func:`~passcoord_ros.network.plan.network_plan`; or a scenario, planned here
        with ``options``.
    policy : Policy
        Restart limits, timeouts and teardown of the supervisor.
    signals : bool
        Read the merged record into the result's arrays (False: the summary only).
    **options
        :class:`~passcoord_ros.network.plan.RunOptions` fields, when ``plan`` is a scenario.

    Returns
    -------
    NetworkResult
        ``RunResult``'s signals (``y``, ``lam``, ``z``, ``u``, ``d``, ``d0_hat`` at the recorded
        steps; ``plot()``, ``to_dataframe()``) and the network's ``mode``, ``steps_per_s``,
        ``rejected``, ``impostors``; ``summary()`` is ``passcoord spawn --json``'s object.

    Raises
    ------
    RunFailed
        The run could not finish: ``reason``, ``logs`` (the kept run directory), ``record``.

    Examples
    --------
    >>> from passcoord_ros import load_scenario, network_plan, RunOptions, spawn_network
    >>> scn = load_scenario("config/inventory.yaml").with_t_final(2.0)
    >>> run = spawn_network(network_plan(scn, RunOptions(quiet=True)))   # doctest: +SKIP
    >>> run.converged, run.y.shape, run.mode                              # doctest: +SKIP
    (False, (201, 4), 'lockstep')
    """
    from .network_result import network_result
    if isinstance(plan, Scenario):
        plan = network_plan(plan, RunOptions(**options))
    elif options:
        raise UsageError(f"spawn_network: options {sorted(options)} are for a scenario; a plan has its own")
    _announce(plan, (lambda *a: None) if plan.quiet else (lambda *a: print(*a, file=sys.stderr)))
    try:
        outcome = Supervisor(plan, policy).run()
    except RunFailed:
        forget_key(plan)     # the logs stay for the user to read; the run's key goes with the run
        raise
    _warn_intruders(plan, outcome.summary)
    result = network_result(outcome.summary, outcome.record if signals else None, plan.scenario.tolerance)
    if not plan.keep_dir:
        shutil.rmtree(plan.run_dir, ignore_errors=True)
    return result


def _check_modes(args) -> None:
    """The flags of one mode only, refused in the other (each refusal naming its flag)."""
    flag = {name: f.flag for name, f in SPAWN_FLAG.items()}

    def given(name: str):
        return getattr(args, SPAWN_FLAG[name].dest, None)
    if given("neighbour_delay_steps") and args.mode != "lockstep":
        raise UsageError(f"{flag['neighbour_delay_steps']}: lockstep only (a realtime network's values are as old "
                         "as they come; watch their age against the margin: passcoord margin)")
    if given("priority") and args.mode != "realtime":
        raise UsageError(f"{flag['priority']}: realtime only (lockstep waits for its neighbours, not for the clock)")
    lossy = ("drop_probability", "delay_s", "nan_every")
    if args.mode == "lockstep" and any(given(name) for name in lossy):
        raise UsageError(f"{'/'.join(flag[name] for name in lossy)}: realtime mode only (lockstep needs every message)")


def check_port(port: int, flag: str = SPAWN_FLAGS["port"]) -> None:
    """The Foxglove bridge's port is free on 127.0.0.1 (else one line naming ``flag``, before anything starts)."""
    import importlib.util
    import socket
    if importlib.util.find_spec("passcoord_ros.nodes.foxglove_node") is None:
        raise UsageError(f"{flag}: this installation has no Foxglove bridge (passcoord_ros.nodes.foxglove_node)")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            raise UsageError(f"{flag}: port {port} on 127.0.0.1: {exc.strerror or exc}") from None


def options_from_args(scn: Scenario, args) -> RunOptions:
    """``passcoord spawn``'s flags as :class:`RunOptions`, each where :data:`~.plan.SPAWN_ARGUMENTS` says.

    The cross-flag rules are checked here: a flag of the other mode, a busy Foxglove port.
    """
    _check_modes(args)
    if getattr(args, "foxglove", None) is not None:
        check_port(args.foxglove)
    fields: dict[str, object] = {}
    params: dict[str, dict[str, object]] = {"extra_params": {}, "plant_params": {}}
    for f in SPAWN_ARGUMENTS:
        value = getattr(args, f.dest, None)
        if f.option in params:
            if value:                     # given: a node parameter of its own
                params[f.option][f.param] = False if f.negated else value
        elif f.option is not None and value is not None:
            fields[f.option] = (not value) if f.negated else (value or None if isinstance(value, str) else value)
    if params["extra_params"].get("neighbour_delay_steps"):
        params["extra_params"]["batch"] = False     # the delayed inbox steps one agent at a time
    if fields.get("only"):
        fields["only"] = tuple(sorted(fields["only"]))
    return RunOptions(**fields, **params)


def run_spawn(scn: Scenario, args) -> RunSummary:
    """``passcoord spawn``: plan the run from the command line (refusing bad values first), run it."""
    plan = network_plan(scn, options_from_args(scn, args))
    return spawn_network(plan, signals=False).run_summary
