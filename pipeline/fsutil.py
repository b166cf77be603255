"""Small filesystem helpers: atomic writes, canonical JSON, content hashes with a stat cache."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no whitespace: equal values give equal strings (and hashes)."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def sha256_file(path: Path) -> str:
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def atomic_write_text(path: Path, text: str) -> None:
    """Write via a temporary file in the same folder and rename: readers see old or new, never half."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: Path, value: Any) -> None:
    atomic_write_text(path, json.dumps(value, indent=2, sort_keys=True, allow_nan=False) + "\n")


def fsync_dir(path: Path) -> None:
    """Make a rename inside `path` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class FileHashCache:
    """sha256 of capture files, re-hashed only when size, mtime or inode change (as DVC does).

    Stored as JSON in the work dir; a missing or unreadable cache just means re-hashing.
    """

    def __init__(self, path: Path):
        self.path = path
        self._entries: dict[str, list] = {}
        self._seen: dict[str, tuple[list, str]] = {}
        self._dirty = False
        try:
            loaded = json.loads(path.read_text())
            if isinstance(loaded, dict):
                self._entries = loaded
        except (OSError, ValueError):
            pass

    def digest(self, path: Path) -> str:
        st = path.stat()
        stamp = [st.st_size, st.st_mtime_ns, st.st_ino]
        seen = self._seen.get(str(path))
        if seen is not None and seen[0] == stamp:  # the same path again: no resolve()
            return seen[1]
        key = str(path.resolve())
        entry = self._entries.get(key)
        if entry and entry[:3] == stamp:
            digest = entry[3]
        else:
            digest = sha256_file(path)
            self._entries[key] = [*stamp, digest]
            self._dirty = True
        self._seen[str(path)] = (stamp, digest)
        return digest

    def save(self) -> None:
        if self._dirty:
            atomic_write_json(self.path, self._entries)
            self._dirty = False
