"""Frame-time benchmark: the student and the full model, a static and an orbiting camera, at
each resolution, over the built-in animated timeline.

Per run: frame times (interval between consecutive frames being ready, 8-bit sRGB on the
host, what a viewer would display), per-frame latency (start of the frame's geometry pass to
its image), FPS = frames / total time, and peak memory: on the CPU the growth of the process's
peak resident set during the run (`/proc/self/status` VmHWM after resetting it through
`/proc/self/clear_refs`, minus the resident set at the start; sampled every 5 ms by a thread
where that reset is not allowed); on CUDA `torch.cuda.max_memory_allocated` during the run.
`benchmark` runs the whole matrix, `bench_report` is its `render_bench.json` and
`bench_metrics` the render stage's metrics from it.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import torch

from .camera_path import StaticCamera, make_camera_path, scaled_camera
from .realtime import Renderer, summarise
from .timeline import capture_intensities

MEASURES = ("fps", "latency_ms_p50", "latency_ms_p95", "peak_mem_mb")


def _status_kb(field: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


class PeakMemory:
    """Peak memory growth (MB) of what runs inside the `with` block."""

    def __init__(self, device: str):
        self.device = device
        self.peak_mb = float("nan")
        self.method = ""

    def __enter__(self):
        if self.device.startswith("cuda"):
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self._base = torch.cuda.memory_allocated()
            self.method = "torch.cuda.max_memory_allocated during the run minus the allocation at its start"
            return self
        self._base = _status_kb("VmRSS") or 0
        self._thread = None
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")  # resets VmHWM to the current resident set
            self.method = "VmHWM growth (/proc/self/status, peak reset through /proc/self/clear_refs)"
        except OSError:
            self._peak = self._base
            self._stop = threading.Event()

            def sample():
                while not self._stop.is_set():
                    self._peak = max(self._peak, _status_kb("VmRSS") or 0)
                    time.sleep(0.005)

            self._thread = threading.Thread(target=sample, daemon=True)
            self._thread.start()
            self.method = "resident set sampled every 5 ms, peak minus start"
        return self

    def __exit__(self, *exc):
        if self.device.startswith("cuda"):
            torch.cuda.synchronize()
            self.peak_mb = (torch.cuda.max_memory_allocated() - self._base) / 2 ** 20
        elif self._thread is not None:
            self._stop.set()
            self._thread.join()
            self.peak_mb = max(0, self._peak - self._base) / 1024.0
        else:
            self.peak_mb = max(0, (_status_kb("VmHWM") or 0) - self._base) / 1024.0
        return False


def run_one(make_renderer, path, timeline, times, device: str) -> dict:
    renderer: Renderer = make_renderer()
    with PeakMemory(device) as mem:
        records = renderer.render(path, timeline, times)
    out = summarise(records)
    out["peak_mem_mb"] = float(mem.peak_mb)
    out["memory_method"] = mem.method
    out["geometry_ms_mean"] = float(np.mean([r.geometry_ms for r in records]))
    out["neural_ms_mean"] = float(np.mean([r.neural_ms for r in records]))
    # CPU time per frame of each pass's thread: on two dedicated cores a frame takes about
    # max(geometry, neural) of these (the passes overlap), whatever else the machine runs
    g = float(np.mean([r.geometry_cpu_ms for r in records]))
    n = float(np.mean([r.neural_cpu_ms for r in records]))
    out["geometry_cpu_ms_mean"], out["neural_cpu_ms_mean"] = g, n
    out["fps_cpu_bound"] = 1000.0 / max(g, n, 1e-6)
    out["times_s"] = [round(float(t), 4) for t in times]
    del renderer
    return out


def benchmark(model, extra: dict, caster, student, capture, cams_doc: dict, cams: list, timeline, sizes: list,
              device: str, centre, cfg, say=print) -> list:
    """Every (model, size, camera) run: the student on every frame of `timeline`, the full model
    on `cfg.full_frames` evenly spread ones, at each (w, h) in `sizes`, a static view of the
    first of `cams` and an orbit; after a small warm-up of both models. `cfg` is the render
    stage's config (its renderer options)."""
    times = timeline.frame_times()
    n = len(times)
    full_idx = np.unique(np.linspace(0, n - 1, max(1, min(cfg.full_frames, n))).round().astype(int))
    intens = capture_intensities(capture)
    first = cams[0]

    def renderer(mode):
        return lambda: Renderer(model, extra, caster, intens, student, device, mode, cfg.mixed_precision, cfg.overlap,
                                cfg.refine_rays, cfg.neural_threads)

    # warm-up (one-time library initialisation, not a frame cost): 2 frames per model, small
    warm = StaticCamera(scaled_camera(cams_doc["cameras"][first], 64, 48))
    for mode in ("student", "full"):
        renderer(mode)().render(warm, timeline, times[:2])
    runs = []
    for w, h in sizes:
        paths = {"static": StaticCamera(scaled_camera(cams_doc["cameras"][first], w, h)),
                 "orbit": make_camera_path("orbit", cams_doc, cams, centre, (w, h), timeline.duration)}
        for mode in ("student", "full"):
            for cam_name, path in paths.items():
                sel = times if mode == "student" else times[full_idx]
                r = run_one(renderer(mode), path, timeline, sel, device)
                r = {"model": mode, "width": w, "height": h, "device": device, "camera": cam_name, **r}
                runs.append(r)
                say(f"{mode} {w}x{h} {cam_name}: {r['fps']:.1f} FPS over {r['frames']} frames, latency p50 "
                    f"{r['latency_ms_p50']:.1f} ms / p95 {r['latency_ms_p95']:.1f} ms, peak +{r['peak_mem_mb']:.0f} MB "
                    f"(geometry {r['geometry_ms_mean']:.1f} ms, neural {r['neural_ms_mean']:.1f} ms per frame)")
    return runs


def bench_report(runs: list, evaluation: dict, distill_s: float, device: str, threads: int, timeline, cfg) -> dict:
    """`render_bench.json`: the runs, the test-split PSNRs beside them and how they were measured."""
    return {"runs": runs, "student_psnr": evaluation.get("student_psnr"), "full_psnr": evaluation.get("full_psnr"),
            "student_psnr_gap_db": evaluation.get("student_psnr_gap_db"),
            "distill_seconds": distill_s, "device": device, "threads": threads,
            "timeline": {"seconds": cfg.bench_seconds, "fps": cfg.bench_fps, "lights": timeline.light_ids},
            "notes": ("frame_ms: interval between consecutive frames being ready as 8-bit sRGB on the host; "
                      "latency_ms: start of a frame's geometry pass to its image; fps = frames / total time; "
                      f"peak_mem_mb: {runs[0]['memory_method'] if runs else ''}; the full model renders "
                      f"{cfg.full_frames} evenly spread frames of the timeline, the student every frame")}


def bench_metrics(runs: list, sizes: list, evaluation: dict, distill_s: float) -> dict:
    """`render.*` metrics: per run `render.MODEL_WxH[_static]_MEASURE`, the headline
    `render.MEASURE` of the student's orbit at the first size, and the test-split PSNRs."""
    m: dict = {"render.distill_seconds": distill_s, "render.student_psnr_gap_db": evaluation.get("student_psnr_gap_db"),
               "render.student_psnr": evaluation.get("student_psnr"), "render.full_psnr": evaluation.get("full_psnr")}
    for r in runs:
        base = f"render.{r['model']}_{r['width']}x{r['height']}" + ("" if r["camera"] == "orbit" else "_static")
        for k in MEASURES:
            m[f"{base}_{k}"] = r[k]
    head = next((r for r in runs if r["model"] == "student" and r["camera"] == "orbit"
                 and (r["width"], r["height"]) == sizes[0]), None)
    if head is not None:
        for k in MEASURES:
            m[f"render.{k}"] = head[k]
    return m
