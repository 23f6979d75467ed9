"""Files a run reads or writes, checked before anything starts.

Every check raises :class:`UsageError` whose text is the one line a user sees:
``PATH: what is wrong``.
"""
from __future__ import annotations

import os
import shutil
import stat
import sys
from pathlib import Path

from .errors import UsageError

#: An HMAC key shorter than this is refused (RFC 2104 asks for at least the hash length, 32 bytes,
#: for full strength; 16 is the floor we accept).
MIN_KEY_BYTES = 16
#: Key files are small; anything larger is not a key.
MAX_KEY_BYTES = 4096


def read_key(path: str | Path, warn=lambda text: print(text, file=sys.stderr)) -> bytes:
    """Read the shared HMAC key from a file.

    Refused if missing, not a regular file, unreadable, empty or too short; a
    warning (as ssh gives) when group or others may read it.
    """
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise UsageError(f"{path}: no such key file") from None
    except OSError as exc:
        raise UsageError(f"{path}: cannot read the key file: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise UsageError(f"{path}: is a directory, not a key file")
    if not stat.S_ISREG(st.st_mode):
        raise UsageError(f"{path}: is not a regular file (a key file is)")
    if st.st_size > MAX_KEY_BYTES:
        raise UsageError(f"{path}: {st.st_size} bytes is no key file (at most {MAX_KEY_BYTES})")
    try:
        key = path.read_bytes().strip()
    except OSError as exc:
        raise UsageError(f"{path}: cannot read the key file: {exc.strerror or exc}") from None
    if not key:
        raise UsageError(f"{path}: the key file is empty")
    if len(key) < MIN_KEY_BYTES:
        raise UsageError(f"{path}: key too short ({len(key)} bytes; use at least {MIN_KEY_BYTES}, "
                         f"e.g. head -c 32 /dev/urandom | xxd -p > {path.name})")
    if st.st_mode & 0o077:
        warn(f"warning: {path}: the key file is readable by others (mode {stat.S_IMODE(st.st_mode):o}); "
             f"chmod 600 {path}")
    return key


def check_output(path: str | Path, flag: str, needs_bytes: int = 0) -> Path:
    """Check an output file the run will write.

    Its directory exists and is writable, it is not a directory itself, and (when
    ``needs_bytes`` is given) the filesystem has room for it.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise UsageError(f"{flag}: {path}: is a directory")
    if not parent.exists():
        raise UsageError(f"{flag}: {path}: directory {parent} does not exist")
    if not parent.is_dir():
        raise UsageError(f"{flag}: {path}: {parent} is not a directory")
    target = path if path.exists() else parent
    if not os.access(target, os.W_OK):
        why = "read-only filesystem" if _read_only(parent) else "permission denied"
        raise UsageError(f"{flag}: {path}: cannot write there ({why})")
    if needs_bytes:
        free = shutil.disk_usage(parent).free
        if free < needs_bytes:
            raise UsageError(f"{flag}: {path}: needs about {needs_bytes / 1e6:.1f} MB, the filesystem has "
                             f"{free / 1e6:.1f} MB free")
    return path


def _read_only(directory: Path) -> bool:
    try:
        return bool(os.statvfs(directory).f_flag & os.ST_RDONLY)
    except OSError:
        return False
