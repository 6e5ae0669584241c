"""Process-tree checks for the fail-safe tests: which processes are still running, and small
tmpfs mounts (root only) for a read-only or nearly full log folder."""

from __future__ import annotations

import os
import subprocess
import threading
import uuid
from contextlib import contextmanager
from pathlib import Path

import psutil
import pytest


def processes_using(marker: str) -> list[int]:
    """Pids of live (not zombie) processes whose command line mentions ``marker``."""
    found = []
    for p in psutil.process_iter(["pid", "cmdline", "status"]):
        try:
            if p.info["status"] != psutil.STATUS_ZOMBIE and marker in " ".join(
                    p.info["cmdline"] or ()):
                found.append(p.info["pid"])
        except psutil.Error:
            continue
    return [pid for pid in found if pid != os.getpid()]


def all_gone(marker: str, timeout: float) -> bool:
    """True once no process mentions ``marker`` (polled with a deadline, not slept on)."""
    pause = threading.Event()
    for _ in range(int(timeout / 0.1)):
        if not processes_using(marker):
            return True
        pause.wait(0.1)
    return not processes_using(marker)


@contextmanager
def tmpfs(parent: Path, size: str, *, read_only: bool = False):
    """A tmpfs of ``size`` (mount's syntax: ``4m``, ``205312k``) mounted under ``parent`` for
    the block; skips the test, saying why, where mounting is impossible (not root, no mount)."""
    where = parent / f"fs-{uuid.uuid4().hex[:8]}"
    where.mkdir()
    opts = f"size={size}" + (",ro" if read_only else "")
    try:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(where)],
                           check=False, capture_output=True, text=True)
    except OSError as exc:
        pytest.skip(f"cannot run mount here: {exc}")
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {r.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False, capture_output=True)
