"""The Ray executor: every (capture, stage) that must run becomes one Ray task.

The task graph is Ray's, not ours: a stage's task takes its upstream stages' tasks (of the same
capture) as arguments, so Ray starts it when they are done and different captures' stages
overlap on whatever the cluster has free. Each task declares the stage's `resources`
(`num_cpus`, and `num_gpus` only when the cluster has GPUs) and runs the very same
`runner.execute_stage` as the local executor: a spawned child with its log at
WORK/logs/NAME/KEY16.log, its peak memory and timings, then the atomic rename into
WORK/stages/NAME/KEY16/. Work dirs must therefore sit on storage every node sees at the same path.

Planning (cache keys, what is cached) and the work-dir locks stay on the driver, so a capture's
lock is held for as long as any of its tasks can write. A stage that fails returns its error like
the local executor does; a task that dies (worker crash, lost node, an exception outside the
stage) raises on the driver, where its message, the stage's log path and the traceback are kept.
Tasks are not retried: a failure is reported, never papered over.

Ray is an optional extra (`pip install 'garment-pipeline[ray]'`); only this module imports it.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import sys
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

from .errors import InputError, UsageError
from .runner import Console, Runner, StagePlan, StageReport, StageTask, execute_stage
from .stage import UpstreamView

RAY_EXTRA_HINT = "pip install 'garment-pipeline[ray]' (or ray==2.61.0)"


def import_ray():
    try:
        import ray
    except ImportError:
        raise UsageError(f"--executor ray needs Ray, which is not installed; {RAY_EXTRA_HINT}") from None
    return ray


@dataclass
class RayJob:
    """One capture's part of the graph: its runner (its lock held by the driver) and its plan."""

    label: str
    runner: Runner
    plan: list[StagePlan] | None = None
    """Made by a planning task on the cluster."""
    reports: dict[str, StageReport] = field(default_factory=dict)
    records: dict[str, dict] = field(default_factory=dict)
    """Cache records of the stages that ran."""
    error: str | None = None
    input_error: bool = False
    broken: dict[str, str] = field(default_factory=dict)
    """Stage -> the failed stage it is or depends on."""


@dataclass
class _Result:
    """What a stage task returns to the driver and to its downstream tasks."""

    name: str
    report: StageReport
    view: UpstreamView
    broken: str | None = None
    """The failed stage this one is (or depends on), if any."""
    node: str = ""
    record: dict | None = None


@contextmanager
def _no_main_path() -> Iterator[None]:
    """Spawned stage children re-import the parent's __main__; in a Ray worker that is Ray's worker
    script (which imports all of Ray, about a second). Hide its path while a stage runs."""
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    spec = getattr(main, "__spec__", None)
    if main is None or (path is None and spec is None):
        yield
        return
    if path is not None:
        del main.__file__
    main.__spec__ = None
    try:
        yield
    finally:
        if path is not None:
            main.__file__ = path
        main.__spec__ = spec


def _assigned_cpus() -> int | None:
    """The CPUs Ray gave the running task (None outside a Ray worker)."""
    if "ray" not in sys.modules:
        return None
    ray = sys.modules["ray"]
    try:
        if not ray.is_initialized():
            return None
        cpus = ray.get_runtime_context().get_assigned_resources().get("CPU")
    except Exception:  # noqa: BLE001 - e.g. called on the driver: no allocation to follow
        return None
    return max(1, math.ceil(cpus)) if cpus else None


def run_stage_task(task: StageTask, dynamic: tuple[str, ...], *upstream: _Result) -> _Result:
    """The body of a Ray task (also callable directly): skip when an upstream failed, else run."""
    import socket

    node = socket.gethostname()
    views = dict(task.upstream)
    for result in upstream:
        if result.broken:
            reason = f"upstream {result.broken} failed"
            return _Result(task.name, StageReport("skipped", reason),
                           UpstreamView(task.name, "skipped", reason, None, {}, {}), broken=result.broken, node=node)
        views[result.name] = result.view
    missing = set(dynamic) - {r.name for r in upstream}
    if missing:  # a bug in the graph, never silently run without an input
        raise RuntimeError(f"stage {task.name}: upstream results missing for {sorted(missing)}")
    run_config = task.run_config
    cpus = _assigned_cpus()
    if run_config.threads == 0 and cpus:  # use what the task was given, not the whole node
        run_config = dataclasses.replace(run_config, threads=cpus)
    task = dataclasses.replace(task, upstream=views, run_config=run_config)
    with _no_main_path():
        report, record = execute_stage(task)
    if record is None:
        return _Result(task.name, report, UpstreamView(task.name, "failed", report.error or "", None, {}, {}),
                       broken=task.name, node=node)
    from .cache import WorkStore

    store = WorkStore(task.work_dir)
    view = UpstreamView(task.name, "ran", "", store.stage_dir(task.name, task.key), record.get("artifacts", {}),
                        record.get("metrics", {}))
    return _Result(task.name, report, view, node=node, record=record)


def stage_resources(resources: dict[str, float], cluster: dict[str, float], max_node_cpus: float) -> dict[str, float]:
    """Ray options for a stage's declared resources: GPUs only where the cluster has any, and never
    more CPUs than the largest node has (a task no node can hold would wait for ever)."""
    cpus = float(resources.get("cpu", 1))
    if max_node_cpus > 0:
        cpus = min(cpus, max_node_cpus)
    gpus = float(resources.get("gpu", 0)) if cluster.get("GPU", 0) > 0 else 0.0
    return {"num_cpus": cpus, "num_gpus": gpus}


@contextmanager
def _quiet_raylet(ray) -> Iterator[None]:
    """The driver prints the raylet's error messages (e.g. "A worker died ...") on stdout even with
    log_to_driver=False, which would break --json; each is reported as the failed stage's error instead."""
    module = getattr(getattr(ray, "_private", None), "worker", None)
    if module is None or not hasattr(module, "_worker_logs_enabled"):
        yield
        return
    saved = module._worker_logs_enabled
    module._worker_logs_enabled = False
    try:
        yield
    finally:
        module._worker_logs_enabled = saved


@contextmanager
def ray_session(address: str | None, num_cpus: int | None = None) -> Iterator[Any]:
    """Connect to `address` (an existing cluster), or start a local instance that ends with the run.
    Ray's own output stays in its log files (no dashboard, no worker logs on the terminal)."""
    ray = import_ray()
    if ray.is_initialized():  # an embedding program (or a test) already connected
        with _quiet_raylet(ray):
            yield ray
        return
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                              "logging_level": logging.WARNING, "configure_logging": True}
    target = address or os.environ.get("RAY_ADDRESS")
    if target:
        kwargs["address"] = target
    else:
        kwargs.update(address="local", num_cpus=num_cpus or os.cpu_count() or 1)
    try:
        ray.init(**kwargs)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        where = f"the Ray cluster at {target}" if target else "a local Ray instance"
        raise UsageError(f"--executor ray: cannot start or reach {where}: {' '.join(str(exc).split())}") from None
    try:
        with _quiet_raylet(ray):
            yield ray
    finally:
        ray.shutdown()


def plan_capture(capture, config, registry, work_dir, only, from_stage, force) -> list[StagePlan]:
    """A capture's plan, as a Ray task: hashing its files and checking its cached folders is the
    costly part of planning (seconds per GB), so it runs on the cluster, one capture per task,
    not on the driver one after another. The driver holds the capture's lock meanwhile."""
    runner = Runner(capture, config, registry, work_dir, Console(quiet=True))
    return runner.plan(only, from_stage, force)


def run_jobs(ray, jobs: list[RayJob], on_line: Callable[[str], None], only=None, from_stage=None,
             force=None) -> None:
    """Plan every job on the cluster, submit its stages as Ray tasks as soon as its plan is back,
    wait for all of them; fill each job's `plan`, `reports`, `records` (or `error`)."""
    cluster = ray.cluster_resources()
    max_node_cpus = max((n.get("Resources", {}).get("CPU", 0) for n in ray.nodes() if n.get("Alive")), default=0)
    stage_remote = ray.remote(max_retries=0)(run_stage_task)
    plan_remote = ray.remote(max_retries=0, num_cpus=1)(plan_capture)
    total = sum(len(job.runner.registry.order()) for job in jobs)
    done = 0
    pending: list = []
    owner: dict = {}  # ref -> (job, plan item or None for the planning task)

    def say(job: RayJob, name: str, text: str) -> None:
        on_line(f"[{done}/{total}] {job.label} {name}: {text}")

    def submit(job: RayJob) -> None:
        nonlocal done
        runner = job.runner
        refs: dict[str, Any] = {}
        static: dict[str, UpstreamView] = {}
        for item in job.plan:
            stage = runner.registry.stages[item.name]
            if item.action == "skipped":
                done += 1
                job.reports[item.name] = StageReport("skipped", item.reason)
                say(job, item.name, f"skipped ({item.reason})")
                cached = item.record  # outside --only but up to date: downstream can still read it
                static[item.name] = (runner.view(item.name, "cached", item.key, cached) if cached else
                                     UpstreamView(item.name, "skipped", item.reason, None, {}, {}))
                continue
            if item.action == "cached":
                done += 1
                record = item.record
                job.reports[item.name] = StageReport("cached", "up to date", record.get("seconds", 0.0), item.key,
                                                     str(runner.store.stage_dir(item.name, item.key)), record.get("log"))
                say(job, item.name, f"cached (ran in {record.get('seconds', 0.0):.2f} s)")
                static[item.name] = runner.view(item.name, "cached", item.key, record)
                continue
            dynamic = tuple(up for up in stage.upstream if up in refs)
            task = runner.stage_task(item, {up: static[up] for up in stage.upstream if up in static})
            options = stage_resources(getattr(stage, "resources", {"cpu": 1}), cluster, max_node_cpus)
            ref = stage_remote.options(name=f"{job.label}:{item.name}", **options).remote(
                task, dynamic, *(refs[up] for up in dynamic))
            refs[item.name] = ref
            pending.append(ref)
            owner[ref] = (job, item)

    for job in jobs:
        r = job.runner
        ref = plan_remote.options(name=f"{job.label}:plan").remote(r.capture, r.config, r.registry, r.store.root,
                                                                    only, from_stage, force)
        pending.append(ref)
        owner[ref] = (job, None)
    try:
        while pending:
            ready, _ = ray.wait(pending, num_returns=1)
            for ref in ready:
                pending.remove(ref)
                job, item = owner.pop(ref)
                if item is None:
                    try:
                        job.plan = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        job.error, job.input_error = _planning_error(ray, exc)
                        done += len(job.runner.registry.order())
                        on_line(f"[{done}/{total}] {job.label}: {job.error}")
                        continue
                    submit(job)
                    continue
                done += 1
                report = _collect(ray, ref, job, item)
                job.reports[item.name] = report
                if report.status == "ran":
                    say(job, item.name, f"ran in {report.seconds:.2f} s")
                elif report.status == "failed":
                    say(job, item.name, f"FAILED: {report.error} (log: {report.log})")
                else:
                    say(job, item.name, f"skipped ({report.reason})")
    except BaseException:
        # Interrupted: stop what is still running (its stage child dies with the worker) before the
        # caller releases the locks; unfinished folders stay in WORK/tmp for the next run to remove.
        for ref in pending:
            try:
                ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001, S110 - best effort while unwinding
                pass
        raise
    for job in jobs:  # keep the plan's order
        if job.plan is not None:
            job.reports = {item.name: job.reports[item.name] for item in job.plan}


def _planning_error(ray, exc) -> tuple[str, bool]:
    cause = getattr(exc, "cause", None) if isinstance(exc, ray.exceptions.RayTaskError) else None
    if isinstance(cause, InputError):  # e.g. --only with a stale upstream: bad input, one line
        return str(cause), True
    if cause is not None:
        return f"planning failed: worker error: {type(cause).__name__}: {' '.join(str(cause).split())}", False
    lines = str(exc).strip().splitlines()
    return f"planning failed: worker error: {type(exc).__name__}: {lines[0] if lines else ''}", False


def final_plan(job: RayJob) -> list[StagePlan]:
    """The plan as it stands after the run (what ran is now cached), for the report, without
    re-reading every stage folder on the driver."""
    out = []
    for item in job.plan or []:
        record = job.records.get(item.name)
        out.append(dataclasses.replace(item, action="cached", reason="up to date", record=record,
                                       stale_reasons=[]) if record is not None else item)
    return out


def _collect(ray, ref, job: RayJob, item: StagePlan) -> StageReport:
    log = str(job.runner.store.log_path(item.name, item.key))
    try:
        result: _Result = ray.get(ref)
    except ray.exceptions.RayError as exc:
        stage = job.runner.registry.stages[item.name]
        failed_up = [job.broken[up] for up in stage.upstream if up in job.broken]
        if failed_up:  # Ray handed the upstream task's error on: this stage never ran
            job.broken[item.name] = failed_up[0]
            return StageReport("skipped", f"upstream {failed_up[0]} failed")
        job.broken[item.name] = item.name
        if isinstance(exc, ray.exceptions.RayTaskError) and getattr(exc, "cause", None) is not None:
            message = f"{type(exc.cause).__name__}: {exc.cause}"  # raised outside the stage (publish, I/O)
        else:  # the worker crashed, its node died, the task was cancelled or its result lost
            lines = str(exc).strip().splitlines()
            message = f"{type(exc).__name__}: {lines[0] if lines else ''}"
        message = f"worker error: {' '.join(message.split())}"
        return StageReport("failed", message, 0.0, item.key, None, log, message, False, str(exc))
    if result.broken:
        job.broken[item.name] = result.broken
    if result.record is not None:
        job.records[item.name] = result.record
    return result.report


def describe_cluster(ray) -> str:
    res = ray.cluster_resources()
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    gpus = res.get("GPU", 0)
    return (f"Ray {ray.__version__}: {len(nodes)} node{'s' if len(nodes) != 1 else ''}, "
            f"{res.get('CPU', 0):g} CPUs, {gpus:g} GPUs" + ("" if gpus else " (GPU stages run on CPUs)"))

