"""Camera paths for rendering: a posed camera (static), an orbit around the garment, or
keyframes read from YAML. Cameras come out in sfm's cameras.json format (OpenCV axes,
world→camera R, t), so `stages.raycast.camera_rays` takes them as they are.

`--camera` accepts:
- a camera id of the rig (e.g. a test camera): that camera, static, at the requested size
  (its intrinsics scaled, its lens distortion kept);
- `orbit` or `orbit:KEY=VALUE,...` with keys `turns` (over the duration, default 1), `radius`
  (horizontal distance from the garment centre; default the rig's median), `height` (camera
  height above the garment centre; default the rig's median), `start` (azimuth in degrees;
  default the first test camera's), `fov` (vertical, degrees; default the first test camera's);
- a YAML file of keyframes:

```yaml
keys:
  - {time: 0, position: [2.4, 0.0, 0.3], look_at: [0, 0, 0], fov: 40}
  - {time: 5, camera: cam03}           # the pose (position and viewing direction) of a rig camera
  - {time: 10, position: [0.0, 2.4, 0.6]}
interpolation: smooth   # linear (default) or smooth
```
Positions, look-at points and field of view are interpolated; `look_at` defaults to the
garment centre; the image stays upright (+z up, the stage frame). Times as in timelines: ≥ 0,
strictly increasing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from .timeline import TimelineError, _number, _vec3

UP = np.array([0.0, 0.0, 1.0])


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise ValueError(f"{text!r} is not WIDTHxHEIGHT (e.g. 256x192)") from None
    if w < 1 or h < 1:
        raise ValueError(f"{text!r}: width and height must be positive")
    return w, h


def scaled_camera(cam: dict, width: int, height: int) -> dict:
    """A posed camera's intrinsics for another image size (pixel centres kept aligned)."""
    sx, sy = width / float(cam["width"]), height / float(cam["height"])
    out = dict(cam)
    out.update(width=width, height=height, fx=cam["fx"] * sx, fy=cam["fy"] * sy,
               cx=(cam["cx"] + 0.5) * sx - 0.5, cy=(cam["cy"] + 0.5) * sy - 0.5)
    return out


def look_at_pose(position, target, up=UP) -> tuple[list, list]:
    """World→camera R (rows: right, down, forward) and t for a camera at `position` looking at `target`."""
    c = np.asarray(position, np.float64)
    f = np.asarray(target, np.float64) - c
    f = f / max(np.linalg.norm(f), 1e-12)
    right = np.cross(f, up)
    if np.linalg.norm(right) < 1e-6:  # looking straight up or down
        right = np.cross(f, [1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    R = np.stack([right, down, f])
    return R.tolist(), (-R @ c).tolist()


def pinhole(width: int, height: int, fov_deg: float) -> dict:
    fy = 0.5 * height / math.tan(math.radians(fov_deg) / 2)
    return {"width": width, "height": height, "fx": fy, "fy": fy, "cx": (width - 1) / 2.0, "cy": (height - 1) / 2.0,
            "distortion": [0.0] * 5}


def camera_fov(cam: dict) -> float:
    return math.degrees(2 * math.atan(0.5 * cam["height"] / cam["fy"]))


def centre_of(cam: dict) -> np.ndarray:
    R = np.asarray(cam["R"], np.float64)
    return -R.T @ np.asarray(cam["t"], np.float64)


class CameraPath:
    """`at(t)` → a camera dict; `pose_key(t)` identifies the pose (equal keys: the view held still)."""

    static = False
    description = ""

    def at(self, t: float) -> dict:
        raise NotImplementedError

    def pose_key(self, t: float) -> tuple:
        cam = self.at(t)
        return tuple(np.round(np.concatenate([np.ravel(cam["R"]), np.ravel(cam["t"]),
                                              [cam["fx"], cam["fy"], cam["cx"], cam["cy"]]]), 9))


@dataclass
class StaticCamera(CameraPath):
    cam: dict
    description: str = ""
    static = True

    def at(self, t: float) -> dict:
        return self.cam


class Orbit(CameraPath):
    def __init__(self, centre, radius: float, height: float, start_deg: float, fov_deg: float, turns: float,
                 duration: float, width: int, height_px: int):
        self.centre = np.asarray(centre, np.float64)
        self.radius, self.height, self.start = float(radius), float(height), math.radians(start_deg)
        self.turns, self.duration = float(turns), max(float(duration), 1e-9)
        self.intr = pinhole(width, height_px, fov_deg)
        self.description = (f"orbit: {turns:g} turn(s) in {duration:g} s, radius {radius:.3f}, height {height:+.3f}, "
                            f"start {start_deg:.1f}°, fov {fov_deg:.1f}°")

    def at(self, t: float) -> dict:
        a = self.start + 2 * math.pi * self.turns * t / self.duration
        pos = self.centre + [self.radius * math.cos(a), self.radius * math.sin(a), self.height]
        R, tv = look_at_pose(pos, self.centre)
        return {**self.intr, "R": R, "t": tv}


class Keyframed(CameraPath):
    def __init__(self, times, positions, targets, fovs, interpolation: str, width: int, height_px: int, source: str):
        self.times, self.positions, self.targets = np.asarray(times), np.asarray(positions), np.asarray(targets)
        self.fovs, self.interpolation = np.asarray(fovs), interpolation
        self.width, self.height_px = width, height_px
        self.description = f"{len(times)} camera keyframes from {source}"

    def at(self, t: float) -> dict:
        k = len(self.times)
        if k == 1 or t <= self.times[0]:
            i = j = 0
            u = 0.0
        elif t >= self.times[-1]:
            i = j = k - 1
            u = 0.0
        else:
            j = int(np.searchsorted(self.times, t, side="right"))
            i = j - 1
            u = (t - self.times[i]) / (self.times[j] - self.times[i])
            if self.interpolation == "smooth":
                u = u * u * (3 - 2 * u)
        pos = (1 - u) * self.positions[i] + u * self.positions[j]
        tgt = (1 - u) * self.targets[i] + u * self.targets[j]
        fov = (1 - u) * self.fovs[i] + u * self.fovs[j]
        R, tv = look_at_pose(pos, tgt)
        return {**pinhole(self.width, self.height_px, fov), "R": R, "t": tv}


def rig_defaults(cams_doc: dict, test_cameras: list, centre) -> dict:
    """Radius, height, start azimuth and fov of the rig's cameras around `centre`."""
    cams = {k: v for k, v in cams_doc["cameras"].items() if v.get("registered", True)}
    c = np.asarray(centre, np.float64)
    rel = np.array([centre_of(v) - c for v in cams.values()])
    first = next((k for k in test_cameras if k in cams), next(iter(cams)))
    f = centre_of(cams[first]) - c
    return {"radius": float(np.median(np.linalg.norm(rel[:, :2], axis=1))), "height": float(np.median(rel[:, 2])),
            "start": math.degrees(math.atan2(f[1], f[0])), "fov": camera_fov(cams[first]), "first": first}


def make_camera_path(spec: str, cams_doc: dict, test_cameras: list, centre, size: tuple[int, int] | None,
                     duration: float) -> CameraPath:
    """Resolve `--camera SPEC` (camera id, orbit[:k=v,...], or a keyframe YAML path)."""
    cams = cams_doc["cameras"]
    if spec in cams:
        cam = cams[spec]
        w, h = size or (int(cam["width"]), int(cam["height"]))
        return StaticCamera(scaled_camera(cam, w, h), f"camera {spec} at {w}x{h}")
    w, h = size or (640, 480)
    if spec == "orbit" or spec.startswith("orbit:"):
        d = rig_defaults(cams_doc, test_cameras, centre)
        opts = {"turns": 1.0, "radius": d["radius"], "height": d["height"], "start": d["start"], "fov": d["fov"]}
        for item in filter(None, spec[len("orbit:"):].split(",")) if ":" in spec else []:
            key, _, value = item.partition("=")
            key = key.strip()
            if key not in opts:
                raise TimelineError("--camera", f"orbit:{key}", "unknown option",
                                    f"options are {', '.join(opts)} (e.g. orbit:turns=2,radius=2.5)")
            try:
                opts[key] = float(value)
            except ValueError:
                raise TimelineError("--camera", f"orbit:{key}", f"{value!r} is not a number") from None
        if opts["radius"] <= 0 or not 1 <= opts["fov"] < 179:
            raise TimelineError("--camera", "orbit", "radius must be positive and fov in [1, 179) degrees")
        return Orbit(centre, opts["radius"], opts["height"], opts["start"], opts["fov"], opts["turns"], duration, w, h)
    path = Path(spec)
    if not path.is_file():
        known = ", ".join(sorted(cams))
        raise TimelineError("--camera", spec, "not a camera id, 'orbit[:key=value,...]' or a camera-path YAML file",
                            f"cameras: {known}")
    return load_camera_path(path, cams_doc, test_cameras, centre, (w, h))


def load_camera_path(path: Path, cams_doc: dict, test_cameras: list, centre, size: tuple[int, int]) -> Keyframed:
    src = str(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise TimelineError(src, "", f"not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("keys"), list) or not doc["keys"]:
        raise TimelineError(src, "keys", "missing or empty", "give a list of {time, position | camera, ...}")
    bad = [k for k in doc if k not in ("keys", "interpolation")]
    if bad:
        raise TimelineError(src, str(bad[0]), "unknown key", "top-level keys are keys, interpolation")
    interpolation = doc.get("interpolation", "linear")
    if interpolation not in ("linear", "smooth"):
        raise TimelineError(src, "interpolation", f"{interpolation!r} is not linear or smooth")
    d = rig_defaults(cams_doc, test_cameras, centre)
    cams = cams_doc["cameras"]
    times, positions, targets, fovs = [], [], [], []
    fov = d["fov"]
    for k, key in enumerate(doc["keys"]):
        kw = f"keys[{k}]"
        if not isinstance(key, dict):
            raise TimelineError(src, kw, f"{key!r} is not a mapping")
        bad = [f for f in key if f not in ("time", "position", "look_at", "fov", "camera")]
        if bad:
            raise TimelineError(src, f"{kw}.{bad[0]}", "unknown field", "fields are time, position, look_at, fov, camera")
        if "time" not in key:
            raise TimelineError(src, f"{kw}.time", "missing")
        t = _number(src, f"{kw}.time", key["time"])
        if t < 0:
            raise TimelineError(src, f"{kw}.time", f"{t:g} is negative", "times are seconds from the start (≥ 0)")
        if times and t <= times[-1]:
            raise TimelineError(src, f"{kw}.time", f"{t:g} is not after the previous key's time {times[-1]:g}",
                                "keys must be in strictly increasing time")
        if "camera" in key:
            cid = key["camera"]
            if cid not in cams:
                raise TimelineError(src, f"{kw}.camera", f"unknown camera id {cid!r}", f"cameras: {', '.join(sorted(cams))}")
            pos = centre_of(cams[cid])
            fwd = np.asarray(cams[cid]["R"], np.float64)[2]
            tgt = pos + fwd * np.linalg.norm(np.asarray(centre) - pos)
            fov = camera_fov(cams[cid])
        elif "position" in key:
            pos = _vec3(src, f"{kw}.position", key["position"])
            tgt = _vec3(src, f"{kw}.look_at", key["look_at"]) if "look_at" in key else np.asarray(centre, np.float64)
        else:
            raise TimelineError(src, kw, "needs 'position' or 'camera'")
        if "fov" in key:
            fov = _number(src, f"{kw}.fov", key["fov"])
            if not 1 <= fov < 179:
                raise TimelineError(src, f"{kw}.fov", f"{fov:g} is outside [1, 179) degrees")
        if np.linalg.norm(tgt - pos) < 1e-9:
            raise TimelineError(src, f"{kw}.look_at", "equals the position")
        times.append(t)
        positions.append(pos)
        targets.append(tgt)
        fovs.append(fov)
    return Keyframed(times, positions, targets, fovs, interpolation, size[0], size[1], src)
