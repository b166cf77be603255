"""What a stage is: its declaration (name, code version, upstream, config, inputs, skip rule)
and the context it runs in. Stages meet only through artifacts handed over by the runner."""

from __future__ import annotations

import logging
import math
import sys
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Iterable, Mapping, TextIO

from .config import NoConfig, RunConfig
from .errors import StageFailed
from .manifest import Capture


@dataclass(frozen=True)
class StageInputs:
    """What a stage reads from the capture; all of it enters the cache key."""

    files: tuple[str, ...]
    """Capture-relative paths whose content the stage reads."""
    manifest: Any
    """The JSON-able part of the manifest the stage depends on."""


@dataclass
class StageResult:
    """What `Stage.run` returns: artifact paths relative to the output folder, and metrics."""

    artifacts: dict[str, str] = field(default_factory=dict)
    metrics: dict[str, float | int | None] = field(default_factory=dict)


@dataclass(frozen=True)
class Peer:
    """A plain library baseline a user would otherwise run instead of a stage; `pipeline bench`
    runs it beside the stage's settings, on the same capture and upstream outputs."""

    name: str
    """Short name in the bench table, e.g. "COLMAP defaults"."""
    function: str
    """"module:function", imported only when the bench runs it: `function(PeerInputs)` returns
    the stage's metrics it can score (same names) and `seconds`, the library work's wall time."""
    description: str = ""


@dataclass(frozen=True)
class PeerInputs:
    """What a peer gets: the capture, the stage's own output (from the bench's default run) and
    its upstream outputs, and an empty scratch folder."""

    capture: Capture
    own: "UpstreamView"
    upstream: Mapping[str, "UpstreamView"]
    scratch: Path


class Stage(ABC):
    """Base of every stage. Subclasses set the class attributes and implement `run`."""

    name: ClassVar[str]
    version: ClassVar[str]
    """Code version: bump it whenever a change can alter the stage's output."""
    upstream: ClassVar[tuple[str, ...]] = ()
    optional_upstream: ClassVar[tuple[str, ...]] = ()
    """Upstream stages this one can run without. When any other upstream stage is skipped because
    it does not apply to the capture, this stage is skipped too, with that reason."""
    config_class: ClassVar[type] = NoConfig
    resources: ClassVar[dict[str, float]] = {"cpu": 1}
    """What one run needs (`cpu`, `gpu`), for executors that schedule by resource."""
    peers: ClassVar[tuple[Peer, ...]] = ()
    """The plain baselines `pipeline bench` runs beside this stage (none: nothing to compare with)."""

    def skip_reason(self, capture: Capture, config: Any) -> str | None:
        """Why this stage does not apply to `capture`, or None when it does."""
        return None

    def inputs(self, capture: Capture, config: Any) -> StageInputs:
        """Default: every file the manifest names and the whole manifest."""
        return StageInputs(files=tuple(capture.files()), manifest=capture.manifest.model_dump(mode="json"))

    @abstractmethod
    def run(self, ctx: "StageContext") -> StageResult:
        """Do the work, writing only under `ctx.out_dir`."""


@dataclass(frozen=True)
class UpstreamView:
    """An upstream stage as a downstream stage sees it."""

    name: str
    status: str
    """'cached', 'ran' or 'skipped'."""
    reason: str
    dir: Path | None
    artifacts: Mapping[str, str]
    metrics: Mapping[str, Any]

    @property
    def available(self) -> bool:
        return self.dir is not None

    def artifact(self, key: str) -> Path:
        """Absolute path of one of its artifacts; a clear error if it was skipped or lacks it."""
        if self.dir is None:
            raise StageFailed(self.name, f"has no output ({self.status}: {self.reason})")
        if key not in self.artifacts:
            raise StageFailed(self.name, f"has no artifact {key!r} (it has: {', '.join(self.artifacts)})")
        return self.dir / self.artifacts[key]


@dataclass
class StageContext:
    """Everything a running stage may use."""

    name: str
    capture: Capture
    config: Any
    run_config: RunConfig
    out_dir: Path
    upstream: Mapping[str, UpstreamView]
    log: logging.Logger
    log_path: Path
    declared_inputs: frozenset[str]
    terminal: TextIO = field(default_factory=lambda: sys.stderr)
    notes: list[dict[str, str]] = field(default_factory=list)
    resume_dir: Path | None = None
    """A folder (not yet created) for state that lets an interrupted run of this stage and key
    continue, e.g. training checkpoints: it survives a failure or an interruption and is removed
    when the stage's output is published. None outside the runner."""

    @property
    def threads(self) -> int:
        import os

        return self.run_config.threads or (os.cpu_count() or 1)

    def input_path(self, rel: str) -> Path:
        """Path of a capture file this stage declared in `inputs` (others would escape the cache key)."""
        if rel not in self.declared_inputs:
            raise StageFailed(self.name, f"reads {rel!r}, which its inputs() did not declare")
        return self.capture.path(rel)

    def say(self, message: str) -> None:
        """One line on the terminal (and in the log)."""
        self.log.info(message)
        print(f"  {self.name}: {message}", file=self.terminal, flush=True)

    def skip_substep(self, substep: str, reason: str) -> None:
        """Record and print that a sub-step was skipped, and why."""
        self.notes.append({"skipped": substep, "reason": reason})
        self.say(f"skipped {substep}: {reason}")

    def progress(self, iterable: Iterable, *, total: int | None = None, desc: str = "") -> Iterable:
        """A progress bar on the terminal (hidden when it is not interactive)."""
        from tqdm import tqdm

        enabled = self.run_config.progress and self.terminal.isatty()
        return tqdm(iterable, total=total, desc=f"  {self.name} {desc}".rstrip(), file=self.terminal,
                    disable=not enabled, leave=False, dynamic_ncols=True)


def check_result(stage: str, result: Any, out_dir: Path) -> StageResult:
    """Refuse results that would poison the cache: missing artifacts, paths outside, bad metrics."""
    if not isinstance(result, StageResult):
        raise StageFailed(stage, f"run() returned {type(result).__name__}, not a StageResult")
    root = out_dir.resolve()
    for key, rel in result.artifacts.items():
        target = (out_dir / rel).resolve()
        if not target.is_relative_to(root):
            raise StageFailed(stage, f"artifact {key!r} ({rel}) lies outside the stage's output folder")
        if not target.exists():
            raise StageFailed(stage, f"artifact {key!r} ({rel}) was not written")
    metrics: dict[str, float | int | None] = {}
    for key, value in result.metrics.items():
        key = key if "." in key else f"{stage}.{key}"  # metric names are STAGE.NAME (DESIGN.md)
        if value is not None and not isinstance(value, (int, float)):
            raise StageFailed(stage, f"metric {key!r} is {type(value).__name__}, not a number")
        if isinstance(value, float) and not math.isfinite(value):
            value = None  # JSON has no NaN; a missing figure is shown as missing
        metrics[key] = value
    return StageResult(artifacts=dict(result.artifacts), metrics=metrics)
