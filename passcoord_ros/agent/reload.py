"""Scenario reloads off the stepping thread: a worker reads and checks each new version of the file.

The file is loaded and validated in a child process (``python -m passcoord_ros.agent.reload
FILE ID``), so neither its CPU time nor the GIL is taken from the agent's steps, however large
the new scenario is. The runtime takes the outcome at a step boundary (:meth:`ScenarioWatcher.take`):
the agent's new neighbours, or why the new version was refused (the running scenario stays).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Callable, NamedTuple

#: How often the file's modification time is looked at, seconds.
POLL_S = 1.0
#: A changed file is read once it has stayed unchanged this long (a writer may still be at it).
SETTLE_S = 0.2
#: Reading and checking one version may take this long before it is refused.
RELOAD_TIMEOUT_S = 300.0


class Update(NamedTuple):
    """One reload's outcome: the agent's neighbours ``((j, a_ij), ...)``, absent from the file, or refused."""

    neighbours: tuple[tuple[int, float], ...] = ()
    absent: bool = False          # the agent is not in the new version: nothing changes for it
    error: str | None = None      # the one line saying why the version was refused
    agents: int = 0               # how many agents the new version has


def load_in_child(path: Path, agent: int, timeout_s: float = RELOAD_TIMEOUT_S) -> Update:
    """Load and check ``path`` in a child process; the agent's neighbours there, or the refusal."""
    cmd = [sys.executable, "-m", "passcoord_ros.agent.reload", str(path), str(agent)]
    env = dict(os.environ)
    here = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = here + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env)
    except subprocess.TimeoutExpired:
        return Update(error=f"{path}: not read within {timeout_s:g} s")
    except OSError as exc:
        return Update(error=f"{path}: cannot check it: {exc}")
    try:
        out = json.loads(done.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        tail = (done.stderr.strip().splitlines() or ["no answer"])[-1]
        return Update(error=f"{path}: checking it failed: {tail}")
    if "error" in out:
        return Update(error=out["error"])
    if out.get("absent"):
        return Update(absent=True)
    return Update(neighbours=tuple((int(j), float(a)) for j, a in out["neighbours"]), agents=int(out["agents"]))


class ScenarioWatcher:
    """Follow ``path`` on a worker thread; each new version is loaded by ``load`` (default: a child)."""

    def __init__(self, path: Path, agent: int, load: Callable[[Path, int], Update] = load_in_child,
                 poll_s: float = POLL_S) -> None:
        self.path, self.agent = Path(path), agent
        self._load, self._poll = load, poll_s
        self._seen = self._signature()
        self._pending: Update | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"scenario-watch-{agent}", daemon=True)
        self._thread.start()

    def _signature(self):
        try:
            st = self.path.stat()
        except OSError:
            return None
        return st.st_mtime_ns, st.st_size

    def _run(self) -> None:
        while not self._stop.wait(self._poll):
            sig = self._signature()
            if sig == self._seen or sig is None:
                continue
            while not self._stop.wait(SETTLE_S) and self._signature() != sig:
                sig = self._signature()     # still being written
            self._seen = sig
            update = self._load(self.path, self.agent)
            with self._lock:
                self._pending = update      # a newer outcome replaces one not yet taken

    def take(self) -> Update | None:
        """The latest outcome not yet taken, or None (never waits)."""
        if self._pending is None:
            return None
        with self._lock:
            update, self._pending = self._pending, None
        return update

    def close(self) -> None:
        """Stop following the file (a load under way finishes on its own, its outcome unused)."""
        self._stop.set()


def main(argv: list[str] | None = None) -> int:
    """Child side: print ``{"neighbours": [[j, a], ...], "agents": N}``, ``{"absent": true}`` or ``{"error": LINE}``."""
    path, agent = (argv if argv is not None else sys.argv[1:])[:2]
    os.nice(19)     # the agent's steps come first: this child takes the CPU they leave
    from ..core.errors import PasscoordError
    from ..core.scenario import load_scenario
    try:
        scn = load_scenario(path)
    except (PasscoordError, OSError, ValueError) as exc:
        print(json.dumps({"error": " ".join(str(exc).split())}))
        return 0
    if int(agent) not in scn.ids:
        print(json.dumps({"absent": True}))
        return 0
    print(json.dumps({"neighbours": [[j, a] for j, a in scn.agent(int(agent)).neighbours], "agents": len(scn.ids)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
