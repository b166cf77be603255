"""`pipeline report`: every stage's metrics in WORK/report/metrics.json and a self-contained HTML
page (figures embedded as base64 PNG).

The page has: a summary of every metric of DESIGN.md judged against the targets that stages
declare (a stage with a `metric_targets(config)` method, e.g. `evaluate`, whose targets are
runtime settings: `--set evaluate.nerf_psnr_min=28`); the sections a stage publishes as its
`sections` artifact (`evaluate`: figures per stage); the stage table with times and memory; what
was skipped and why; all metrics; the configuration. `pipeline/` knows stages only through the
registry and their artifacts."""

from __future__ import annotations

import base64
import html
import json
import math
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from jinja2 import Environment, PackageLoader, select_autoescape

from . import __version__
from .fsutil import atomic_write_json, atomic_write_text
from .runner import Runner, StagePlan, read_json

METRICS_FORMAT = 1

DESIGN_METRICS = (
    "calibrate.reproj_rms_px", "calibrate.focal_rel_err", "sfm.registered", "sfm.images", "sfm.rot_err_deg_median",
    "sfm.center_err_rel_median", "mesh.chamfer_rel", "mesh.fscore", "normals.mae_deg", "normals.median_deg",
    "normals.pct_below_11_25", "nerf.psnr", "nerf.ssim", "nerf.lpips", "nerf.relight_psnr", "render.fps",
    "render.latency_ms_p50", "render.latency_ms_p95", "render.peak_mem_mb",
)
"""The metric names DESIGN.md lists (plus `timings.STAGE_s` for every stage)."""

SECTIONS_ARTIFACT = "sections"
"""A stage artifact (JSON) with report sections: {"ground_truth": bool, "sections": [...]}."""


def judge(metrics: dict[str, Any], targets: Iterable[dict]) -> list[dict]:
    """Each target {"metric", "op" ('<=', '>=', '=='), "value" (a number, or {"metric": NAME}),
    "source"} against `metrics`: the target row with `value`, `target` (the resolved threshold)
    and `status` 'pass', 'fail' or 'missing' (the metric, or the metric it compares with, is absent
    or not a finite number)."""
    rows = []
    for t in targets:
        value = metrics.get(t["metric"])
        target = t["value"]
        if isinstance(target, dict):
            target = metrics.get(target["metric"])
        ok_value = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        ok_target = isinstance(target, (int, float)) and math.isfinite(target)
        if not (ok_value and ok_target):
            status = "missing"
        elif t["op"] == "<=":
            status = "pass" if value <= target else "fail"
        elif t["op"] == ">=":
            status = "pass" if value >= target else "fail"
        elif t["op"] == "==":
            status = "pass" if value == target else "fail"
        else:
            raise ValueError(f"unknown comparison {t['op']!r} in the target of {t['metric']}")
        rows.append({**t, "value": value if ok_value else None, "target": target, "status": status})
    return rows


def _targets(runner: Runner) -> list[dict]:
    out = []
    for name in runner.registry.order():
        stage = runner.registry.stages[name]
        declare = getattr(stage, "metric_targets", None)
        if callable(declare):
            out += declare(runner.config[name])
    return out


def _missing_reason(metric: str, stages: dict, ground_truth: bool | None) -> str:
    stage = metric.split(".", 1)[0]
    entry = stages.get(stage)
    if entry is None:
        return f"stage {stage} is not installed"
    if entry["status"] in ("skipped", "failed", "stale"):
        return f"{stage} {entry['status']}: {entry['reason']}"
    if ground_truth is False:
        return f"not reported by {stage}: the capture has no ground truth"
    return f"not reported by {stage}"


def summary(metrics: dict, stages: dict, targets: list[dict], ground_truth: bool | None) -> list[dict]:
    """Every DESIGN.md metric and every target: value, target, pass/fail, and why a value is missing."""
    judged = {row["metric"]: row for row in judge(metrics, targets)}
    rows = []
    timings = [f"timings.{name}_s" for name in stages]
    for name in list(DESIGN_METRICS) + [m for m in judged if m not in DESIGN_METRICS] + timings:
        row = judged.get(name) or {"metric": name, "op": None, "target": None, "source": None,
                                   "value": metrics.get(name), "status": "no target"}
        if row["value"] is None:
            row = {**row, "why": _missing_reason(name, stages, ground_truth)}
        rows.append(row)
    return rows


def collect(runner: Runner, plan: list[StagePlan]) -> dict:
    """metrics.json content: flat metric names (DESIGN.md) plus each stage's state and cost, and the
    summary of targets."""
    metrics: dict[str, float | int | None] = {}
    stages: dict[str, dict] = {}
    last_run = read_json(runner.store.root / "last_run.json") or {}
    for item in plan:
        entry: dict = {"status": {"run": "stale"}.get(item.action, item.action), "reason": item.reason,
                       "key": None, "seconds": None, "cpu_seconds": None, "peak_rss_mb": None, "log": None,
                       "notes": [], "config": {}, "metrics": {}, "dir": None, "artifacts": {}}
        last = last_run.get("stages", {}).get(item.name, {})
        if item.action == "run" and last.get("status") == "failed" and last.get("key") == item.key:
            entry.update(status="failed", reason=last.get("error", ""), log=last.get("log"))
        record = item.record
        if record is not None:
            entry.update(key=item.key, seconds=record.get("seconds"), cpu_seconds=record.get("cpu_seconds"),
                         peak_rss_mb=record.get("peak_rss_mb"), finished_at=record.get("finished_at"),
                         notes=record.get("notes", []), config=record.get("config", {}),
                         metrics=record.get("metrics", {}), log=record.get("log"),
                         dir=str(runner.store.stage_dir(item.name, item.key)), artifacts=record.get("artifacts", {}))
            if item.action != "skipped":
                metrics.update(record.get("metrics", {}))
                metrics[f"timings.{item.name}_s"] = record.get("seconds")
        stages[item.name] = entry
    gt = runner.capture.manifest.ground_truth
    ground_truth = bool(gt) and runner.capture.path(gt).is_dir()
    metrics = dict(sorted(metrics.items()))
    return {"format": METRICS_FORMAT, "pipeline_version": __version__, "generated_at": time.time(),
            "capture": {"name": runner.capture.manifest.name, "dir": str(runner.capture.root.resolve()),
                        "ground_truth": ground_truth},
            "metrics": metrics, "stages": stages,
            "summary": summary(metrics, stages, _targets(runner), ground_truth)}


def _embed(path: Path) -> str | None:
    try:
        return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")
    except OSError:
        return None


def published_sections(data: dict) -> list[dict]:
    """The sections of every stage that published a `sections` artifact, figures embedded."""
    out = []
    for name, entry in data["stages"].items():
        rel = entry.get("artifacts", {}).get(SECTIONS_ARTIFACT)
        if not rel or not entry.get("dir") or entry["status"] not in ("cached", "ran"):
            continue
        folder = Path(entry["dir"])
        doc = read_json(folder / rel) or {}
        for sec in doc.get("sections", []):
            sec = dict(sec, published_by=name)
            sec["figures"] = [dict(f, src=_embed(folder / f["file"])) for f in sec.get("figures", [])]
            out.append(sec)
    return out


def _fmt(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def write_report(runner: Runner, plan: list[StagePlan]) -> tuple[Path, Path]:
    data = collect(runner, plan)
    out = runner.store.report_dir
    metrics_path = out / "metrics.json"
    html_path = out / "index.html"
    atomic_write_json(metrics_path, data)
    sections = published_sections(data)
    publisher = next((n for n, e in data["stages"].items() if e.get("artifacts", {}).get(SECTIONS_ARTIFACT)), None)
    candidates = [n for n, s in runner.registry.stages.items()
                  if callable(getattr(s, "metric_targets", None))]
    env = Environment(loader=PackageLoader("pipeline", "templates"), autoescape=select_autoescape(["html"]))
    env.filters["fmt"] = _fmt
    page = env.get_template("report.html.j2").render(
        data=data, sections=sections, publisher=publisher or (candidates[0] if candidates else None),
        generated=time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(data["generated_at"])),
        escape=html.escape, counts={s: sum(r["status"] == s for r in data["summary"])
                                    for s in ("pass", "fail", "missing")},
        reference=any(r.get("reference") for r in data["summary"]),
        config_json=json.dumps)
    atomic_write_text(html_path, page)
    return metrics_path, html_path
