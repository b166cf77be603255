"""One run at a time per work directory.

`filelock` takes an flock on WORK/.lock; the kernel drops it when the holder dies, even by
SIGKILL, so a killed run never leaves a stale lock. Who holds it is written beside it, so the
second run can say whom it is waiting for.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

from filelock import FileLock, Timeout

from .errors import WorkDirBusy
from .fsutil import atomic_write_json


def _holder_text(info_path: Path) -> str:
    try:
        info = json.loads(info_path.read_text())
    except (OSError, ValueError):
        return "another run"
    started = time.strftime("%H:%M:%S", time.localtime(info.get("started", 0)))
    return f"pid {info.get('pid')} on {info.get('host')}, started {started}: {info.get('command', '')}"


@contextmanager
def work_dir_lock(lock_path: Path, wait_s: float = 0.0,
                  on_wait: Callable[[str], None] | None = None) -> Iterator[None]:
    """Hold the work dir's lock; wait up to `wait_s` seconds (0: fail at once) for another run."""
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    info_path = lock_path.with_name(lock_path.name + ".holder")
    lock = FileLock(str(lock_path))
    try:
        lock.acquire(timeout=0)
    except Timeout:
        holder = _holder_text(info_path)
        if wait_s <= 0:
            raise WorkDirBusy(f"work dir {lock_path.parent} is in use by {holder}; wait for it to finish, "
                              "pass --wait SECONDS, or use another --work") from None
        if on_wait:
            on_wait(f"waiting up to {wait_s:g} s for {holder}")
        try:
            lock.acquire(timeout=wait_s)
        except Timeout:
            raise WorkDirBusy(f"work dir {lock_path.parent} is still in use by {holder} after {wait_s:g} s; "
                              "try again later or use another --work") from None
    try:
        atomic_write_json(info_path, {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(),
                                      "command": " ".join(["pipeline", *sys.argv[1:]])[:200]})
        yield
    finally:
        info_path.unlink(missing_ok=True)
        lock.release()
