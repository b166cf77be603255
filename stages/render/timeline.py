"""Lighting timelines: keyframes per light (intensity, RGB colour, position or direction), read
from YAML, checked, and interpolated in time.

Format (every time in seconds from the start, ≥ 0, strictly increasing per light):

```yaml
duration: 10          # optional: seconds rendered (default: the last key of any light)
fps: 30               # optional: frames per second (default 30; `pipeline render --fps` wins)
lights:
  L00:                # a light id of the capture manifest
    interpolation: smooth   # linear (default) or smooth (ease in/out between keys)
    keys:
      - {time: 0, intensity: 1.0, colour: [1.0, 0.8, 0.6]}
      - {time: 5, intensity: 0.2}
  L03:                # a moving spot: `position` (point lights) or `direction` (distant ones)
    - {time: 0, position: [1.0, 1.8, 0.75]}
    - {time: 10, position: [-1.0, 1.8, 0.75]}
```

A light's entry is either `{interpolation, keys}` or just its list of keys. A key may leave
fields out: they keep the previous key's value (the first key's defaults are intensity 1,
colour white, the manifest's position or direction). Before the first key a light holds the
first key's state, after the last key the last one's. Lights the timeline does not name are
off. The RGB weight of a light at time t is intensity(t) · colour(t), applied to the manifest
intensity exactly as a light pattern's weights are: a light at intensity 1, white, at its own
position renders that light's one-light-at-a-time (OLAT) pattern.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pipeline.errors import InputError

from ..radiance.data import LightTable, pattern_lights, pattern_matrix

KEY_FIELDS = ("time", "intensity", "colour", "color", "position", "direction")
INTERPOLATIONS = ("linear", "smooth")
DEFAULT_FPS = 30.0


class TimelineError(InputError):
    """A lighting timeline (or camera path) file is malformed: exit code 2, naming the key."""

    def __init__(self, source: str, key: str, problem: str, fix: str = ""):
        self.key = key
        text = f"{source}: {key}: {problem}" if key else f"{source}: {problem}"
        super().__init__(text + (f"; {fix}" if fix else ""))


@dataclass
class LightTrack:
    """One light's keyframes, filled in: every key has every field."""

    light_id: str
    is_point: bool
    interpolation: str
    times: np.ndarray
    """(K,) strictly increasing seconds."""
    intensity: np.ndarray
    """(K,) scalar multipliers ≥ 0."""
    colour: np.ndarray
    """(K, 3) RGB multipliers ≥ 0."""
    position: np.ndarray
    """(K, 3) position (point light) or unit direction towards the light (distant light)."""

    def _blend(self, t: float) -> tuple[int, int, float]:
        """Indices of the keys around t and the blend factor in [0, 1]."""
        k = len(self.times)
        if k == 1 or t <= self.times[0]:
            return 0, 0, 0.0
        if t >= self.times[-1]:
            return k - 1, k - 1, 0.0
        j = int(np.searchsorted(self.times, t, side="right"))
        i = j - 1
        u = (t - self.times[i]) / (self.times[j] - self.times[i])
        if self.interpolation == "smooth":
            u = u * u * (3.0 - 2.0 * u)
        return i, j, float(u)

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(RGB weight (3,), position or direction (3,)) at time t."""
        i, j, u = self._blend(t)
        inten = (1 - u) * self.intensity[i] + u * self.intensity[j]
        colour = (1 - u) * self.colour[i] + u * self.colour[j]
        pos = (1 - u) * self.position[i] + u * self.position[j]
        if not self.is_point:
            pos = pos / max(np.linalg.norm(pos), 1e-12)
        return inten * colour, pos

    @property
    def moves(self) -> bool:
        return bool(np.any(np.abs(self.position - self.position[:1]) > 0))


@dataclass
class FrameLights:
    """The lights of one frame: the light table (manifest intensities, positions at t) and the
    RGB weight of each light (L, 3)."""

    lights: LightTable
    weights: np.ndarray


@dataclass
class Timeline:
    tracks: list[LightTrack]
    duration: float
    fps: float
    source: str = "timeline"

    @property
    def light_ids(self) -> list[str]:
        return [tr.light_id for tr in self.tracks]

    def frame_times(self, fps: float | None = None, duration: float | None = None) -> np.ndarray:
        """Times of the frames of `duration` seconds of video: 0, 1/fps, … (at least one frame)."""
        fps = fps or self.fps
        duration = self.duration if duration is None else duration
        n = max(1, round(duration * fps))
        return np.arange(n) / fps

    def at(self, t: float, capture_intensity: dict[str, np.ndarray]) -> FrameLights:
        ids, pos, is_point, intensity, weights = [], [], [], [], []
        for tr in self.tracks:
            w, p = tr.state(t)
            ids.append(tr.light_id)
            pos.append(p)
            is_point.append(tr.is_point)
            intensity.append(capture_intensity[tr.light_id])
            weights.append(w)
        table = LightTable(ids, np.array(pos, np.float64).reshape(-1, 3), np.array(is_point, bool),
                           np.array(intensity, np.float64).reshape(-1, 3))
        return FrameLights(table, np.array(weights, np.float32).reshape(-1, 3))

    def to_yaml(self) -> str:
        doc: dict[str, Any] = {"duration": float(self.duration), "fps": float(self.fps), "lights": {}}
        for tr in self.tracks:
            keys = []
            for k in range(len(tr.times)):
                key = {"time": float(tr.times[k]), "intensity": float(tr.intensity[k]),
                       "colour": [round(float(c), 6) for c in tr.colour[k]]}
                key["position" if tr.is_point else "direction"] = [round(float(c), 6) for c in tr.position[k]]
                keys.append(key)
            doc["lights"][tr.light_id] = {"interpolation": tr.interpolation, "keys": keys}
        return yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)


def capture_intensities(capture) -> dict[str, np.ndarray]:
    return {lid: np.asarray(light.intensity, np.float64) for lid, light in capture.lights.items()}


def pattern_frame(capture, pattern: str) -> FrameLights:
    """The lights of a frame lit as the capture's light pattern `pattern` (the lights it switches
    on, at their manifest positions, with the pattern's RGB weights)."""
    ids = pattern_lights(capture, [pattern])
    return FrameLights(LightTable.from_capture(capture, ids), pattern_matrix(capture, [pattern], ids)[0])


def _number(source, key, value, minimum: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
        raise TimelineError(source, key, f"{value!r} is not a number")
    if minimum is not None and value < minimum:
        raise TimelineError(source, key, f"{value!r} is negative", "give a value ≥ 0")
    return float(value)


def _vec3(source, key, value, nonneg: bool = False) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise TimelineError(source, key, f"{value!r} is not a list of 3 numbers")
    return np.array([_number(source, f"{key}[{i}]", v, 0.0 if nonneg else None) for i, v in enumerate(value)])


def parse_timeline(doc: Any, capture, source: str = "timeline") -> Timeline:
    """Check and fill in a timeline document (the YAML's content) against the capture's lights."""
    lights = capture.lights
    if not isinstance(doc, dict):
        raise TimelineError(source, "", "the file is not a mapping with a 'lights' key",
                            "see README 'Rendering' for the format")
    unknown = [k for k in doc if k not in ("duration", "fps", "lights")]
    if unknown:
        raise TimelineError(source, str(unknown[0]), "unknown key", "top-level keys are duration, fps, lights")
    entries = doc.get("lights")
    if not isinstance(entries, dict) or not entries:
        raise TimelineError(source, "lights", "missing or empty", "map each light id to its keys")
    tracks = []
    for lid, entry in entries.items():
        where = f"lights.{lid}"
        if lid not in lights:
            known = ", ".join(lights) or "(none)"
            raise TimelineError(source, where, f"unknown light id {lid!r}", f"the capture's lights are {known}")
        light = lights[lid]
        interpolation = "linear"
        if isinstance(entry, dict):
            bad = [k for k in entry if k not in ("interpolation", "keys")]
            if bad:
                raise TimelineError(source, f"{where}.{bad[0]}", "unknown key", "a light has 'interpolation' and 'keys'")
            interpolation = entry.get("interpolation", "linear")
            if interpolation not in INTERPOLATIONS:
                raise TimelineError(source, f"{where}.interpolation", f"{interpolation!r} is not one of "
                                    f"{', '.join(INTERPOLATIONS)}")
            keys = entry.get("keys")
            where_keys = f"{where}.keys"
        else:
            keys, where_keys = entry, where
        if not isinstance(keys, list) or not keys:
            raise TimelineError(source, where_keys, "not a non-empty list of keys",
                                "give a list of {time, intensity, colour, position}")
        is_point = light.position is not None
        default_pos = np.array(light.position if is_point else light.direction, np.float64)
        if not is_point:
            default_pos = default_pos / np.linalg.norm(default_pos)
        times, inten, colour, pos = [], [], [], []
        cur_i, cur_c, cur_p = 1.0, np.ones(3), default_pos
        for k, key in enumerate(keys):
            kw = f"{where_keys}[{k}]"
            if not isinstance(key, dict):
                raise TimelineError(source, kw, f"{key!r} is not a mapping", "a key is {time: SECONDS, ...}")
            bad = [f for f in key if f not in KEY_FIELDS]
            if bad:
                raise TimelineError(source, f"{kw}.{bad[0]}", "unknown field", f"fields are {', '.join(KEY_FIELDS)}")
            if "time" not in key:
                raise TimelineError(source, f"{kw}.time", "missing", "every key needs its time in seconds")
            t = _number(source, f"{kw}.time", key["time"])
            if t < 0:
                raise TimelineError(source, f"{kw}.time", f"{t:g} is negative", "times are seconds from the start (≥ 0)")
            if times and t <= times[-1]:
                raise TimelineError(source, f"{kw}.time", f"{t:g} is not after the previous key's time "
                                    f"{times[-1]:g} (keys must be in strictly increasing time)",
                                    "sort the keys by time and drop duplicates")
            if "intensity" in key:
                cur_i = _number(source, f"{kw}.intensity", key["intensity"], 0.0)
            for name in ("colour", "color"):
                if name in key:
                    cur_c = _vec3(source, f"{kw}.{name}", key[name], nonneg=True)
            if "position" in key:
                if not is_point:
                    raise TimelineError(source, f"{kw}.position", f"light {lid} is a distant light",
                                        "give 'direction' (towards the light) instead")
                cur_p = _vec3(source, f"{kw}.position", key["position"])
            if "direction" in key:
                if is_point:
                    raise TimelineError(source, f"{kw}.direction", f"light {lid} is a point light",
                                        "give 'position' instead")
                d = _vec3(source, f"{kw}.direction", key["direction"])
                if np.linalg.norm(d) < 1e-9:
                    raise TimelineError(source, f"{kw}.direction", "is the zero vector")
                cur_p = d / np.linalg.norm(d)
            times.append(t)
            inten.append(cur_i)
            colour.append(cur_c)
            pos.append(cur_p)
        tracks.append(LightTrack(lid, is_point, interpolation, np.array(times), np.array(inten),
                                 np.array(colour).reshape(-1, 3), np.array(pos).reshape(-1, 3)))
    last = max(float(tr.times[-1]) for tr in tracks)
    duration = _number(source, "duration", doc["duration"], 0.0) if "duration" in doc else last
    fps = _number(source, "fps", doc["fps"]) if "fps" in doc else DEFAULT_FPS
    if fps <= 0:
        raise TimelineError(source, "fps", f"{fps:g} is not positive")
    return Timeline(tracks, duration, fps, source)


def load_timeline(path: Path, capture) -> Timeline:
    path = Path(path)
    if not path.is_file():
        raise TimelineError(str(path), "", "file not found", "give the path of a lighting timeline YAML")
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise TimelineError(str(path), "", f"not valid YAML ({str(exc).splitlines()[0]})") from None
    return parse_timeline(doc, capture, str(path))


def builtin_timeline(capture, duration: float = 10.0, fps: float = DEFAULT_FPS, centre=(0.0, 0.0, 0.0)) -> Timeline:
    """The benchmark's animated lighting: a spot (the first point light) circling the garment
    once, and up to three other lights sweeping through colours (phase-shifted hues)."""
    lights = capture.lights
    point = [lid for lid, light in lights.items() if light.position is not None]
    rest = [lid for lid in lights if not lid.startswith("spot")]
    spot = point[0] if point else None
    others = [lid for lid in rest if lid != spot][:3]
    tracks = []
    keys_t = np.linspace(0.0, duration, 11)
    c = np.asarray(centre, np.float64)
    if spot is not None:
        p0 = np.asarray(lights[spot].position, np.float64) - c
        r = max(float(np.linalg.norm(p0[:2])), 1e-3)
        a0 = math.atan2(p0[1], p0[0])
        pos = np.array([c + [r * math.cos(a0 + 2 * math.pi * t / duration), r * math.sin(a0 + 2 * math.pi * t / duration),
                             p0[2] + 0.3 * r * math.sin(2 * math.pi * t / duration)] for t in keys_t])
        tracks.append(LightTrack(spot, True, "smooth", keys_t, np.full(len(keys_t), 1.0), np.ones((len(keys_t), 3)), pos))
    for k, lid in enumerate(others):
        light = lights[lid]
        d = np.asarray(light.position if light.position is not None else light.direction, np.float64)
        if light.position is None:
            d = d / np.linalg.norm(d)
        hue = (keys_t / duration + k / 3.0)[:, None] * 2 * math.pi
        colour = 0.5 + 0.5 * np.cos(hue - np.array([0.0, 2.0944, 4.1888])[None])
        tracks.append(LightTrack(lid, light.position is not None, "linear", keys_t, np.full(len(keys_t), 0.6),
                                 colour, np.repeat(d[None], len(keys_t), 0)))
    if not tracks:
        raise InputError("the capture lists no lights: nothing to animate")
    return Timeline(tracks, float(duration), float(fps), "built-in timeline")
