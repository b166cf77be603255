"""Runs one stage in a child process.

Why a child: native libraries (COLMAP, Open3D) write to file descriptors 1 and 2 and may crash;
in a child both go to the stage's log file, a segfault fails only that stage, and the child's
own peak memory is the stage's. The child dies with its parent (PR_SET_PDEATHSIG), so a killed
run leaves no orphan that could publish into the cache behind the next run's back.

Why spawn, not fork: a forked child inherits thread pools (OpenCV, OpenMP, torch) without their
threads; cv2.setNumThreads then hangs for good (measured), and torch is not fork-safe either.
A spawned child starts clean at the cost of one interpreter start-up with our imports (measured
0.3-0.4 s for `import pipeline.executor, pipeline.manifest, stages.sfm`).
"""

from __future__ import annotations

import ctypes
import faulthandler
import logging
import multiprocessing
import os
import resource
import signal
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import RunConfig
from .errors import StageInputError
from .manifest import Capture
from .stage import Stage, StageContext, StageResult, UpstreamView, check_result

THREAD_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")


@dataclass
class StageJob:
    stage: Stage
    capture: Capture
    config: Any
    run_config: RunConfig
    out_dir: Path
    upstream: dict[str, UpstreamView]
    log_path: Path
    declared_inputs: frozenset[str]
    header: str = ""
    resume_dir: Path | None = None


@dataclass
class StageOutcome:
    ok: bool
    result: StageResult | None = None
    notes: list[dict[str, str]] = field(default_factory=list)
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    peak_rss_mb: float = 0.0
    error: str = ""
    input_error: bool = False
    """The stage blamed the capture's content (exit code 2, not 1)."""
    traceback: str = ""


def _die_with_parent(parent_pid: int) -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


def _child_main(job: StageJob, conn, parent_pid: int) -> None:
    _die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    if job.run_config.threads > 0:
        for var in THREAD_ENV_VARS:
            os.environ[var] = str(job.run_config.threads)
    terminal = os.fdopen(os.dup(2), "w", buffering=1)
    job.log_path.parent.mkdir(parents=True, exist_ok=True)
    log_fd = os.open(job.log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(log_fd, 1)
    os.dup2(log_fd, 2)
    os.close(log_fd)
    # Python-level prints too (sys.stdout may have been replaced, e.g. by a test harness).
    sys.stdout = os.fdopen(1, "w", buffering=1, closefd=False)
    sys.stderr = os.fdopen(2, "w", buffering=1, closefd=False)
    faulthandler.enable(file=sys.stderr)  # a native crash's Python traceback goes to the log too
    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root.addHandler(handler)
    root.setLevel(job.run_config.log_level.upper())
    log = logging.getLogger(f"stage.{job.stage.name}")
    log.info(job.header)

    ctx = StageContext(name=job.stage.name, capture=job.capture, config=job.config, run_config=job.run_config,
                       out_dir=job.out_dir, upstream=job.upstream, log=log, log_path=job.log_path,
                       declared_inputs=job.declared_inputs, terminal=terminal, resume_dir=job.resume_dir)
    _reset_peak_rss()
    usage0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    try:
        result = check_result(job.stage.name, job.stage.run(ctx), job.out_dir)
        outcome = StageOutcome(ok=True, result=result, notes=ctx.notes)
    except BaseException as exc:  # noqa: BLE001 - everything is reported to the parent
        text = traceback.format_exc()
        log.error("stage failed:\n%s", text)
        message = str(exc) if isinstance(exc, StageInputError) else f"{type(exc).__name__}: {exc}"
        if isinstance(exc, KeyboardInterrupt):
            message = "interrupted"
        outcome = StageOutcome(ok=False, error=message, input_error=isinstance(exc, StageInputError),
                               traceback=text, notes=ctx.notes)
    usage1 = resource.getrusage(resource.RUSAGE_SELF)
    outcome.seconds = time.perf_counter() - t0
    outcome.cpu_seconds = (usage1.ru_utime - usage0.ru_utime) + (usage1.ru_stime - usage0.ru_stime)
    outcome.peak_rss_mb = _peak_rss_mb(usage1)
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        conn.send(outcome)
    except Exception as exc:  # noqa: BLE001 - an unpicklable result is still a failure to report
        conn.send(StageOutcome(ok=False, error=f"could not return the stage result: {exc}"))
    conn.close()


def run_stage_in_child(job: StageJob) -> StageOutcome:
    context = multiprocessing.get_context("spawn")
    receiver, sender = context.Pipe(duplex=False)
    process = context.Process(target=_child_main, args=(job, sender, os.getpid()),
                              name=f"stage-{job.stage.name}", daemon=True)
    process.start()
    sender.close()
    outcome: StageOutcome | None = None
    try:
        while outcome is None:
            if receiver.poll(0.2):
                try:
                    outcome = receiver.recv()
                except EOFError:
                    break
            elif not process.is_alive():
                if receiver.poll(0):
                    continue
                break
        process.join()
    except BaseException:
        # Interrupted while waiting: stop the child before the caller removes its temp folder.
        process.terminate()
        process.join(5)
        if process.is_alive():
            process.kill()
            process.join()
        raise
    finally:
        receiver.close()
    if outcome is None:
        code = process.exitcode
        if code is not None and code < 0:
            how = f"crashed with signal {signal.Signals(-code).name}"
        else:
            how = f"exited with code {code} without a result"
        return StageOutcome(ok=False, error=f"the stage process {how}")
    return outcome


def _reset_peak_rss() -> None:
    """Start the peak-memory count at the stage's own start: a spawned child inherits its parent's
    `ru_maxrss` across fork + exec, so without this every stage's peak would include the CLI's."""
    try:
        Path("/proc/self/clear_refs").write_text("5")  # 5: reset the peak RSS (VmHWM) to the current RSS
    except OSError:
        pass


def _peak_rss_mb(usage) -> float:
    """The stage's peak resident memory (MB): VmHWM since `_reset_peak_rss`, else `ru_maxrss`."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0  # kB
    except (OSError, ValueError, IndexError):
        pass
    return usage.ru_maxrss / 1024.0  # kilobytes on Linux

