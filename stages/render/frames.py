"""Where `pipeline render` puts its frames: `FrameWriter` writes a video or numbered PNG frames
(8-bit sRGB, or 16-bit linear), and `timeline_log` is the frame-time log written beside them
(the run's settings, its frame-rate and latency summary and every frame's timings)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def timeline_log(camera: str, lighting: Path, mode: str, device: str, fps: float, size: dict, writer, summary: dict,
                 records: list) -> dict:
    """The frame-time log of one `pipeline render`: `size` the first frame's camera (its width
    and height), `summary` the `realtime.summarise` of the frame `records`."""
    return {"camera": camera, "lighting": str(lighting), "model": mode, "device": device, "fps_target": fps,
            "width": size["width"], "height": size["height"],
            "output": str(writer.target), "output_kind": writer.kind,
            **{k: summary[k] for k in ("frames", "fps", "latency_ms_p50", "latency_ms_p95", "frame_ms_p50", "frame_ms_p95")},
            "frames_log": [{"frame": r.index, "time": r.time, "frame_ms": round(r.frame_ms, 3),
                            "latency_ms": round(r.latency_ms, 3), "geometry_ms": round(r.geometry_ms, 3),
                            "neural_ms": round(r.neural_ms, 3), "refined": r.refined} for r in records]}


class FrameWriter:
    """OUT.mp4 → an MPEG-4 video (OpenCV 'mp4v'), falling back to numbered PNG frames in a folder
    named OUT (without .mp4) if the codec cannot be opened; any other OUT → a folder of frames
    `frame_00000.png` (8-bit sRGB, or 16-bit linear with `linear`). The frame-time log is
    `frame_times.json` in the folder, or OUT with `.frame_times.json` for a video."""

    def __init__(self, out: Path, fps: float, linear: bool, say=print):
        self.out, self.fps, self.linear, self.say = out, fps, linear, say
        self.video = None
        self.kind = "frames"
        if out.suffix.lower() == ".mp4" and not linear:
            out.parent.mkdir(parents=True, exist_ok=True)
            self.target = out
            self.log_path = out.with_suffix(".frame_times.json")
            self.kind = "mp4"
        else:
            self.target = out.with_suffix("") if out.suffix.lower() == ".mp4" else out
            self.target.mkdir(parents=True, exist_ok=True)
            self.log_path = self.target / "frame_times.json"
            if out.suffix.lower() == ".mp4":
                say("--linear writes 16-bit PNG frames (a video is 8-bit): writing frames to " + str(self.target))

    def write(self, index: int, image) -> None:
        import cv2
        import torch
        if self.kind == "mp4" and self.video is None:
            h, w = image.shape[:2]
            self.video = cv2.VideoWriter(str(self.target), cv2.VideoWriter_fourcc(*"mp4v"), float(self.fps), (w, h))
            if not self.video.isOpened():
                self.video = None
                self.kind = "frames"
                folder = self.target.with_suffix("")
                folder.mkdir(parents=True, exist_ok=True)
                self.say(f"OpenCV cannot write mp4 here (codec 'mp4v' unavailable): writing PNG frames to {folder}")
                self.target, self.log_path = folder, folder / "frame_times.json"
        if self.kind == "mp4":
            self.video.write(np.ascontiguousarray(image[..., ::-1]))
            return
        if self.linear:
            arr = image.float().clamp(0, 1).cpu().numpy() if torch.is_tensor(image) else image
            data = np.round(arr * 65535.0).astype(np.uint16)[..., ::-1]
        else:
            data = np.ascontiguousarray(image[..., ::-1])
        cv2.imwrite(str(self.target / f"frame_{index:05d}.png"), data)

    def close(self) -> None:
        if self.video is not None:
            self.video.release()
            self.video = None
