"""The real-time renderer: T_frame = max(T_geometry, T_neural).

- Geometry pass (numpy + open3d's Embree, in a worker thread): rays of the frame's camera
  (camera-space directions cached per intrinsics, rotated per pose), one ray cast against the
  mesh (hit depth, triangle, barycentrics, smooth normal), shadow rays to every light that is on.
  Cached while the camera holds still: the hits, and each light's visibility while that light
  does not move. While the camera moves (student modes), lights that hold still take their
  shadows from per-texel visibility (`TexelShadows`) instead of shadow rays, and the thread also
  blends the baked student's texels for the new pose (`BakedStudent`), so that the neural pass
  only shades.
- Neural pass (torch, the calling thread; CUDA with fp16 autocast when present): the field only
  at the few shell samples around each hit (full model, early ray termination) or the student
  at the hit itself, all rays of a frame in one batch; the frozen heads give BRDF parameters
  and per-light responses; a frame is the weighted sum of the responses of the lights that are
  on (light transport is linear). Cached while the camera holds still: the surface state (the
  field's features) and every light's response while that light does not move, so animating
  intensities and colours costs one weighted sum; only moving lights are re-shaded. The student
  is baked: its MLP and the field's view-independent heads run once per texel, not per pixel.
- Overlap: the geometry pass of frame t+1 runs in a worker thread while the neural pass of frame t
  does; torch uses `neural_threads` intra-op threads meanwhile. Torch and numpy release the GIL in
  their kernels, Open3D's ray queries do not (a cast in the thread would stop the neural pass for
  as long), so the ray queries run in a child process (`ray_worker.RayWorker`), which traces
  frame t+2's primary rays and the shadow rays of its moving lights while the thread finishes
  frame t+1. Only the pixels inside the image of the mesh's cell boxes (`MeshCaster.cell_boxes`)
  are cast.
- Progressive refinement (`mode="progressive"`): the student renders while the view moves;
  once it holds still, each frame replaces the student's features of the next `refine_rays`
  pixels by the full field's (and re-shades those pixels), until the whole frame is the full
  model's.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import torch

from ..raycast import MeshCaster, camera_rays
from .ray_worker import worker_for
from .student import BakedStudent
from .timeline import FrameLights

MODES = ("full", "student", "progressive")
_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])  # min/max per axis


def pick_device(name: str) -> str:
    if name == "cuda" or (name == "auto" and torch.cuda.is_available()):
        return "cuda"
    return "cpu"


def _light_key(lid: str, pos: np.ndarray) -> tuple:
    return (lid, *np.round(np.asarray(pos, np.float64), 9).tolist())


def _lights_on(frame: FrameLights) -> tuple[list, list]:
    """The indices of the frame's lights that are on, and their keys (id and position)."""
    lights = frame.lights
    on = [k for k in range(len(lights.ids)) if np.any(frame.weights[k] > 0)]
    return on, [_light_key(lights.ids[k], lights.pos[k]) for k in on]


@dataclass
class Geometry:
    pose_key: tuple
    width: int
    height: int
    pix: np.ndarray
    rays: dict
    """CPU tensors per hit ray: origins, dirs, t_hit, normals, prim, uv (and near, far)."""
    vis: dict
    """light key → (R,) float32 tensor of shadow-ray visibility."""
    prepared: tuple | None = None
    """(march, surf) of the baked student for these hits, made in the geometry thread when the
    pose changed (None: the neural pass makes its own)."""
    seconds: float = 0.0
    started: float = 0.0
    cpu_seconds: float = 0.0


class TexelShadows:
    """Shadow-ray visibility at the student's texels, for each side of the cloth, of the lights
    that hold still: a surface point's shadow does not depend on the camera, so while the camera
    moves a pixel blends its 3 texels' visibility instead of casting a shadow ray. Computed for a
    light the second frame it keeps its position (`hold_frames`; a moving spot keeps per-pixel
    shadow rays) and forgotten when it moves or goes off. Texels are `texels_per_edge` to a mesh edge, so
    shadow edges are as sharp as the texture (the render stage scores this path)."""

    def __init__(self, caster: MeshCaster, texture, offset: float, nthreads: int = 0, hold_frames: int = 1,
                 visibility=None):
        self.caster, self.offset, self.nthreads, self.hold_frames = caster, offset, nthreads, hold_frames
        self.visibility = visibility  # `caster.visibility`'s stand-in (the geometry pass's: its ray worker's)
        self.points, self.normals = texture.texel_points(caster.faces, caster.vertices, caster.vertex_normals)
        self._cache: dict = {}
        self._seen: set = set()

    def lookup(self, keys: list, pos: np.ndarray, is_point: np.ndarray, need: set) -> dict:
        """light key → (2, T) visibility, for the keys in `need` that held still since the last
        call (every key with `hold_frames=0`) or are cached; `keys` are all the lights on now
        (the ones the next call may reuse)."""
        out, todo = {}, []
        for k, key in enumerate(keys):
            if key in self._cache:
                out[key] = self._cache[key]
            elif key in need and (self.hold_frames == 0 or key in self._seen):
                todo.append(k)
        if todo:
            both = np.concatenate([self.normals, -self.normals])
            pts = np.concatenate([self.points, self.points])
            v = (self.visibility or self.caster.visibility)(pts, both, pos[todo], is_point[todo], self.offset,
                                                            nthreads=self.nthreads)
            for col, k in enumerate(todo):
                out[keys[k]] = torch.from_numpy(np.ascontiguousarray(v[:, col].reshape(2, -1)))
        self._cache, self._seen = out, set(keys)
        return out


class GeometryPass:
    def __init__(self, caster: MeshCaster, shadow_offset: float, bbox_margin: float, need_near_far: bool,
                 nthreads: int = 0, prepare=None, texture=None, texel_hold_frames: int = 1, mesh_normals: bool = True,
                 worker=None):
        self.caster = caster
        self.worker = worker  # a `RayWorker`: the ray queries run in its process (None: in this thread)
        self.mesh_normals = mesh_normals  # smooth normals per hit (the full field's shading needs them)
        self.prepare = prepare
        self.texture = texture
        self.texel_shadows = (TexelShadows(caster, texture, shadow_offset, nthreads, texel_hold_frames,
                                           self._visibility) if texture is not None else None)
        self.nthreads = nthreads
        self.shadow_offset = shadow_offset
        self.bbox_margin = bbox_margin
        self.need_near_far = need_near_far
        self._dirs: dict = {}
        self._pose = None
        self._hits = None
        self._vis: dict = {}
        self._ahead: dict = {}  # pose key → (light keys, ticket, centre, candidates, dirs): traces sent ahead

    def _query(self, name: str, *args, **kwargs):
        """A `MeshCaster` ray query, in the ray worker's process when there is one."""
        if self.worker is None:
            return getattr(self.caster, name)(*args, **kwargs)
        return self.worker.call(name, *args, **kwargs)

    def _visibility(self, *args, **kwargs) -> np.ndarray:
        return self._query("visibility", *args, **kwargs)

    def _primary(self, cam: dict) -> tuple:
        R = np.asarray(cam["R"], np.float64)
        centre = -R.T @ np.asarray(cam["t"], np.float64)
        cand = self._candidates(cam, R, centre)
        dirs = self._camera_dirs(cam)
        return centre, cand, (dirs if cand is None else dirs[cand]) @ R

    def prefetch(self, cam: dict, pose_key: tuple, frame: FrameLights, now: tuple | None = None,
                 lights_now: FrameLights | None = None) -> None:
        """With a ray worker, start tracing the next frame (camera `cam` at `pose_key`, lights
        `frame`) while this one is made: its primary hits and the shadow rays of its lights that
        will need them (all that are on, or with texel shadows the ones not on at the same
        position in `lights_now`, the frame at pose `now`). `run` takes the result when it
        reaches that pose, and traces whatever else it needs itself."""
        if self.worker is None or pose_key == now or pose_key in self._ahead:
            return
        self.cancel(keep=now)  # a trace for any other pose will not be used
        lights = frame.lights
        on, keys = _lights_on(frame)
        if self.texel_shadows is not None and lights_now is not None:
            held = set(_lights_on(lights_now)[1])
            pick = [i for i, key in enumerate(keys) if key not in held]
        else:
            pick = list(range(len(keys)))
        idx = [on[i] for i in pick]
        centre, cand, dirs = self._primary(cam)
        ticket = self.worker.submit("trace", centre[None], dirs, self.nthreads, self.mesh_normals, lights.pos[idx],
                                    lights.is_point[idx], self.shadow_offset)
        self._ahead[pose_key] = ([keys[i] for i in pick], ticket, centre, cand, dirs)

    def cancel(self, keep: tuple | None = None) -> None:
        """Drop the traces sent ahead that were not used (but the one for pose `keep`)."""
        for key in [k for k in self._ahead if k != keep]:
            self.worker.drop(self._ahead.pop(key)[1])

    def _candidates(self, cam: dict, R: np.ndarray, centre: np.ndarray) -> np.ndarray | None:
        """Pixels inside the image rectangle of one of the mesh's cell boxes
        (`MeshCaster.cell_boxes`; a pinhole camera with every box in front), or None: every
        pixel. Rays outside them cannot hit the mesh."""
        if any(float(v) != 0.0 for v in (cam.get("distortion") or [])):
            return None
        boxes = self.caster.cell_boxes()
        corners = boxes[:, _CORNERS, np.arange(3)]  # (K, 8, 3)
        pc = (corners - centre) @ R.T
        if np.any(pc[..., 2] <= 1e-6):
            return None
        u = cam["fx"] * pc[..., 0] / pc[..., 2] + cam["cx"]
        v = cam["fy"] * pc[..., 1] / pc[..., 2] + cam["cy"]
        w, h = int(cam["width"]), int(cam["height"])
        x0 = np.maximum(0, np.floor(u.min(1)).astype(np.int64) - 1)
        x1 = np.minimum(w - 1, np.ceil(u.max(1)).astype(np.int64) + 1)
        y0 = np.maximum(0, np.floor(v.min(1)).astype(np.int64) - 1)
        y1 = np.minimum(h - 1, np.ceil(v.max(1)).astype(np.int64) + 1)
        mask = np.zeros((h, w), bool)
        for a, b, c, d in zip(y0.tolist(), y1.tolist(), x0.tolist(), x1.tolist()):
            if a <= b and c <= d:
                mask[a:b + 1, c:d + 1] = True
        return np.flatnonzero(mask)

    def _camera_dirs(self, cam: dict) -> np.ndarray:
        key = tuple(float(cam[k]) for k in ("width", "height", "fx", "fy", "cx", "cy")) + \
            tuple(float(v) for v in (cam.get("distortion") or []))
        if key not in self._dirs:
            ident = dict(cam, R=np.eye(3).tolist(), t=[0.0, 0.0, 0.0])
            self._dirs = {key: camera_rays(ident)[1]}
        return self._dirs[key]

    def run(self, cam: dict, pose_key: tuple, frame: FrameLights) -> Geometry:
        t0 = time.perf_counter()
        c0 = time.thread_time()
        traced = {}
        if pose_key != self._pose:
            if pose_key in self._ahead:
                traced_keys, ticket, centre, cand, dirs = self._ahead.pop(pose_key)
                hits, v = self.worker.result(ticket)
                traced = {key: v[:, col] for col, key in enumerate(traced_keys)} if v is not None else {}
            else:
                centre, cand, dirs = self._primary(cam)
                hits = self._query("cast_hits", centre[None], dirs, self.nthreads, smooth=self.mesh_normals)
            d = dirs[hits["pix"]]
            if cand is not None:
                hits["pix"] = cand[hits["pix"]]
            o = np.broadcast_to(centre, d.shape)
            hits["points"] = o + hits["t"][:, None] * d
            rays = {"origins": torch.from_numpy(np.ascontiguousarray(o, np.float32)),
                    "dirs": torch.from_numpy(d.astype(np.float32)),
                    "t_hit": torch.from_numpy(hits["t"].astype(np.float32)),
                    "normals": torch.from_numpy(hits["normal"].astype(np.float32)),
                    "prim": torch.from_numpy(hits["prim"]), "uv": torch.from_numpy(hits["uv"])}
            if self.texture is not None:
                rays["texel_ids"], rays["texel_w"] = self.texture.lookup(rays["prim"], rays["uv"])
                rays["side"] = hits["side"] = torch.from_numpy(self.caster.side(hits["prim"], hits["geom"]))
            if self.need_near_far:
                near, far = self.caster.near_far(o, d, self.bbox_margin)
                rays["near"], rays["far"] = torch.from_numpy(near.astype(np.float32)), torch.from_numpy(far.astype(np.float32))
            hits["rays"] = rays
            prepared = self.prepare(rays) if self.prepare is not None and len(hits["pix"]) else None
            self._pose, self._hits, self._vis = pose_key, hits, {}
        else:
            prepared = None
        hits = self._hits
        vis = {}
        lights = frame.lights
        todo = []
        on, keys = _lights_on(frame)
        texel = {}
        if self.texel_shadows is not None and len(hits["pix"]):
            need = {key for key in keys if key not in self._vis}
            texel = self.texel_shadows.lookup(keys, lights.pos[on], lights.is_point[on], need)
        for k, key in zip(on, keys):
            if key in self._vis:
                vis[key] = self._vis[key]
            elif key in texel:
                ids, w = hits["rays"]["texel_ids"], hits["rays"]["texel_w"]
                v = torch.take(texel[key], hits["side"][:, None] * texel[key].shape[1] + ids)  # (R, 3), the hit's side
                vis[key] = (v * w).sum(1)
            elif key in traced:
                vis[key] = torch.from_numpy(np.ascontiguousarray(traced[key]))
            else:
                todo.append((k, key))
        if todo and len(hits["pix"]):
            idx = [k for k, _ in todo]
            v = self._visibility(hits["points"], hits["normal"], lights.pos[idx], lights.is_point[idx],
                                 self.shadow_offset, nthreads=self.nthreads)
            for col, (_, key) in enumerate(todo):
                vis[key] = torch.from_numpy(np.ascontiguousarray(v[:, col]))
        elif todo:
            for _, key in todo:
                vis[key] = torch.zeros(0)
        self._vis = vis  # lights that moved or went off are forgotten
        w, h = int(cam["width"]), int(cam["height"])
        return Geometry(pose_key, w, h, hits["pix"], hits["rays"], vis, prepared, time.perf_counter() - t0, t0,
                        time.thread_time() - c0)


@dataclass
class _State:
    pose_key: tuple
    rays: dict
    march: dict
    surf: dict
    refined: int = 0
    responses: dict = field(default_factory=dict)
    refine_slice: slice | None = None


class NeuralPass:
    def __init__(self, model, extra: dict, student=None, device: str = "cpu", mixed_precision: bool = True,
                 mode: str = "full", refine_rays: int = 8192, early_stop: float = 1e-4, caster: MeshCaster | None = None):
        if mode not in MODES:
            raise ValueError(f"mode {mode!r} is not one of {MODES}")
        if mode != "full" and student is None:
            raise ValueError(f"mode {mode!r} needs a student")
        self.model, self.extra, self.student = model, extra, student
        self.device, self.mode, self.refine_rays, self.early_stop = device, mode, refine_rays, early_stop
        self.amp = device.startswith("cuda") and mixed_precision
        self.samples = extra["samples"] if extra.get("mesh_guided", True) else extra["uniform_samples"]
        self._state: _State | None = None
        # The unlit ablation reads the composited feature itself, which baking drops.
        self.baked = (BakedStudent.of(student, model, caster)
                      if student is not None and caster is not None and model.spec.use_lighting else None)

    def _autocast(self):
        return torch.autocast(device_type="cuda", dtype=torch.float16, enabled=self.amp)

    def _full_march(self, rays: dict) -> dict:
        return self.model.march(rays, self.samples, self.extra["half_width"], False,
                                self.extra.get("mesh_guided", True), None, self.early_stop)

    def prepare(self, rays: dict) -> tuple[dict, dict] | None:
        """The baked student's surface state for a new pose's hits (thread-safe: reads only the
        baked table); None where the neural pass must make its own."""
        if self.mode == "full" or self.baked is None:
            return None
        with torch.no_grad(), self._autocast():
            return self.baked.surface({k: v.to(self.device, non_blocking=True) for k, v in rays.items()}, self.model)

    def _surface(self, rays: dict, use_student: bool) -> tuple[dict, dict]:
        if use_student and self.baked is not None:
            return self.baked.surface(rays, self.model)
        march = self.student.march(rays) if use_student else self._full_march(rays)
        march = {k: v for k, v in march.items() if k in ("acc", "h", "depth")}
        return march, self.model.surface(rays, march)

    def _shade(self, state: _State, lights: dict, vis: torch.Tensor, sl=slice(None)) -> torch.Tensor:
        rays = {k: v[sl] for k, v in state.rays.items()}
        march = {k: v[sl] for k, v in state.march.items()}
        surf = {k: v[sl] for k, v in state.surf.items()}
        return self.model.responses(rays, march, surf, lights, vis[sl])["total"].float()

    def _refine(self, state: _State) -> None:
        n = state.rays["t_hit"].shape[0]
        a, b = state.refined, min(n, state.refined + self.refine_rays)
        if a >= b:
            return
        sl = slice(a, b)
        rays = {k: v[sl] for k, v in state.rays.items()}
        march, surf = self._surface(rays, use_student=False)
        for k, v in march.items():
            if k in state.march:  # the baked student keeps no composited feature
                state.march[k][sl] = v.to(state.march[k].dtype)
        for k, v in surf.items():
            if k in state.surf:
                state.surf[k][sl] = v.to(state.surf[k].dtype)
        state.refined = b
        state.refine_slice = sl  # the cached responses of these rows are recomputed below

    def run(self, geo: Geometry, frame: FrameLights, display: bool = False) -> tuple[torch.Tensor | np.ndarray, dict]:
        """Linear image (H, W, 3) float32 on the device (`display`: 8-bit sRGB on the host,
        encoded at the garment's pixels only), and what was done."""
        dev = self.device
        info = {"refined": None}
        with torch.no_grad(), self._autocast():
            state = self._state
            if state is None or state.pose_key != geo.pose_key:
                rays = {k: v.to(dev, non_blocking=True) for k, v in geo.rays.items()}
                if geo.prepared is not None and self.mode != "full":
                    march, surf = geo.prepared
                else:
                    march, surf = self._surface(rays, use_student=self.mode != "full")
                state = self._state = _State(geo.pose_key, rays, march, surf)
            elif self.mode == "progressive":
                self._refine(state)
            n = state.rays["t_hit"].shape[0]
            sl = state.refine_slice
            lights, weights = frame.lights, frame.weights
            on, keys = _lights_on(frame)
            todo = [i for i, key in enumerate(keys) if key not in state.responses]
            if n:
                lt = lights.torch(dev)
                if todo:
                    idx = [on[i] for i in todo]
                    sub = {k: v[idx] for k, v in lt.items()}
                    vis = torch.stack([geo.vis[keys[i]] for i in todo], 1).to(dev)
                    resp = self._shade(state, sub, vis)
                    for col, i in enumerate(todo):
                        state.responses[keys[i]] = resp[:, col]
                if sl is not None:
                    stale = [i for i in range(len(keys)) if i not in todo]
                    if stale:
                        idx = [on[i] for i in stale]
                        sub = {k: v[idx] for k, v in lt.items()}
                        vis = torch.stack([geo.vis[keys[i]] for i in stale], 1).to(dev)
                        resp = self._shade(state, sub, vis, sl)
                        for col, i in enumerate(stale):
                            state.responses[keys[i]][sl] = resp[:, col]
                state.refine_slice = None
                state.responses = {key: state.responses[key] for key in keys}
                if self.model.spec.use_lighting:
                    colour = torch.zeros(n, 3, device=dev)
                    w = torch.from_numpy(weights).to(dev)
                    for k, key in zip(on, keys):
                        colour += w[k] * state.responses[key]
                else:
                    colour = self.model.unlit_colour(state.rays, state.march, state.surf).float()
            if self.mode == "progressive":
                info["refined"] = state.refined / max(n, 1)
            if display:
                image = np.zeros((geo.height * geo.width, 3), np.uint8)  # the background is black in sRGB too
                if n:
                    image[geo.pix] = to_srgb8(colour)
                return image.reshape(geo.height, geo.width, 3), info
            image = torch.zeros(geo.height * geo.width, 3, device=dev)
            if n:
                image[torch.from_numpy(geo.pix).to(dev)] = colour
        return image.reshape(geo.height, geo.width, 3), info


def to_srgb8(image: torch.Tensor) -> np.ndarray:
    """Linear float colours (any shape, last axis RGB) → 8-bit sRGB on the host (what a viewer
    displays)."""
    x = image.clamp(0, 1)
    x = torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp(min=0.0031308) ** (1 / 2.4) - 0.055)
    return (x * 255.0 + 0.5).to(torch.uint8).cpu().numpy()


@dataclass
class FrameRecord:
    index: int
    time: float
    frame_ms: float
    """Since the previous frame was ready (the first: since the run started)."""
    latency_ms: float
    """From the start of the frame's geometry pass to its image being ready."""
    geometry_ms: float
    neural_ms: float
    refined: float | None = None
    geometry_cpu_ms: float = 0.0
    """CPU time of the geometry pass's thread (Embree single-threaded in it)."""
    neural_cpu_ms: float = 0.0
    """CPU time of the calling thread for the neural pass (torch with `neural_threads` = 1)."""


class Renderer:
    """Renders frames of (camera path, lighting timeline) through the two passes."""

    def __init__(self, model, extra: dict, caster: MeshCaster, intensities: dict, student=None, device: str = "cpu",
                 mode: str = "full", mixed_precision: bool = True, overlap: bool = True, refine_rays: int = 8192,
                 neural_threads: int = 1):
        self.neural = NeuralPass(model, extra, student, device, mixed_precision, mode, refine_rays, caster=caster)
        # With overlap, the geometry thread also blends the baked student's texels for a new pose.
        # With overlap, the ray queries run in a child process (Open3D holds the GIL while it traces).
        self.geometry = GeometryPass(caster, extra["shadow_offset"], extra["bbox_margin"],
                                     not extra.get("mesh_guided", True), nthreads=1 if overlap else 0,
                                     prepare=self.neural.prepare if overlap else None,
                                     texture=student.texture if student is not None and mode != "full" else None,
                                     mesh_normals=mode != "student" or self.neural.baked is None,
                                     worker=worker_for(caster) if overlap else None)
        self.intensities = intensities
        self.overlap = overlap
        self.neural_threads = neural_threads
        self.device = device

    def render(self, path, timeline, times, on_frame=None, display: bool = True) -> list[FrameRecord]:
        """Render the frames at `times`; `on_frame(index, image)` gets each frame (8-bit sRGB when
        `display`, else the linear float tensor) as soon as it is ready."""
        old_threads = torch.get_num_threads()
        if self.neural_threads > 0:
            torch.set_num_threads(self.neural_threads)
        records: list[FrameRecord] = []

        def geometry(i):
            t = float(times[i])
            key, frame = path.pose_key(t), timeline.at(t, self.intensities)
            if pool and i + 1 < len(times):  # the ray worker traces the next frame meanwhile
                t1 = float(times[i + 1])
                self.geometry.prefetch(path.at(t1), path.pose_key(t1), timeline.at(t1, self.intensities), key, frame)
            return self.geometry.run(path.at(t), key, frame)

        pool = ThreadPoolExecutor(max_workers=1) if self.overlap else None
        try:
            last = time.perf_counter()
            pending = pool.submit(geometry, 0) if pool else None
            for i in range(len(times)):
                geo = pending.result() if pool else geometry(i)
                if pool and i + 1 < len(times):
                    pending = pool.submit(geometry, i + 1)
                t_n = time.perf_counter()
                c_n = time.thread_time()
                frame = timeline.at(float(times[i]), self.intensities)
                out, info = self.neural.run(geo, frame, display)
                if self.device.startswith("cuda"):
                    torch.cuda.synchronize()
                now = time.perf_counter()
                records.append(FrameRecord(i, float(times[i]), 1000 * (now - last), 1000 * (now - geo.started),
                                           1000 * geo.seconds, 1000 * (now - t_n), info["refined"],
                                           1000 * geo.cpu_seconds, 1000 * (time.thread_time() - c_n)))
                last = now
                if on_frame is not None:
                    on_frame(i, out)
                    last = time.perf_counter()  # writing files is not part of the frame time
        finally:
            if pool:
                pool.shutdown(wait=True)
            self.geometry.cancel()
            torch.set_num_threads(old_threads)
        return records


def summarise(records: list[FrameRecord]) -> dict:
    ms = np.array([r.frame_ms for r in records], np.float64)
    lat = np.array([r.latency_ms for r in records], np.float64)
    total = ms.sum() / 1000.0
    return {"frames": len(records), "fps": len(records) / total if total > 0 else float("nan"),
            "frame_ms": [round(float(v), 3) for v in ms], "latency_ms": [round(float(v), 3) for v in lat],
            "latency_ms_p50": float(np.percentile(lat, 50)), "latency_ms_p95": float(np.percentile(lat, 95)),
            "frame_ms_p50": float(np.percentile(ms, 50)), "frame_ms_p95": float(np.percentile(ms, 95))}
