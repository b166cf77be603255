"""Frame-time benchmark: the student and the full model, a static and an orbiting camera, at
each resolution, over the built-in animated timeline.

Per run: frame times (interval between consecutive frames being ready, 8-bit sRGB on the
host, what a viewer would display), per-frame latency (start of the frame's geometry pass to
its image), FPS = frames / total time, and peak memory: on the CPU the growth of the process's
peak resident set during the run (`/proc/self/status` VmHWM after resetting it through
`/proc/self/clear_refs`, minus the resident set at the start; sampled every 5 ms by a thread
where that reset is not allowed); on CUDA `torch.cuda.max_memory_allocated` during the run.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import torch

from .realtime import Renderer, summarise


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
