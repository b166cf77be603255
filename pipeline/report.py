"""`pipeline report`: every stage's metrics in WORK/report/metrics.json and a readable HTML page."""

from __future__ import annotations

import html
import time
from pathlib import Path

from jinja2 import Environment, PackageLoader, select_autoescape

from . import __version__
from .fsutil import atomic_write_json, atomic_write_text
from .runner import Runner, StagePlan, read_json

METRICS_FORMAT = 1


def collect(runner: Runner, plan: list[StagePlan]) -> dict:
    """metrics.json content: flat metric names (DESIGN.md) plus each stage's state and cost."""
    metrics: dict[str, float | int | None] = {}
    stages: dict[str, dict] = {}
    last_run = read_json(runner.store.root / "last_run.json") or {}
    for item in plan:
        entry: dict = {"status": {"run": "stale"}.get(item.action, item.action), "reason": item.reason,
                       "key": None, "seconds": None, "cpu_seconds": None, "peak_rss_mb": None, "log": None,
                       "notes": [], "config": {}, "metrics": {}}
        last = last_run.get("stages", {}).get(item.name, {})
        if item.action == "run" and last.get("status") == "failed" and last.get("key") == item.key:
            entry.update(status="failed", reason=last.get("error", ""), log=last.get("log"))
        record = item.record
        if record is not None:
            entry.update(key=item.key, seconds=record.get("seconds"), cpu_seconds=record.get("cpu_seconds"),
                         peak_rss_mb=record.get("peak_rss_mb"), finished_at=record.get("finished_at"),
                         notes=record.get("notes", []), config=record.get("config", {}),
                         metrics=record.get("metrics", {}))
            if item.action != "skipped":
                metrics.update(record.get("metrics", {}))
                metrics[f"timings.{item.name}_s"] = record.get("seconds")
        stages[item.name] = entry
    return {"format": METRICS_FORMAT, "pipeline_version": __version__, "generated_at": time.time(),
            "capture": {"name": runner.capture.manifest.name, "dir": str(runner.capture.root.resolve())},
            "metrics": dict(sorted(metrics.items())), "stages": stages}


def write_report(runner: Runner, plan: list[StagePlan]) -> tuple[Path, Path]:
    data = collect(runner, plan)
    out = runner.store.report_dir
    metrics_path = out / "metrics.json"
    html_path = out / "index.html"
    atomic_write_json(metrics_path, data)
    env = Environment(loader=PackageLoader("pipeline", "templates"), autoescape=select_autoescape(["html"]))
    page = env.get_template("report.html.j2").render(
        data=data, generated=time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(data["generated_at"])),
        escape=html.escape)
    atomic_write_text(html_path, page)
    return metrics_path, html_path
