"""`pipeline bench`: time against error for named settings of every stage, and how time grows
with the size of the capture.

Every setting runs through the real CLI runner (`pipeline run --only STAGE+upstream --set ...`)
in one work dir per capture size, so upstream stages are shared through the cache: sweeping the
mesh settings runs ingest, calibrate and sfm once. Each point's wall time, CPU time and peak
memory come from the stage's `_record.json` (the run that produced the folder: a cached point
shows the time it took when it ran) and its error from the stage's metrics. Outputs in OUT:
`bench.json`, `bench_pareto.png` (time against error per stage, Pareto front marked) and
`bench_scaling.png` (each stage's time against the capture's size, with the fitted exponent).

Scaling: the sizes (tiny/small/full) change cameras, lights and pixels together, so their effects
cannot be separated; the fit is t = c · N^α with N = cameras × lights × pixels per image (the
capture's linear size in samples), by least squares on log t over the sizes run (two or more).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .errors import UsageError
from .fsutil import atomic_write_json

BENCH_FORMAT = 1
BASE_PRESET = "fast"


@dataclass(frozen=True)
class Setting:
    """One named setting of one stage: a preset and `--set` overrides (over BASE_PRESET)."""

    stage: str
    name: str
    overrides: tuple[str, ...] = ()
    preset: str = BASE_PRESET
    peer: bool = False
    """A peer run through our own stage (its point is a peer's, compared with the stage's first
    setting): the baseline's model inside our trainer, e.g. a radiance field without lighting."""


@dataclass(frozen=True)
class ErrorMetric:
    metric: str
    higher_is_better: bool = False
    label: str = ""
    complete: tuple[str, str] | None = None
    """Two metrics that must be equal for the value to count (e.g. registered = images): a point
    that fails is kept with `incomplete` set but is never on the Pareto front."""


ERRORS: dict[str, ErrorMetric] = {
    "ingest": ErrorMetric("ingest.mask_iou_mean", True, "mask IoU (mean)"),
    "calibrate": ErrorMetric("calibrate.focal_rel_err", False, "focal error (worst camera)"),
    "sfm": ErrorMetric("sfm.rot_err_deg_median", False, "rotation error, median (°)",
                       ("sfm.registered", "sfm.images")),
    "mesh": ErrorMetric("mesh.chamfer_rel", False, "Chamfer (fraction of diagonal)"),
    "normals": ErrorMetric("normals.mae_deg", False, "fused normals MAE (°)"),
    "nerf": ErrorMetric("nerf.psnr", True, "test PSNR (dB)"),
    "render": ErrorMetric("render.psnr", True, "test PSNR (dB) of the model"),
}
"""The error metric of each stage in the time-against-error plots."""

# nerf and render settings train on the fast preset with few steps: a bench point, not a result.
NERF_BASE = ("nerf.steps=100", "nerf.samples=2")
RENDER_BASE = NERF_BASE + ("render.distill_steps=150", "render.bench_seconds=2", "render.full_frames=5")

SETTINGS: tuple[Setting, ...] = (
    Setting("ingest", "default"),
    Setting("calibrate", "default"),
    Setting("calibrate", "k1k2", ("calibrate.distortion_model=k1k2",)),
    Setting("calibrate", "no_refine", ("calibrate.refine_corners=false",)),
    Setting("sfm", "default"),
    Setting("sfm", "default preset", preset="default"),
    Setting("sfm", "features_1024", ("sfm.max_features=1024",)),
    Setting("sfm", "scale_0.5", ("sfm.max_image_size={half_size}",)),
    Setting("mesh", "fast"),
    Setting("mesh", "default", preset="default"),
    Setting("mesh", "quality", preset="quality"),
    Setting("mesh", "depth_0.5", ("mesh.depth_scale=0.5",)),
    Setting("mesh", "voxel_0.012", ("mesh.voxel_rel=0.012",)),
    Setting("normals", "default"),
    Setting("normals", "iterations_2", ("normals.iterations=2",)),
    Setting("normals", "no_shadow_rays", ("normals.shadow_rays=false",)),
    Setting("nerf", "steps_100_s2", NERF_BASE),
    Setting("nerf", "steps_100_s4", ("nerf.steps=100", "nerf.samples=4")),
    Setting("nerf", "steps_250_s2", ("nerf.steps=250", "nerf.samples=2")),
    Setting("nerf", "steps_250_s4", ("nerf.steps=250", "nerf.samples=4")),
    Setting("nerf", "appearance codes, no lighting", NERF_BASE + ("nerf.use_lighting=false", "nerf.appearance_codes=true"),
            peer=True),
    Setting("nerf", "curve: fast preset", ("nerf.curve_points=12",)),
    Setting("nerf", "curve: default preset", ("nerf.curve_points=12",), preset="default"),
    Setting("render", "two_sizes", RENDER_BASE + ('render.resolutions=["128x96","256x192"]',)),
)
"""The full sweep (on the first size); the other sizes run each stage's first setting."""

QUICK_SETTINGS: tuple[Setting, ...] = (
    Setting("ingest", "default"),
    Setting("calibrate", "default"),
    Setting("sfm", "default"),
    Setting("sfm", "default preset", preset="default"),
    Setting("sfm", "features_1024", ("sfm.max_features=1024",)),
    Setting("sfm", "scale_0.5", ("sfm.max_image_size={half_size}",)),
)
"""`--quick` (CI): the cheap stages on the tiny capture."""

SUBSTEP_POINTS = {
    "normals": [("estimator ls", "normals.ls.seconds", "normals.ls.mae_deg"),
                ("estimator robust", ("normals.robust.seconds", "normals.shadow_rays.seconds"), "normals.robust.mae_deg")],
}
"""Points read from one run's sub-step metrics (the photometric-stereo estimators): time is the
estimator's own seconds, so they form their own front."""

SEED_METRICS: dict[str, tuple[tuple[str, bool], ...]] = {
    "ingest": (("ingest.mask_iou_mean", True),),
    "calibrate": (("calibrate.focal_rel_err", False),),
    "sfm": (("sfm.rot_err_deg_median", False),),
    "mesh": (("mesh.chamfer_rel", False),),
    "normals": (("normals.mae_deg", False), ("normals.fused.{material}.mae_deg", False)),
    "nerf": (("nerf.psnr", True), ("nerf.ssim", True), ("nerf.relight_psnr", True), ("nerf.psnr.{material}", True),
             ("nerf.train_seconds", False)),
    "render": (("render.student_psnr", True), ("render.student_psnr_gap_db", False)),
}
"""`--seeds`: the figures reported per stage over the seeds, each with whether higher is better;
`{material}` stands for every fabric the metrics name."""

SUBSTEP_PEERS = {"normals": ("estimator ls", "estimator robust")}
"""Sub-step points that are a peer and ours: plain least-squares photometric stereo (Woodham) is
what a user would otherwise run; the peers table compares it with our robust estimator."""


def pareto_front(points: Sequence[tuple[float, float]], higher_is_better: bool = False) -> list[int]:
    """Indices of the points (time, error) that no other point beats: another point dominates one
    when it is no slower and no worse, and strictly better in one of the two. With
    `higher_is_better` the second value is a score (PSNR). Sorted by time; points with a missing
    (None/NaN) value are never on the front; exact duplicates are both kept."""
    ok = [i for i, (t, e) in enumerate(points) if _finite(t) and _finite(e)]
    sign = -1.0 if higher_is_better else 1.0
    front = []
    for i in ok:
        ti, ei = points[i][0], sign * points[i][1]
        dominated = False
        for j in ok:
            tj, ej = points[j][0], sign * points[j][1]
            if tj <= ti and ej <= ei and (tj < ti or ej < ei):
                dominated = True
                break
        if not dominated:
            front.append(i)
    return sorted(front, key=lambda i: (points[i][0], sign * points[i][1]))


def fit_power_law(xs: Sequence[float], ys: Sequence[float]) -> tuple[float, float] | None:
    """(alpha, c) of y = c · x^alpha by least squares on logs; None with fewer than 2 distinct x."""
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if _finite(x) and _finite(y) and x > 0 and y > 0]
    if len({p[0] for p in pts}) < 2:
        return None
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    alpha = sum((p[0] - mx) * (p[1] - my) for p in pts) / sxx
    return alpha, math.exp(my - alpha * mx)


def _incomplete(em: ErrorMetric | None, metrics: dict) -> str | None:
    """Why a point's value does not count (its `complete` pair of metrics differ), or None."""
    if em and em.complete and metrics.get(em.complete[0]) != metrics.get(em.complete[1]):
        a, b = em.complete
        return f"{a} = {metrics.get(a)} but {b} = {metrics.get(b)}"
    return None


def _group(kind: str) -> str:
    """The front a point belongs to: a peer competes with our settings."""
    return "stage" if kind == "peer" else kind


def _fmt(v, spec: str) -> str:
    return format(v, spec) if _finite(v) else "–"


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass
class Point:
    size: str
    stage: str
    setting: str
    overrides: list[str]
    preset: str
    status: str
    """'ran', 'cached' or 'failed' (then `error`)."""
    seconds: float | None = None
    cpu_seconds: float | None = None
    peak_rss_mb: float | None = None
    metric: str = ""
    value: float | None = None
    kind: str = "stage"
    """'stage' (the stage's run), 'substep' (an estimator inside it), 'render' (a benchmark run:
    seconds = median frame time, `frame_ms_p50` of render_bench.json) or 'peer' (a plain library
    baseline the stage declares: seconds = its library work's wall time)."""
    key: str | None = None
    error: str | None = None
    incomplete: str | None = None
    """Why the value does not count (e.g. only some cameras registered): never on the front."""
    metrics: dict = field(default_factory=dict)
    curve: list | None = None
    """nerf with `curve_points`: the time-to-quality curve of train_log.json ({step, seconds, test_psnr})."""


def _capture_size(capture_dir: Path) -> dict:
    from .manifest import load_manifest

    m = load_manifest(capture_dir).manifest
    width = max(c.width for c in m.cameras)
    height = max(c.height for c in m.cameras)
    return {"cameras": len(m.cameras), "lights": len(m.lights), "pixels": width * height, "width": width,
            "height": height, "shots": len(m.shots),
            "N": len(m.cameras) * max(1, len(m.lights)) * width * height}


def _closure(registry, stage: str) -> list[str]:
    need, todo = set(), [stage]
    while todo:
        s = todo.pop()
        if s not in need:
            need.add(s)
            todo += list(registry.stages[s].upstream)
    return [s for s in registry.order() if s in need]


def run_setting(capture: Path, work: Path, setting: Setting, size: str, info: dict, registry,
                main: Callable, log: Callable[[str], None], reports: dict | None = None) -> list[Point]:
    """Run one setting through the CLI runner; its points (one, or several for render and the
    photometric-stereo estimators). `reports`, if given, gets the run report's stage entries
    (status, dir) under (size, stage) from the stage's first setting, for its peers."""
    overrides = [o.format(half_size=max(info["width"], info["height"]) // 2) for o in setting.overrides]
    only = _closure(registry, setting.stage)
    argv = ["run", str(capture), "--work", str(work), "--preset", setting.preset, "--only", ",".join(only),
            "--json", "--set", "run.progress=false"]
    for o in overrides:
        argv += ["--set", o]
    buf, err = io.StringIO(), io.StringIO()
    started = time.perf_counter()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(err):
        code = main(argv, registry=registry)
    wall = time.perf_counter() - started
    base = {"size": size, "stage": setting.stage, "setting": setting.name, "overrides": overrides,
            "preset": setting.preset}
    try:
        stage_reports = json.loads(buf.getvalue())["stages"]
        report = stage_reports[setting.stage]
    except (ValueError, KeyError):
        stage_reports, report = {}, {}
    if reports is not None and not setting.peer and report.get("status") in ("ran", "cached"):
        reports.setdefault((size, setting.stage), stage_reports)
    if code != 0 or report.get("status") not in ("ran", "cached"):
        last = err.getvalue().strip().splitlines()
        msg = report.get("error") or (last[-1] if last else f"exit {code}")
        log(f"  {size} {setting.stage} {setting.name}: FAILED ({msg})")
        return [Point(**base, status="failed", error=msg)]
    record = json.loads((Path(report["dir"]) / "_record.json").read_text())
    metrics = record.get("metrics", {})
    em = ERRORS.get(setting.stage)
    point = Point(**base, status=report["status"], seconds=record.get("seconds"), kind="peer" if setting.peer else "stage",
                  cpu_seconds=record.get("cpu_seconds"), peak_rss_mb=record.get("peak_rss_mb"),
                  metric=em.metric if em else "", value=metrics.get(em.metric) if em else None,
                  key=report.get("key"), metrics=metrics)
    point.incomplete = _incomplete(em, metrics)
    train_log = record.get("artifacts", {}).get("train_log")
    if train_log and (Path(report["dir"]) / train_log).is_file():
        curve = json.loads((Path(report["dir"]) / train_log).read_text()).get("curve")
        point.curve = curve or None
    log(f"  {size} {setting.stage} {setting.name}: {report['status']} {point.seconds:.1f} s, "
        f"{point.metric} = {point.value if point.value is None else f'{point.value:.4g}'} ({wall:.1f} s here)")
    points = [point]
    for label, t_key, e_key in SUBSTEP_POINTS.get(setting.stage, []):
        keys = t_key if isinstance(t_key, tuple) else (t_key,)
        secs = [metrics.get(k) for k in keys]
        points.append(Point(**{**base, "setting": f"{setting.name}: {label}"}, status=report["status"],
                            seconds=sum(secs) if all(_finite(s) for s in secs) else None, metric=e_key,
                            value=metrics.get(e_key), kind="substep", key=report.get("key")))
    if setting.stage == "render" and "bench" in record.get("artifacts", {}):
        bench = json.loads((Path(report["dir"]) / record["artifacts"]["bench"]).read_text())
        for r in bench.get("runs", []):
            psnr = bench.get("student_psnr") if r.get("model") == "student" else bench.get("full_psnr")
            p50 = r.get("frame_ms_p50", r.get("latency_ms_p50"))
            points.append(Point(**{**base, "setting": f"{r['model']} {r['width']}x{r['height']} {r.get('camera', '')}"},
                                status=report["status"], seconds=p50 / 1000.0 if _finite(p50) else None,
                                peak_rss_mb=r.get("peak_mem_mb"), metric="render.psnr", value=psnr, kind="render",
                                key=report.get("key"), metrics={"fps": r.get("fps"), "frames": r.get("frames")}))
    return points


def run_peer(capture: Path, out: Path, size: str, stage: str, peer, stage_reports: dict,
             log: Callable[[str], None]) -> Point:
    """Run one of a stage's peers in its own process (pipeline.peer_runner) on the outputs of the
    stage's first setting; its point, scored with the stage's error metric."""
    import hashlib

    tag = hashlib.sha1(f"{size}/{stage}/{peer.name}".encode()).hexdigest()[:10]
    scratch = out / "peers" / tag
    if scratch.exists():
        import shutil

        shutil.rmtree(scratch)
    scratch.mkdir(parents=True)
    request = {"function": peer.function, "capture": str(capture), "stage": stage, "scratch": str(scratch / "work"),
               "log": str(scratch / "peer.log"),
               "stages": {k: {"status": v.get("status"), "reason": v.get("reason", ""), "dir": v.get("dir")}
                          for k, v in stage_reports.items()}}
    (scratch / "request.json").write_text(json.dumps(request, indent=1))
    base = {"size": size, "stage": stage, "setting": peer.name, "overrides": [], "preset": "", "kind": "peer"}
    done = subprocess.run([sys.executable, "-m", "pipeline.peer_runner", str(scratch / "request.json")],
                          capture_output=True, text=True, check=False)
    em = ERRORS.get(stage)
    try:
        metrics = json.loads(done.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        tail = (scratch / "peer.log").read_text(errors="replace").strip().splitlines() if (scratch / "peer.log").exists() else []
        msg = (tail or [f"exit {done.returncode}"])[-1]
        log(f"  {size} {stage} peer {peer.name}: FAILED ({msg}; log {scratch / 'peer.log'})")
        return Point(**base, status="failed", error=msg)
    seconds = metrics.pop("seconds", None)
    point = Point(**base, status="ran", seconds=seconds, peak_rss_mb=metrics.pop("peak_rss_mb", None),
                  metric=em.metric if em else "", value=metrics.get(em.metric) if em else None, metrics=metrics)
    point.incomplete = _incomplete(em, metrics)
    log(f"  {size} {stage} peer {peer.name}: {point.seconds if point.seconds is None else f'{point.seconds:.1f}'} s, "
        f"{point.metric} = {point.value if point.value is None else f'{point.value:.4g}'}")
    return point


def peer_comparison(points: list[Point]) -> list[dict]:
    """Each peer against the stage's first setting (our default) on the same capture: both times
    and errors, `speedup` = peer seconds / our seconds (above 1: ours is faster) and `ours_better`
    (our error lower, or our score higher; None when either is missing)."""
    rows = []
    for p in points:
        if p.status == "failed":
            continue
        if p.kind == "substep" and p.stage in SUBSTEP_PEERS and p.setting.endswith(": " + SUBSTEP_PEERS[p.stage][0]):
            ours_name = p.setting[: -len(SUBSTEP_PEERS[p.stage][0])] + SUBSTEP_PEERS[p.stage][1]
            ours = next((q for q in points if q.size == p.size and q.stage == p.stage and q.setting == ours_name), None)
        elif p.kind == "peer":
            ours = next((q for q in points if q.size == p.size and q.stage == p.stage and q.kind == "stage"
                         and q.status != "failed"), None)
        else:
            continue
        if ours is None:
            continue
        em = ERRORS.get(p.stage, ErrorMetric(""))
        speedup = p.seconds / ours.seconds if _finite(p.seconds) and _finite(ours.seconds) and ours.seconds > 0 else None
        better = None
        if _finite(ours.value) and _finite(p.value):
            better = ours.value > p.value if em.higher_is_better else ours.value < p.value
        rows.append({"size": p.size, "stage": p.stage, "peer": p.setting, "ours": ours.setting, "ours_better": better,
                     "ours_seconds": ours.seconds, "peer_seconds": p.seconds, "speedup": speedup,
                     "metric": em.metric, "higher_is_better": em.higher_is_better,
                     "ours_value": ours.value, "peer_value": p.value,
                     "ours_incomplete": ours.incomplete, "peer_incomplete": p.incomplete})
    return rows


def analyse(points: list[Point], sizes: dict[str, dict]) -> dict:
    """Pareto fronts per (stage, kind) on the sweep size, and the scaling fit per stage."""
    fronts = {}
    groups: dict[tuple, list[int]] = {}
    for i, p in enumerate(points):
        if p.status != "failed" and not p.incomplete and not (p.stage == "render" and p.kind == "stage"):
            groups.setdefault((p.size, p.stage, _group(p.kind)), []).append(i)
    for (size, stage, kind), idx in groups.items():
        em = ERRORS.get(stage, ErrorMetric(""))
        hib = em.higher_is_better if kind != "substep" else False
        front = pareto_front([(points[i].seconds, points[i].value) for i in idx], hib)
        fronts[f"{size}/{stage}/{kind}"] = {"points": [points[i].setting for i in idx],
                                           "front": [points[idx[k]].setting for k in front],
                                           "higher_is_better": hib}
    scaling = {}
    stages = list(dict.fromkeys(p.stage for p in points))
    for stage in stages:
        rows = []
        for size, info in sizes.items():
            first = next((p for p in points if p.size == size and p.stage == stage and p.kind == "stage"
                          and p.status != "failed"), None)
            if first is not None and _finite(first.seconds):
                rows.append({"size": size, "N": info["N"], "seconds": first.seconds, "setting": first.setting})
        fit = fit_power_law([r["N"] for r in rows], [r["seconds"] for r in rows])
        scaling[stage] = {"points": rows, "alpha": fit[0] if fit else None, "c": fit[1] if fit else None}
    return {"fronts": fronts, "scaling": scaling, "peers": peer_comparison(points),
            "scaling_note": "t = c · N^alpha, N = cameras × lights × pixels per image, least squares on log t over "
                            "the sizes run with each stage's first setting; the sizes change all three together"}


def plot(result: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    points = [Point(**p) for p in result["points"]]
    files = []
    sweep = result["sweep_size"]
    stages = [s for s in dict.fromkeys(p.stage for p in points if p.size == sweep)]
    if stages:
        cols = min(3, len(stages))
        rows = math.ceil(len(stages) / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), squeeze=False)
        for ax, stage in zip(axes.ravel(), stages):
            for kind, marker in (("stage", "o"), ("peer", "D"), ("substep", "s"), ("render", "^")):
                sel = [p for p in points if p.size == sweep and p.stage == stage and p.kind == kind
                       and p.status != "failed" and _finite(p.seconds) and _finite(p.value)]
                if not sel or (stage == "render" and kind == "stage"):
                    continue
                group = _group(kind)
                front = set(result["analysis"]["fronts"].get(f"{sweep}/{stage}/{group}", {}).get("front", []))
                xs, ys = [p.seconds for p in sel], [p.value for p in sel]
                label = {"stage": "our settings", "peer": "peers (plain library baselines)",
                         "substep": "estimators (own seconds)", "render": "frame time p50"}[kind]
                colour = {"substep": "tab:green", "peer": "tab:orange"}.get(kind, "tab:blue")
                ax.scatter(xs, ys, marker=marker, facecolors="none", edgecolors=colour, label=label)
                fp = sorted([p for p in sel if p.setting in front], key=lambda p: p.seconds)
                if fp:
                    ax.plot([p.seconds for p in fp], [p.value for p in fp], "-", color="crimson", lw=1)
                    ax.scatter([p.seconds for p in fp], [p.value for p in fp], marker=marker, color="crimson",
                               zorder=3, label=f"Pareto front ({label})")
                for p in sel:
                    ax.annotate(p.setting.split(": ")[-1] + (" (incomplete)" if p.incomplete else ""), (p.seconds, p.value), fontsize=6, xytext=(3, 3),
                                textcoords="offset points")
            em = ERRORS.get(stage, ErrorMetric(""))
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # no crowded labels on a short range
            ax.set_xlabel("seconds" + (" (frame time for render)" if stage == "render" else " (wall)"))
            ax.set_ylabel(em.label or em.metric, fontsize=8)
            ax.set_title(f"{stage} on {sweep} ({'higher' if em.higher_is_better else 'lower'} is better)", fontsize=9)
            ax.legend(fontsize=6)
            ax.grid(alpha=0.3)
        for ax in axes.ravel()[len(stages):]:
            ax.axis("off")
        fig.tight_layout()
        files.append(out / "bench_pareto.png")
        fig.savefig(files[-1], dpi=90)
        plt.close(fig)
    curves = [p for p in points if p.curve]
    if curves:
        fig, ax = plt.subplots(figsize=(6.5, 4.0))
        for p in curves:
            ax.plot([c["seconds"] for c in p.curve], [c["test_psnr"] for c in p.curve], "o-", ms=3,
                    label=f"{p.size} {p.setting} (final {p.value:.2f} dB)" if _finite(p.value) else f"{p.size} {p.setting}")
        ax.set_xlabel("training seconds (probes not counted)")
        ax.set_ylabel("test PSNR (dB, sRGB)")
        ax.set_title("Radiance field: time to quality", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        files.append(out / "bench_nerf_curve.png")
        fig.savefig(files[-1], dpi=90)
        plt.close(fig)
    scaling = result["analysis"]["scaling"]
    fig, ax = plt.subplots(figsize=(6.5, 4.0))
    drawn = False
    for stage, s in scaling.items():
        if len(s["points"]) < 1:
            continue
        xs, ys = [r["N"] for r in s["points"]], [r["seconds"] for r in s["points"]]
        label = stage + (f": α = {s['alpha']:.2f}" if s["alpha"] is not None else "")
        line = ax.plot(xs, ys, "o", label=label)[0]
        if s["alpha"] is not None:
            lo, hi = min(xs), max(xs)
            grid = [lo * (hi / lo) ** (k / 20) for k in range(21)]
            ax.plot(grid, [s["c"] * g ** s["alpha"] for g in grid], "-", color=line.get_color(), lw=1)
        drawn = True
    if drawn:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("N = cameras × lights × pixels per image")
        ax.set_ylabel("stage wall time (s)")
        ax.set_title("Scaling with capture size (" + ", ".join(result["sizes"]) + ")", fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3, which="both")
        fig.tight_layout()
        files.append(out / "bench_scaling.png")
        fig.savefig(files[-1], dpi=90)
    plt.close(fig)
    return files


def _generate(capture: Path, size: str, seed: int, log: Callable[[str], None]) -> None:
    """`pipeline sample CAPTURE --size SIZE --seed SEED` unless CAPTURE has a manifest, in a child
    process: a spawned stage inherits its parent's peak RSS (Linux keeps ru_maxrss across fork +
    exec), so the bench process must stay small."""
    if (capture / "capture.yaml").is_file():
        return
    log(f"generating the {size} capture of seed {seed} in {capture}")
    done = subprocess.run([sys.executable, "-m", "pipeline", "sample", str(capture), "--size", size,
                           "--seed", str(seed)], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise UsageError(f"pipeline sample {capture} --size {size} --seed {seed} failed: "
                         f"{(done.stderr.strip().splitlines() or ['?'])[-1]}")


def run_bench(out: Path, sizes: list[str], quick: bool, captures: dict[str, Path], stages: list[str] | None,
              seed: int, registry, main: Callable, log: Callable[[str], None], peers: bool = True) -> dict:
    """Generate (or reuse) a capture per size, run the settings and each stage's peers, write
    bench.json and the plots."""
    out.mkdir(parents=True, exist_ok=True)
    settings = [s for s in (QUICK_SETTINGS if quick else SETTINGS) if s.stage in registry.stages]
    if stages:
        unknown = [s for s in stages if s not in registry.stages]
        if unknown:
            raise UsageError(f"--stages: unknown stage {unknown[0]!r}; stages: {', '.join(registry.order())}")
        settings = [s for s in settings if s.stage in stages]
    skipped = sorted({s.stage for s in (QUICK_SETTINGS if quick else SETTINGS)} - set(registry.stages))
    points: list[Point] = []
    infos = {}
    started = time.perf_counter()
    for k, size in enumerate(sizes):
        capture = captures.get(size)
        if capture is None:
            capture = out / "captures" / size
            _generate(capture, size, seed, log)
        infos[size] = _capture_size(capture)
        work = out / "work" / size
        todo = settings if k == 0 else list({s.stage: s for s in reversed(settings)}.values())[::-1]
        log(f"{size}: {len(todo)} settings ({infos[size]['cameras']} cameras, {infos[size]['lights']} lights, "
            f"{infos[size]['width']}×{infos[size]['height']})")
        reports: dict = {}
        for setting in todo:
            points += run_setting(capture, work, setting, size, infos[size], registry, main, log, reports)
        if peers:
            for stage in dict.fromkeys(s.stage for s in todo):
                for peer in registry.stages[stage].peers:
                    if (size, stage) not in reports:
                        log(f"  {size} {stage} peer {peer.name}: not run (the stage's own run failed)")
                        continue
                    points.append(run_peer(capture, out, size, stage, peer, reports[(size, stage)], log))
    result = {"format": BENCH_FORMAT, "quick": quick, "sizes": sizes, "sweep_size": sizes[0], "seed": seed,
              "base_preset": BASE_PRESET, "captures": infos, "seconds": round(time.perf_counter() - started, 2),
              "errors": {k: asdict(v) for k, v in ERRORS.items()},
              "stages_not_installed": skipped,
              "points": [asdict(p) for p in points]}
    result["analysis"] = analyse(points, infos)
    result["figures"] = [p.name for p in plot(result, out)]
    atomic_write_json(out / "bench.json", result)
    return result


def seed_figures(runs: list[dict]) -> list[dict]:
    """Mean and worst over seeds of each figure in SEED_METRICS: `runs` holds one entry per
    (size, stage, seed) with its `metrics`; the worst is the highest value of a lower-is-better
    figure and the lowest of a higher-is-better one. A figure missing on a seed is left out of
    that seed (`seeds` lists those it has)."""
    import re

    rows = []
    groups: dict[tuple[str, str], list[dict]] = {}
    for run in runs:
        groups.setdefault((run["size"], run["stage"]), []).append(run)
    for (size, stage), group in groups.items():
        for pattern, higher in SEED_METRICS.get(stage, ()):
            if "{material}" in pattern:
                rx = re.compile("^" + re.escape(pattern).replace(re.escape("{material}"), "([a-z0-9_]+)") + "$")
                names = sorted({k for r in group for k in r["metrics"] if rx.match(k)})
            else:
                names = [pattern]
            for name in names:
                values = {r["seed"]: r["metrics"].get(name) for r in group}
                values = {seed: float(v) for seed, v in values.items() if _finite(v)}
                if not values:
                    continue
                worst_seed = (min if higher else max)(values, key=values.get)
                rows.append({"size": size, "stage": stage, "metric": name, "higher_is_better": higher,
                             "seeds": sorted(values), "values": [values[k] for k in sorted(values)],
                             "mean": sum(values.values()) / len(values), "worst": values[worst_seed],
                             "worst_seed": worst_seed})
    return rows


def run_seeds(out: Path, sizes: list[str], seeds: list[int], stages: list[str] | None, preset: str, registry,
              main: Callable, log: Callable[[str], None]) -> dict:
    """Each stage's `preset` on a generated capture per (size, seed): the figures of SEED_METRICS
    per seed, their mean and worst (`seed_figures`); bench.json holds them under `seeds`."""
    out.mkdir(parents=True, exist_ok=True)
    order = [s for s in registry.order() if s in SEED_METRICS]
    if stages:
        unknown = [s for s in stages if s not in registry.stages]
        if unknown:
            raise UsageError(f"--stages: unknown stage {unknown[0]!r}; stages: {', '.join(registry.order())}")
        order = [s for s in order if s in stages]
    started = time.perf_counter()
    runs, points, infos = [], [], {}
    for size in sizes:
        for seed in seeds:
            capture = out / "captures" / f"{size}-seed{seed}"
            _generate(capture, size, seed, log)
            label = f"{size}-seed{seed}"
            infos[label] = _capture_size(capture)
            work = out / "work" / label
            for stage in order:
                setting = Setting(stage, f"{preset} preset", preset=preset)
                got = run_setting(capture, work, setting, label, infos[label], registry, main, log)
                points += got
                if got and got[0].status != "failed":
                    runs.append({"size": size, "stage": stage, "seed": seed, "seconds": got[0].seconds,
                                 "metrics": got[0].metrics})
    figures = seed_figures(runs)
    result = {"format": BENCH_FORMAT, "mode": "seeds", "sizes": sizes, "seeds": seeds, "preset": preset,
              "captures": infos, "seconds": round(time.perf_counter() - started, 2),
              "points": [asdict(p) for p in points], "seed_figures": figures}
    atomic_write_json(out / "bench.json", result)
    return result


def seeds_table(result: dict) -> str:
    """A Markdown table of `--seeds`: each figure's value per seed, mean and worst."""
    seeds = result["seeds"]
    lines = ["| size | stage | figure | " + " | ".join(f"seed {s}" for s in seeds) + " | mean | worst |",
             "| --- | --- | --- | " + " | ".join("---" for _ in seeds) + " | --- | --- |"]
    for row in result["seed_figures"]:
        by_seed = dict(zip(row["seeds"], row["values"]))
        cells = " | ".join(_fmt(by_seed.get(s), ".4g") if s in by_seed else "–" for s in seeds)
        lines.append(f"| {row['size']} | {row['stage']} | {row['metric']} | {cells} | {_fmt(row['mean'], '.4g')} | "
                     f"{_fmt(row['worst'], '.4g')} (seed {row['worst_seed']}) |")
    return "\n".join(lines)


def summary_table(result: dict) -> str:
    """A Markdown table of the sweep: stage, setting, time, CPU, memory, error, on the front."""
    fronts = result["analysis"]["fronts"]
    lines = ["| size | stage | setting | wall s | CPU s | peak MB | error metric | value | Pareto |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for p in result["points"]:
        group = _group(p["kind"])
        front = fronts.get(f"{p['size']}/{p['stage']}/{group}", {}).get("front", [])
        name = f"{p['setting']} (peer)" if p["kind"] == "peer" else p["setting"]
        lines.append(f"| {p['size']} | {p['stage']} | {name} | {_fmt(p['seconds'], '.2f')} | "
                     f"{_fmt(p['cpu_seconds'], '.1f')} | {_fmt(p['peak_rss_mb'], '.0f')} | {p['metric']} | "
                     f"{_fmt(p['value'], '.4g') if p['status'] != 'failed' else 'failed'} | "
                     f"{'yes' if p['setting'] in front else ('incomplete' if p.get('incomplete') else '')} |")
    rows = result["analysis"].get("peers", [])
    if rows:
        lines += ["", "| size | stage | ours | s | peer | s | peer s / ours s | metric | ours | peer | ours better |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for r in rows:
            better = {True: "yes", False: "no", None: "–"}[r["ours_better"]]
            if r["ours_incomplete"] or r["peer_incomplete"]:
                better += " (incomplete: " + "; ".join(x for x in (r["ours_incomplete"], r["peer_incomplete"]) if x) + ")"
            lines.append(f"| {r['size']} | {r['stage']} | {r['ours']} | {_fmt(r['ours_seconds'], '.2f')} | {r['peer']} | "
                         f"{_fmt(r['peer_seconds'], '.2f')} | {_fmt(r['speedup'], '.2f')} | {r['metric']} | "
                         f"{_fmt(r['ours_value'], '.4g')} | {_fmt(r['peer_value'], '.4g')} | {better} |")
    return "\n".join(lines)


def add_command(cli, run_cli) -> None:
    """Register `pipeline bench` on the click group; `run_cli(argv, registry=...)` runs a
    `pipeline` command line in-process (the bench's own runs), so this module needs no `cli`."""
    import click

    @cli.command("bench")
    @click.option("--quick", is_flag=True, help="CI form: the cheap stages (ingest, calibrate, sfm) on tiny.")
    @click.option("--out", "out", type=click.Path(path_type=Path), default=Path("bench-out"), show_default=True,
                  help="Output folder: bench.json, plots, generated captures and work dirs.")
    @click.option("--sizes", default=None, help="Comma-separated capture sizes (tiny,small,full); default tiny.")
    @click.option("--capture", "capture_opts", multiple=True, metavar="NAME=DIR",
                  help="Use this existing capture for size NAME instead of generating one, or bench a capture "
                       "of your own under any NAME (repeatable; the default sizes are then these names).")
    @click.option("--stages", "stages", default=None, metavar="STAGE,...", help="Only these stages' settings.")
    @click.option("--seed", type=int, default=0, show_default=True, help="Seed of generated captures.")
    @click.option("--seeds", "seeds", default=None, metavar="SEED,...",
                  help="Instead of the sweep: each stage's --preset on a capture per seed and size, and each "
                       "figure's mean and worst over the seeds (per material too).")
    @click.option("--preset", "preset", default="default", show_default=True,
                  help="With --seeds: the preset every stage runs.")
    @click.option("--no-peers", "no_peers", is_flag=True,
                  help="Do not run the peers (the plain library baselines beside each stage).")
    @click.pass_obj
    def bench(state, quick, out, sizes, capture_opts, stages, seed, seeds, preset, no_peers) -> None:
        """Time against error for named settings of every stage, beside the plain library baselines
        a user would otherwise run (peers), and scaling with capture size."""
        captures = {}
        for item in capture_opts:
            size, sep, path = item.partition("=")
            if not sep or not size:
                raise UsageError(f"--capture {item!r}: expected NAME=DIR (NAME tiny, small, full, or any label "
                                 "for a capture of your own)")
            if not (Path(path) / "capture.yaml").is_file():
                raise UsageError(f"--capture {item!r}: {path}/capture.yaml not found")
            captures[size] = Path(path)
        default = ",".join(captures) if captures and not sizes else "tiny"
        size_list = [s.strip() for s in (sizes or default).split(",") if s.strip()]
        for s in size_list:
            if s not in ("tiny", "small", "full") and s not in captures:
                raise UsageError(f"--sizes: unknown size {s!r}; sizes: tiny, small, full, or a NAME given "
                                 "with --capture NAME=DIR")
        registry = state.get_registry()
        stage_list = [s.strip() for s in stages.split(",") if s.strip()] if stages else None
        if seeds is not None:
            try:
                seed_list = [int(x) for x in seeds.split(",") if x.strip()]
            except ValueError:
                raise UsageError(f"--seeds {seeds!r}: expected comma-separated integers, e.g. --seeds 3,4,5,6,7") from None
            if not seed_list or captures or quick:
                raise UsageError("--seeds: give one or more seeds, without --capture or --quick (the captures "
                                 "are generated per seed)")
            result = run_seeds(out, size_list, seed_list, stage_list, preset, registry, run_cli,
                               lambda m: click.echo(m, err=True))
            click.echo(seeds_table(result))
            click.echo(f"wrote {out / 'bench.json'} in {result['seconds']:.0f} s")
            return
        result = run_bench(out, size_list, quick, captures, stage_list, seed, registry, run_cli,
                           lambda m: click.echo(m, err=True), peers=not no_peers)
        click.echo(summary_table(result))
        for stage, s in result["analysis"]["scaling"].items():
            if s["alpha"] is not None:
                click.echo(f"scaling {stage}: t ∝ N^{s['alpha']:.2f}")
        click.echo(f"wrote {out / 'bench.json'} and {', '.join(result['figures'])} in {result['seconds']:.0f} s")
