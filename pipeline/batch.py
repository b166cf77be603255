"""Several captures in one `pipeline run`: the capture list, the two executors, the summary table.

Each capture keeps its own work dir (CAPTURE/.pipeline, or WORK_ROOT/LABEL with --work-root), its
own lock and its own cache, exactly as if it were run alone, so results and cache keys do not
depend on the executor or on which other captures were in the batch. A capture that cannot be
read, whose work dir is busy, or whose stage fails, fails alone: the others go on, and the
summary names its one-line error and log.

Exit code: 0 when every capture succeeded; 2 when every capture failed on bad input (manifest,
a corrupt file, a busy work dir, --only with stale upstream) or on a usage error; 1 otherwise
when any capture failed.
"""

from __future__ import annotations

import math
import re
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import yaml

from .errors import InputError, PipelineError, UsageError
from .runner import Console, Runner, RunSummary, StagePlan, default_work_dir

HEADLINE_METRICS = ("ingest.mask_iou_mean", "calibrate.reproj_rms_px", "calibrate.focal_rel_err", "sfm.registered",
                    "sfm.rot_err_deg_median", "mesh.chamfer_rel", "mesh.fscore", "normals.mae_deg", "nerf.psnr",
                    "nerf.ssim", "render.fps")
"""Shown in the summary table when a capture has them (all of them stay in metrics.json)."""


class BatchFailed(PipelineError):
    """Some captures of a multi-capture run failed (exit 1, or 2 when every one had bad input)."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = exit_code


def read_catalogue(path: Path) -> list[Path]:
    """Capture paths from a catalogue: YAML (`.yaml`/`.yml`: a list, or `{captures: [...]}`, of paths or
    `{path: ...}`) or text (one path a line, `#` comments). Relative paths are relative to the file."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise UsageError(f"--catalogue {path}: cannot read it ({exc.strerror or exc})") from None
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise UsageError(f"--catalogue {path}: not valid YAML ({' '.join(str(exc).split())})") from None
        if isinstance(data, dict):
            data = data.get("captures")
        if not isinstance(data, list):
            raise UsageError(f"--catalogue {path}: expected a list of capture paths (or captures: [...])")
        items = []
        for i, entry in enumerate(data):
            value = entry.get("path") if isinstance(entry, dict) else entry
            if not isinstance(value, str) or not value.strip():
                raise UsageError(f"--catalogue {path}: entry {i} is not a capture path (a string or {{path: ...}})")
            items.append(value.strip())
    else:
        items = [line.split("#", 1)[0].strip() for line in text.splitlines()]
        items = [item for item in items if item]
    if not items:
        raise UsageError(f"--catalogue {path}: lists no captures")
    return [(path.parent / item) if not Path(item).is_absolute() else Path(item) for item in items]


def capture_labels(dirs: list[Path]) -> list[str]:
    """Short unique names: the folder name, with parent folders added where names collide."""
    parts = [d.resolve().parts for d in dirs]
    depth = {i: 1 for i in range(len(dirs))}
    while True:
        labels = ["/".join(p[-depth[i]:]) for i, p in enumerate(parts)]
        clashes = {i for i, label in enumerate(labels) if labels.count(label) > 1 and depth[i] < len(parts[i])}
        if not clashes:
            return labels
        for i in clashes:
            depth[i] += 1


@dataclass
class CaptureRun:
    """One capture's outcome in a multi-capture run."""

    label: str
    capture_dir: Path
    work_dir: Path | None = None
    runner: Runner | None = None
    options: dict | None = None
    plan: list[StagePlan] | None = None
    summary: RunSummary | None = None
    error: str | None = None
    """Why it failed: a one-line message (bad input, or the first failed stage with its log)."""
    input_error: bool = False
    metrics: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def status(self) -> str:
        if self.error is None:
            return "ok"
        return "bad input" if self.input_error else "failed"

    def fail_from_summary(self) -> None:
        if self.summary is None or not self.summary.failed:
            return
        name = self.summary.failed[0]
        report = self.summary.stages[name]
        self.error = f"stage {name}: {report.error} (log: {report.log})"
        self.input_error = all(self.summary.stages[n].input_error for n in self.summary.failed)

    def to_json(self) -> dict:
        out: dict[str, Any] = {"capture": str(self.capture_dir), "work": str(self.work_dir) if self.work_dir else None,
                               "status": self.status, "seconds": round(self.seconds, 3)}
        if self.error:
            out["error"] = self.error
        out["stages"] = self.summary.to_json()["stages"] if self.summary else {}
        out["metrics"] = self.metrics
        return out


Loader = Callable[[Path, Path | None, Console], tuple[Runner, dict]]


def prepare(capture_dirs: list[Path], work_dir: Path | None, work_root: Path | None, load: Loader,
            console: Console) -> list[CaptureRun]:
    """A CaptureRun per capture, with its runner loaded, or with the one-line reason it cannot be."""
    if not capture_dirs:
        raise UsageError("run: give at least one CAPTURE or --catalogue FILE")
    resolved = [d.resolve() for d in capture_dirs]
    seen: set[Path] = set()
    for d, r in zip(capture_dirs, resolved):
        if r in seen:
            raise UsageError(f"run: capture {d} is listed twice")
        seen.add(r)
    if work_dir is not None and len(capture_dirs) > 1:
        raise UsageError("--work names one work dir, but several captures were given; use --work-root DIR "
                         "(one sub-folder per capture) or leave both out (each CAPTURE/.pipeline)")
    if work_dir is not None and work_root is not None:
        raise UsageError("--work and --work-root cannot be combined")
    runs = []
    for label, d in zip(capture_labels(capture_dirs), capture_dirs):
        work = work_dir or (work_root / re.sub(r"[^A-Za-z0-9._-]+", "__", label) if work_root else
                            default_work_dir(d))
        run = CaptureRun(label, d, work)
        try:
            run.runner, run.options = load(d, work, console)
        except InputError as exc:
            run.error, run.input_error = str(exc), True
        runs.append(run)
    return runs


def run_local(runs: list[CaptureRun], only, from_stage, force, wait_s: float, console: Console) -> None:
    """One capture after another, each exactly as a single-capture run (own lock, own progress)."""
    live = [r for r in runs if r.runner is not None]
    totals = []
    for run in live:  # the step count across captures, for the progress lines
        try:
            totals.append(len(run.runner.registry.order()))
        except PipelineError:
            totals.append(0)
    grand = sum(totals)
    offset = 0
    for run, count in zip(live, totals):
        base = offset
        run.runner.step_label = (lambda index, total, name, base=base, label=run.label:
                                 f"[{base + index}/{grand}] {label} {name}")
        run.runner.console = console
        console.line(f"{run.label}: {run.capture_dir} (work dir {run.runner.store.root})")
        started = time.perf_counter()
        try:
            run.summary = run.runner.run(only, from_stage, force, wait_s=wait_s)
            run.fail_from_summary()
        except InputError as exc:
            run.error, run.input_error = str(exc), True
            console.line(f"{run.label}: {exc}")
        run.seconds = time.perf_counter() - started
        offset += count


def run_ray(runs: list[CaptureRun], only, from_stage, force, wait_s: float, console: Console,
            address: str | None, num_cpus: int | None) -> None:
    """Every capture planned and run as Ray tasks at once; each capture's lock is held by this driver."""
    from . import ray_executor
    from .lock import work_dir_lock

    ray_executor.import_ray()  # a clear usage error before anything is locked
    with ExitStack() as locks, ray_executor.ray_session(address, num_cpus) as ray:
        console.line(ray_executor.describe_cluster(ray))
        jobs = []
        for run in runs:
            if run.runner is None:
                continue
            runner = run.runner
            try:
                locks.enter_context(work_dir_lock(runner.store.lock_path, wait_s,
                                                  on_wait=lambda text, label=run.label: console.line(f"{label}: {text}")))
            except InputError as exc:
                run.error, run.input_error = str(exc), True
                console.line(f"{run.label}: {exc}")
                continue
            for leftover in runner.store.clean_temp():
                console.line(f"{run.label}: removed the unfinished output of an interrupted run: {leftover.name}")
            jobs.append((run, ray_executor.RayJob(run.label, runner)))
        started = time.perf_counter()
        ray_executor.run_jobs(ray, [job for _, job in jobs], console.line, only, from_stage, force)
        wall = time.perf_counter() - started
        for run, job in jobs:
            run.seconds = wall
            if job.error is not None:
                run.error, run.input_error = job.error, job.input_error
                continue
            run.plan = ray_executor.final_plan(job)
            run.summary = run.runner.finish(job.reports)
            run.fail_from_summary()


def write_reports(runs: list[CaptureRun]) -> None:
    from .report import write_report

    for run in runs:
        if run.runner is None or run.summary is None:
            continue
        try:  # after a Ray run, its final plan (no second pass over every stage folder)
            metrics_path, _ = write_report(run.runner, run.plan if run.plan is not None else run.runner.plan())
            data = _read_metrics(metrics_path)
        except PipelineError as exc:  # e.g. the manifest changed under us; the run itself is reported
            run.metrics = {}
            if run.error is None:
                run.error, run.input_error = f"report: {exc}", isinstance(exc, InputError)
            continue
        run.metrics = data


def _read_metrics(path: Path) -> dict:
    import json

    return json.loads(path.read_text()).get("metrics", {})


def _fmt(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        if value != 0 and (abs(value) < 0.01 or abs(value) >= 1e5):
            return f"{value:.3g}"
        return f"{value:.4g}"
    return str(value)


def summary_table(runs: list[CaptureRun], stage_names: list[str]) -> str:
    """Per capture: status, seconds per stage ((x): cached, -: skipped, FAIL), total, headline metrics."""
    header = ["capture", "status", *stage_names, "total s", "headline metrics"]
    rows = []
    for run in runs:
        cells = [run.label, run.status]
        total = 0.0
        stages = run.summary.stages if run.summary else {}
        for name in stage_names:
            report = stages.get(name)
            if report is None:
                cells.append("")
            elif report.status == "ran":
                cells.append(f"{report.seconds:.2f}")
                total += report.seconds
            elif report.status == "cached":
                cells.append(f"({report.seconds:.2f})")
            elif report.status == "failed":
                cells.append("FAIL")
            else:
                cells.append("-")
        cells.append(f"{total:.2f}" if run.summary else "")
        shown = [f"{k}={_fmt(run.metrics[k])}" for k in HEADLINE_METRICS if run.metrics.get(k) is not None]
        cells.append(" ".join(shown))
        rows.append(cells)
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header) - 1)]
    lines = []
    for r in [header, *rows]:
        lines.append("  ".join(str(c).ljust(w) for c, w in zip(r, widths)) + "  " + r[-1])
    lines = [line.rstrip() for line in lines]
    lines.append("seconds per stage that ran; (x): cached (ran in x s before); -: skipped; FAIL: failed")
    failures = [run for run in runs if run.error]
    if failures:
        lines.append("failures:")
        lines.extend(f"  {run.label} ({run.capture_dir}): {run.error}" for run in failures)
    return "\n".join(lines)


def exit_status(runs: list[CaptureRun]) -> BatchFailed | None:
    failed = [r for r in runs if r.error]
    if not failed:
        return None
    names = ", ".join(r.label for r in failed)
    message = f"{len(failed)} of {len(runs)} captures failed ({names}); see the summary above"
    code = 2 if len(failed) == len(runs) and all(r.input_error for r in failed) else 1
    return BatchFailed(message, code)


def stage_names_of(runs: list[CaptureRun]) -> list[str]:
    for run in runs:
        if run.runner is not None:
            try:
                return run.runner.registry.order()
            except PipelineError:
                break
    return []

