"""Fast DDS's shared-memory hygiene: the files a run's processes leave in /dev/shm, removed when it ends.

A process killed mid-run (SIGKILL, a crash) cannot remove its shared-memory segments and
port files; spawn's supervisor notes the files before a run (:func:`shm_files`) and removes
after it those that no live process holds (:func:`clean_shared_memory`).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

#: Where Fast DDS keeps its shared-memory segments, ports and their locks.
SHM_DIR = Path("/dev/shm")


def shm_files() -> set[str]:
    """Fast DDS's shared-memory files (segments, ports, their locks and semaphores)."""
    try:
        return {p.name for p in SHM_DIR.iterdir() if "fastrtps_" in p.name}
    except OSError:
        return set()


def _mapped_shm() -> set[str]:
    """Names under /dev/shm that some live process has mapped or open."""
    used: set[str] = set()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            for line in (proc / "maps").read_text(errors="replace").splitlines():
                if "/dev/shm/" in line:
                    used.add(line.rsplit("/dev/shm/", 1)[1].split()[0])
            for fd in (proc / "fd").iterdir():
                target = os.readlink(fd)
                if target.startswith("/dev/shm/"):
                    used.add(target[len("/dev/shm/"):])
        except OSError:
            continue
    return used


def clean_shared_memory(before: set[str] | None = None) -> int:
    """Remove the Fast DDS shared-memory files that dead processes left in /dev/shm.

    ``fastdds shm clean`` (it ships in the wheels) removes the zombies it can prove dead by
    their lock files; a killed process also leaves port files without locks, and of those
    this removes the ones made since ``before`` that no live process maps or holds open.
    The number of files removed so.
    """
    tool = shutil.which("fastdds") or str(Path(sys.executable).with_name("fastdds"))
    if Path(tool).exists():
        try:
            subprocess.run([tool, "shm", "clean"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           stdin=subprocess.DEVNULL, timeout=20, check=False)
        except (OSError, subprocess.TimeoutExpired):
            pass
    if before is None:
        return 0
    left = shm_files() - before
    removed = 0
    for name in (left - _mapped_shm()) if left else ():
        try:
            (SHM_DIR / name).unlink()
            removed += 1
        except OSError:
            pass
    return removed
