"""The content-addressed stage cache.

A stage's key is the sha256 of its key material: stage name, code version, the config fields
that affect its output, the keys of its upstream stages and the content hashes of the capture
files (and manifest part) it reads. Its artifacts live in `WORK/stages/NAME/KEY16/`, which only
ever appears complete: it is built in `WORK/tmp/` and renamed on success. Its `_record.json`
lists every file with size and sha256, so a folder that was damaged later is detected and
recomputed rather than served.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .fsutil import atomic_write_json, canonical_json, fsync_dir, sha256_file, sha256_text

RECORD_NAME = "_record.json"
VERIFIED_NAME = "_verified.json"
"""Beside the record: each output file's size, mtime, inode and the digest it last matched."""
RECORD_FORMAT = 1
KEY_DIR_LENGTH = 16


def make_key_material(stage: str, version: str, config: dict, upstream: dict[str, str],
                      manifest_part: Any, files: dict[str, str]) -> dict:
    return {"stage": stage, "version": str(version), "config": config, "upstream": upstream,
            "manifest_sha256": sha256_text(canonical_json(manifest_part)), "files": files}


def key_of(material: dict) -> str:
    return sha256_text(canonical_json(material))


def explain_change(old: dict | None, new: dict, manifest_old: Any = None, manifest_new: Any = None) -> list[str]:
    """Why `new` key material differs from the last one that ran, in words."""
    if old is None:
        return ["never run"]
    reasons: list[str] = []
    if old.get("version") != new["version"]:
        reasons.append(f"code version {old.get('version')} → {new['version']}")
    old_cfg, new_cfg = old.get("config", {}), new["config"]
    for name in sorted(set(old_cfg) | set(new_cfg)):
        if old_cfg.get(name, "<unset>") != new_cfg.get(name, "<unset>"):
            reasons.append(f"config {new['stage']}.{name}: {_short(old_cfg.get(name, '<unset>'))} → "
                           f"{_short(new_cfg.get(name, '<unset>'))}")
    old_up, new_up = old.get("upstream", {}), new["upstream"]
    for name in sorted(set(old_up) | set(new_up)):
        if old_up.get(name) != new_up.get(name):
            reasons.append(f"upstream {name} changed")
    if old.get("manifest_sha256") != new["manifest_sha256"]:
        fields = _changed_fields(manifest_old, manifest_new)
        reasons.append("manifest changed" + (f" ({', '.join(fields)})" if fields else ""))
    old_files, new_files = old.get("files", {}), new["files"]
    changed = sorted(f for f in new_files if f in old_files and old_files[f] != new_files[f])
    added = sorted(set(new_files) - set(old_files))
    removed = sorted(set(old_files) - set(new_files))
    for what, items in (("changed", changed), ("added", added), ("removed", removed)):
        if items:
            shown = ", ".join(items[:3]) + (f", … ({len(items)} in all)" if len(items) > 3 else "")
            reasons.append(f"capture file{'s' if len(items) > 1 else ''} {what}: {shown}")
    return reasons or ["key changed"]


def _short(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _changed_fields(old: Any, new: Any) -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    return []


@dataclass(frozen=True)
class CacheLookup:
    record: dict | None
    """The valid record for this key, or None."""
    problem: str | None
    """Why an existing folder for this key cannot be served (corrupt, half-written)."""


class WorkStore:
    """The work directory's layout and the cache operations on it."""

    def __init__(self, work_dir: Path):
        self.root = work_dir
        self.stages_dir = work_dir / "stages"
        self.tmp_dir = work_dir / "tmp"
        self.resume_root = work_dir / "resume"
        self.logs_dir = work_dir / "logs"
        self.report_dir = work_dir / "report"
        self.hash_cache_path = work_dir / "file_hashes.json"
        self.lock_path = work_dir / ".lock"

    def stage_dir(self, stage: str, key: str) -> Path:
        return self.stages_dir / stage / key[:KEY_DIR_LENGTH]

    def log_path(self, stage: str, key: str) -> Path:
        return self.logs_dir / stage / f"{key[:KEY_DIR_LENGTH]}.log"

    def resume_dir(self, stage: str, key: str) -> Path:
        """Where a stage may keep state to continue an interrupted run of this key (see StageContext)."""
        return self.resume_root / f"{stage}-{key[:KEY_DIR_LENGTH]}"

    def lookup(self, stage: str, key: str) -> CacheLookup:
        folder = self.stage_dir(stage, key)
        if not folder.exists():
            return CacheLookup(None, None)
        problem = None
        try:
            record = json.loads((folder / RECORD_NAME).read_text())
        except FileNotFoundError:
            return CacheLookup(None, f"{folder} has no {RECORD_NAME} (half-written)")
        except (OSError, ValueError) as exc:
            return CacheLookup(None, f"{folder / RECORD_NAME} is unreadable ({exc})")
        if record.get("format") != RECORD_FORMAT or record.get("key") != key:
            return CacheLookup(None, f"{folder / RECORD_NAME} belongs to another key or format")
        # Each file's digest is checked against the record; a file whose size, mtime and inode are
        # those it had when last found intact is not read again (as for capture files).
        verified, written_ns = _read_verified(folder)
        fresh: dict[str, list] = {}
        for rel, (size, digest) in sorted(record.get("files", {}).items()):
            path = folder / rel
            try:
                st = path.stat()
            except OSError:
                problem = f"{path} is missing"
                break
            if st.st_size != size:
                problem = f"{path} has {st.st_size} bytes, expected {size}"
                break
            stamp = [st.st_size, st.st_mtime_ns, st.st_ino]
            known = verified.get(rel)
            # A stamp counts only for a file last modified well before it was recorded (as git's
            # racily-clean check): a write in the same timestamp tick would keep size and mtime.
            if known is not None and known[:3] == stamp and known[3] == digest and \
                    st.st_mtime_ns < written_ns - RACY_NS:
                fresh[rel] = known
                continue
            if sha256_file(path) != digest:
                problem = f"{path} content changed"
                break
            fresh[rel] = [*stamp, digest]
        if problem:
            return CacheLookup(None, f"cached output corrupt: {problem}")
        if fresh != verified:
            _write_verified(folder, fresh)
        return CacheLookup(record, None)

    def latest_record(self, stage: str) -> dict | None:
        """The most recently finished record of `stage`, whatever its key (to explain staleness)."""
        best = None
        for record_path in (self.stages_dir / stage).glob(f"*/{RECORD_NAME}"):
            try:
                record = json.loads(record_path.read_text())
            except (OSError, ValueError):
                continue
            if best is None or record.get("finished_at", 0) > best.get("finished_at", 0):
                best = record
        return best

    def new_temp_dir(self, stage: str, key: str) -> Path:
        self.tmp_dir.mkdir(parents=True, exist_ok=True)
        path = self.tmp_dir / f"{stage}-{key[:KEY_DIR_LENGTH]}-{os.getpid()}-{time.time_ns()}"
        path.mkdir()
        return path

    def clean_temp(self) -> list[Path]:
        """Remove leftovers of killed runs. Only call while holding the work-dir lock."""
        removed = []
        if self.tmp_dir.exists():
            for child in self.tmp_dir.iterdir():
                shutil.rmtree(child, ignore_errors=True) if child.is_dir() else child.unlink(missing_ok=True)
                removed.append(child)
        return removed

    def publish(self, tmp: Path, stage: str, key: str, record: dict) -> Path:
        """Seal `tmp` (hash every file into the record) and rename it into place."""
        files = {}
        for path in sorted(tmp.rglob("*")):
            if path.is_file() and path.name not in (RECORD_NAME, VERIFIED_NAME):
                files[path.relative_to(tmp).as_posix()] = [path.stat().st_size, sha256_file(path)]
        record = {**record, "format": RECORD_FORMAT, "key": key, "files": files}
        atomic_write_json(tmp / RECORD_NAME, record)
        # Renaming the folder keeps each file's inode and mtime: the first cached run reads none.
        _write_verified(tmp, {rel: [(st := (tmp / rel).stat()).st_size, st.st_mtime_ns, st.st_ino, digest]
                              for rel, (_, digest) in files.items()})
        final = self.stage_dir(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():
            # A forced re-run or a corrupt folder: move the old one aside first; a crash between
            # the two renames leaves no folder for this key, which the next run recomputes.
            trash = self.tmp_dir / f"old-{stage}-{key[:KEY_DIR_LENGTH]}-{time.time_ns()}"
            os.rename(final, trash)
            os.rename(tmp, final)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.rename(tmp, final)
        fsync_dir(final.parent)
        return final


RACY_NS = 1_000_000_000
"""Files modified less than this before their stamps were recorded are hashed again."""


def _read_verified(folder: Path) -> tuple[dict[str, list], int]:
    try:
        loaded = json.loads((folder / VERIFIED_NAME).read_text())
        return dict(loaded["files"]), int(loaded["written_ns"])
    except (OSError, ValueError, KeyError, TypeError):
        return {}, 0


def _write_verified(folder: Path, entries: dict[str, list]) -> None:
    try:
        atomic_write_json(folder / VERIFIED_NAME, {"written_ns": time.time_ns(), "files": entries})
    except OSError:  # a read-only work dir only costs re-hashing next time
        pass
