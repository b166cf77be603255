"""The distilled student: a small network that reproduces the full field's output at a fraction
of its cost.

The full field evaluates a 8-12 level hash grid and a density MLP at 2-4 samples per ray and
composites their features h̄; then its heads turn h̄ into BRDF parameters and per-light
responses. The garment is static, so the student replaces everything before the heads by a
feature texture on the mesh itself and a small MLP:

- texture: "mesh colours" (Yuksel et al. 2010): every triangle carries a regular lattice of
  `n` segments per edge; lattice points on shared vertices and edges are shared, so the
  texture is continuous across triangles. A ray cast gives the triangle and barycentric
  coordinates of the hit; the feature is the barycentric blend of the 3 lattice points of the
  sub-triangle it falls in (3 gathers per ray, no hashing, one sample per ray);
- MLP: features (C) → hidden → h̄ (G), opacity, depth offset in the sampling shell;
- the full model's own heads (material assignment, appearance, shading, indirect term) then
  run on the student's h̄: they are frozen and shared, so any light position, colour or
  pattern renders as with the full model, and progressive refinement can swap the student's h̄
  for the full field's pixel by pixel.

Distillation: rays of the training cameras (ray cast at `scale` of their resolution;
`distillation_set`), targets from the full field (h̄, opacity, depth, and the per-light responses under the training
lights); loss = feature MSE (normalised by the targets' variance) + opacity and depth MSE +
`w_output` · MSE of √response (a perceptual-ish compression of linear light).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from pipeline.errors import StageInputError

from ..radiance.shading import tangent_frame
from ..raycast import camera_rays
from .camera_path import scaled_camera

STUDENT_FORMAT = 1


class MeshTexture:
    """Lattice texel ids per triangle for `n` segments per edge, and the barycentric lookup."""

    def __init__(self, faces: np.ndarray, n_vertices: int, n: int):
        faces = np.asarray(faces, np.int64)
        self.n = n = max(1, int(n))
        nf = len(faces)
        lattice = np.full((nf, n + 1, n + 1), -1, np.int64)
        lattice[:, 0, 0], lattice[:, n, 0], lattice[:, 0, n] = faces[:, 0], faces[:, 1], faces[:, 2]
        count = n_vertices
        if n > 1:
            # Edges (a→b) of each face: (v0→v1) points (i, 0); (v0→v2) (0, j); (v1→v2) (n−k, k).
            pairs = np.concatenate([faces[:, [0, 1]], faces[:, [0, 2]], faces[:, [1, 2]]])
            lo, hi = pairs.min(1), pairs.max(1)
            uniq, inverse = np.unique(lo * (n_vertices + 1) + hi, return_inverse=True)
            base = count + inverse.reshape(3, nf) * (n - 1)  # (3, F) first interior texel of each edge
            forward = (pairs[:, 0] < pairs[:, 1]).reshape(3, nf)  # the face walks the edge low → high
            count += len(uniq) * (n - 1)
            for k in range(1, n):
                idx = [np.where(forward[e], base[e] + k - 1, base[e] + (n - 1 - k)) for e in range(3)]
                lattice[:, k, 0] = idx[0]
                lattice[:, 0, k] = idx[1]
                lattice[:, n - k, k] = idx[2]
            interior = [(i, j) for i in range(1, n) for j in range(1, n) if i + j < n]
            for m, (i, j) in enumerate(interior):
                lattice[:, i, j] = count + np.arange(nf) * len(interior) + m
            count += nf * len(interior)
        self.lattice = torch.from_numpy(lattice.reshape(nf, -1))
        self.n_texels = int(count)

    def texel_points(self, faces: np.ndarray, vertices: np.ndarray, vertex_normals: np.ndarray):
        """World position (T, 3) and unit smooth normal (T, 3) of every texel (the lattice point's
        barycentric blend of its face's vertices and vertex normals)."""
        n, faces = self.n, np.asarray(faces, np.int64)
        lattice = self.lattice.cpu().numpy().reshape(len(faces), n + 1, n + 1)
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        ok = (i + j) <= n
        bu, bv = i[ok] / n, j[ok] / n  # open3d barycentrics: (1 − u − v) v0 + u v1 + v v2
        ids = lattice[:, ok].reshape(-1)
        w = np.stack([1 - bu - bv, bu, bv], 1)  # (k, 3)
        points = np.zeros((self.n_texels, 3))
        normals = np.zeros((self.n_texels, 3))
        points[ids] = np.einsum("kc,fcd->fkd", w, np.asarray(vertices, np.float64)[faces]).reshape(-1, 3)
        normals[ids] = np.einsum("kc,fcd->fkd", w, np.asarray(vertex_normals, np.float64)[faces]).reshape(-1, 3)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        return points, normals

    def lookup(self, prim: torch.Tensor, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Texel ids (R, 3) and weights (R, 3) at hits (triangle `prim`, open3d barycentrics `uv`:
        point = (1−u−v)·v0 + u·v1 + v·v2)."""
        n = self.n
        uu, vv = uv[:, 0].clamp(0, 1) * n, uv[:, 1].clamp(0, 1) * n
        i0 = torch.floor(uu).clamp(0, n - 1)
        j0 = torch.floor(vv).clamp(0, n - 1)
        over = (i0 + j0) > n - 1  # on the far edge: step back into the last row
        i0 = torch.where(over, (n - 1 - j0).clamp(min=0), i0)
        fu, fv = uu - i0, vv - j0
        # the upper sub-triangle exists only off the far edge; u + v a rounding error above 1
        # must not step past the lattice (its unset entries are -1)
        upper = ((fu + fv) > 1) & ((i0 + j0) < n - 1)
        i0l, j0l = i0.long(), j0.long()
        s = n + 1
        a = i0l * s + j0l
        ids_lower = torch.stack([a, a + s, a + 1], 1)  # (i0,j0), (i0+1,j0), (i0,j0+1)
        ids_upper = torch.stack([a + s + 1, a + 1, a + s], 1)  # (i0+1,j0+1), (i0,j0+1), (i0+1,j0)
        w_lower = torch.stack([1 - fu - fv, fu, fv], 1)
        w_upper = torch.stack([fu + fv - 1, 1 - fu, 1 - fv], 1)
        local = torch.where(upper[:, None], ids_upper, ids_lower)
        w = torch.where(upper[:, None], w_upper, w_lower).clamp(0, 1)
        w = w / w.sum(1, keepdim=True).clamp(min=1e-12)
        ids = torch.take(self.lattice, prim[:, None] * (s * s) + local)
        return ids, w


@dataclass
class StudentSpec:
    n_faces: int
    n_vertices: int
    texels_per_edge: int = 3
    features: int = 16
    hidden: int = 32
    geo_features: int = 15
    half_width: float = 0.01


class Student(nn.Module):
    def __init__(self, spec: StudentSpec, faces: np.ndarray):
        super().__init__()
        self.spec = spec
        self.texture = MeshTexture(faces, spec.n_vertices, spec.texels_per_edge)
        self.table = nn.Parameter(torch.randn(self.texture.n_texels, spec.features) * 0.1)
        self.mlp = nn.Sequential(nn.Linear(spec.features, spec.hidden), nn.ReLU(),
                                 nn.Linear(spec.hidden, spec.geo_features + 2))
        with torch.no_grad():
            self.mlp[-1].bias[spec.geo_features] = 4.0  # opaque at the start

    def to(self, *args, **kwargs):
        out = super().to(*args, **kwargs)
        self.texture.lattice = self.texture.lattice.to(self.table.device)
        return out

    def march(self, rays: dict) -> dict:
        """The full field's `march` output for the rays (needs `prim`, `uv`, `t_hit`): composited
        feature h, opacity acc and depth."""
        ids, w = self.texture.lookup(rays["prim"], rays["uv"])
        f = (self.table[ids] * w[..., None].to(self.table.dtype)).sum(1)
        out = self.mlp(f)
        g = self.spec.geo_features
        acc = torch.sigmoid(out[:, g].float())
        depth = rays["t_hit"] + torch.tanh(out[:, g + 1].float()) * self.spec.half_width
        return {"weights": None, "acc": acc, "h": out[:, :g], "depth": depth, "t": None}


class BakedStudent:
    """The student baked for rendering: its MLP and the field's view-independent heads
    (`surface_params`) evaluated once at every texel, so that a frame only blends the 3 texels
    of each hit (one gather) and builds the shading frame; what depends on the view and the
    lights (BRDF, the indirect term's view and light parts) still runs per pixel.

    Blending outputs rather than features is exact at texels and linear between them, where the
    student proper interpolates features and then applies its MLP: the render stage scores the
    baked student against the full model on the test split."""

    #: per-texel quantities kept (all but the material assignment, which shading never reads);
    #: the shading normal for each side of the cloth, tilted as the field tilts it there
    KEYS = ("acc", "offset", "m", "gamma", "albedo", "f0", "alpha_t", "alpha_b", "sheen", "ray_code",
            "normal_front", "normal_back")

    def __init__(self, student: Student, model, texel_normals: np.ndarray, chunk: int = 65536,
                 texel_points: np.ndarray | None = None):
        self.texture = student.texture
        self.half_width = student.spec.half_width
        g = student.spec.geo_features
        device = student.table.device
        normals = torch.as_tensor(texel_normals, dtype=torch.float32, device=device)
        points = None if texel_points is None else torch.as_tensor(texel_points, dtype=torch.float32, device=device)
        parts: dict[str, list] = {k: [] for k in self.KEYS}
        with torch.no_grad():
            for a in range(0, student.table.shape[0], chunk):
                out = student.mlp(student.table[a:a + chunk])
                params = model.surface_params(out[:, :g].float())
                params["acc"] = torch.sigmoid(out[:, g].float())[:, None]
                params["offset"] = torch.tanh(out[:, g + 1].float())[:, None] * self.half_width
                params["gamma"] = params["gamma"][:, None]
                n0 = normals[a:a + chunk]
                # the field's base shading normal there (its normal bake); the back side's is its
                # negative (the bake turns to whichever side the fallback normal faces)
                n_front = n0 if points is None else model.base_normals(points[a:a + chunk], n0)
                params["normal_front"] = model.shading_frame(n_front, params)["normal"]
                params["normal_back"] = model.shading_frame(-n_front, params)["normal"]
                for k in self.KEYS:
                    parts[k].append(params[k].float())
        self.sizes = {k: parts[k][0].shape[1] for k in self.KEYS}
        self.table = torch.cat([torch.cat(parts[k]) for k in self.KEYS], dim=1).contiguous().to(device)

    @classmethod
    def of(cls, student: Student, model, caster) -> BakedStudent:
        """The bake of `student` with `model`'s heads on `caster`'s mesh (a `MeshCaster`: its
        vertex normals give the texels' normals), made once per (student weights, model, mesh)."""
        key = (id(model), id(caster), student.table._version, student.table.data_ptr())
        cached = getattr(student, "_baked", None)
        if cached is None or cached[0] != key:
            points, normals = student.texture.texel_points(caster.faces, caster.vertices, caster.vertex_normals)
            cached = (key, cls(student, model, normals, texel_points=points))
            student._baked = cached
        return cached[1]

    def surface(self, rays: dict, model) -> tuple[dict, dict]:
        """(march, surf) of the hits in `rays` (`prim`, `uv`, `t_hit`, and `side`: 0 where the
        camera sees the side the mesh's normals point to, `MeshCaster.side`), as the full field's
        `march` and `surface` would give them; `texel_ids`, `texel_w` when the geometry pass
        looked them up."""
        if "texel_ids" in rays:  # the geometry pass looked them up already
            ids, w = rays["texel_ids"], rays["texel_w"]
        else:
            ids, w = self.texture.lookup(rays["prim"], rays["uv"])
        # one fused weighted gather (no (R, 3, C) intermediate): on the CPU about 7x faster than
        # an index_select and two addcmuls, and the same sums
        blend = torch.nn.functional.embedding_bag(ids, self.table, per_sample_weights=w.to(self.table.dtype),
                                                  mode="sum")
        vals, a = {}, 0
        for k in self.KEYS:
            vals[k] = blend[:, a:a + self.sizes[k]]
            a += self.sizes[k]
        march = {"acc": vals.pop("acc")[:, 0], "depth": rays["t_hit"] + vals.pop("offset")[:, 0]}
        vals["gamma"] = vals["gamma"][:, 0]
        front, back = vals.pop("normal_front"), vals.pop("normal_back")
        seen_front = (rays["side"] == 0)[:, None]
        n = torch.nn.functional.normalize(torch.where(seen_front, front, back), dim=-1)
        t, b = tangent_frame(n)
        return march, {**vals, "normal": n, "tangent": t, "bitangent": b}


def save_student(path, student: Student, extra: dict) -> None:
    torch.save({"format": STUDENT_FORMAT, "spec": asdict(student.spec), "state": student.state_dict(), "extra": extra},
               path)


def load_student(path, faces: np.ndarray, device: str = "cpu") -> tuple[Student, dict]:
    blob = torch.load(path, weights_only=True, map_location=device)
    if blob.get("format") != STUDENT_FORMAT:
        raise ValueError(f"{path}: unknown student format {blob.get('format')!r}")
    spec = StudentSpec(**blob["spec"])
    if spec.n_faces != len(faces):
        raise ValueError(f"{path}: the student was distilled on a mesh of {spec.n_faces} faces, this one has "
                         f"{len(faces)}; re-run the render stage")
    student = Student(spec, faces)
    student.load_state_dict(blob["state"])
    student.to(device).eval()
    return student, blob["extra"]


@dataclass
class DistilData:
    rays: dict
    """origins, dirs, t_hit, normals, prim, uv (+ near, far): (R, …) tensors on the CPU."""
    h: torch.Tensor
    acc: torch.Tensor
    depth: torch.Tensor
    vis: torch.Tensor
    """(R, L) visibility of the training lights."""
    responses: torch.Tensor
    """(R, L, 3) float16 per-light responses of the full field."""


def distillation_set(model, extra: dict, caster, cams_doc: dict, cams: list, lights, scale: float, device: str,
                     chunk: int = 16384) -> DistilData:
    """The distillation targets: every mesh hit of the cameras `cams` at `scale` of their
    resolution (at least 8 px a side), with the full field's features h̄, opacity, depth and
    per-light responses under `lights` (a `LightTable`) behind their shadow rays."""
    cols = {k: [] for k in ("origins", "dirs", "t_hit", "normals", "prim", "uv", "near", "far", "h", "acc", "depth",
                            "vis", "resp")}
    samples = extra["samples"] if extra.get("mesh_guided", True) else extra["uniform_samples"]
    lt = lights.torch(device)
    for cam_id in cams:
        cam = cams_doc["cameras"][cam_id]
        cam = scaled_camera(cam, max(8, round(cam["width"] * scale)), max(8, round(cam["height"] * scale)))
        o, d = camera_rays(cam)
        hits = caster.cast_hits(o[:1], d)
        pix = hits["pix"]
        if len(pix) == 0:
            continue
        d = d[pix]
        o = o[pix]
        points = o + hits["t"][:, None] * d
        vis = caster.visibility(points, hits["normal"], lights.pos, lights.is_point, extra["shadow_offset"])
        near, far = caster.near_far(o, d, extra["bbox_margin"])
        cam_cols = {"origins": o, "dirs": d, "t_hit": hits["t"], "normals": hits["normal"], "near": near, "far": far}
        for k, v in cam_cols.items():
            cols[k].append(torch.from_numpy(np.asarray(v, np.float32)))
        cols["prim"].append(torch.from_numpy(hits["prim"]))
        cols["uv"].append(torch.from_numpy(hits["uv"]))
        cols["vis"].append(torch.from_numpy(vis.astype(np.float16)))
        with torch.no_grad():
            for a in range(0, len(pix), chunk):
                sl = slice(a, a + chunk)
                rays = {k: cols[k][-1][sl].to(device) for k in ("origins", "dirs", "t_hit", "normals", "near", "far")}
                march = model.march(rays, samples, extra["half_width"], False, extra.get("mesh_guided", True), None,
                                    1e-4)
                march = {k: march[k] for k in ("acc", "h", "depth")}
                surf = model.surface(rays, march)
                resp = model.responses(rays, march, surf, lt, torch.from_numpy(vis[sl]).to(device))["total"]
                cols["h"].append(march["h"].float().cpu())
                cols["acc"].append(march["acc"].float().cpu())
                cols["depth"].append(march["depth"].float().cpu())
                cols["resp"].append(resp.to(torch.float16).cpu())
    if not cols["h"]:
        raise StageInputError("no training camera sees the mesh: nothing to distil the student on")
    cat = {k: torch.cat(v) for k, v in cols.items()}
    rays = {k: cat[k] for k in ("origins", "dirs", "t_hit", "normals", "prim", "uv", "near", "far")}
    return DistilData(rays=rays, h=cat["h"], acc=cat["acc"], depth=cat["depth"], vis=cat["vis"],
                      responses=cat["resp"])


def distil(student: Student, teacher, data: DistilData, lights: dict, steps: int, batch: int, lr: float,
           w_output: float, output_batch: int, seed: int, device: str, half_width: float,
           progress=lambda it, **k: it, log=None) -> dict:
    """Fit the student to the full field's features and responses; returns the loss curve."""
    gen = torch.Generator().manual_seed(seed)
    student.to(device).train()
    teacher.eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam([{"params": [student.table], "lr": lr},
                            {"params": list(student.mlp.parameters()), "lr": lr * 0.3}], betas=(0.9, 0.99))
    h_var = data.h.float().var(0).mean().clamp(min=1e-8)
    n = data.h.shape[0]
    history = []
    t0 = time.perf_counter()
    lt = {k: v.to(device) for k, v in lights.items()}
    for step in progress(range(steps), total=steps, desc="distilling"):
        f = 0.1 ** (step / max(steps, 1))
        for g, base in zip(opt.param_groups, (lr, lr * 0.3)):
            g["lr"] = base * f
        ids = torch.randint(0, n, (batch,), generator=gen)
        rays = {k: v[ids].to(device) for k, v in data.rays.items()}
        march = student.march(rays)
        h_t = data.h[ids].to(device).float()
        loss_feat = ((march["h"].float() - h_t) ** 2).mean() / h_var
        loss_acc = ((march["acc"] - data.acc[ids].to(device)) ** 2).mean()
        loss_depth = (((march["depth"] - data.depth[ids].to(device)) / half_width) ** 2).mean()
        loss = loss_feat + loss_acc + 0.1 * loss_depth
        loss_out = torch.zeros(())
        if w_output > 0 and output_batch > 0:
            sub = slice(0, min(output_batch, batch))
            r_sub = {k: v[sub] for k, v in rays.items()}
            m_sub = {k: (v[sub] if torch.is_tensor(v) else v) for k, v in march.items()}
            surf = teacher.surface(r_sub, m_sub)
            resp = teacher.responses(r_sub, m_sub, surf, lt, data.vis[ids[sub]].to(device).float())["total"].float()
            target = data.responses[ids[sub]].to(device).float()
            loss_out = ((torch.sqrt(resp.clamp(min=0) + 1e-4) - torch.sqrt(target.clamp(min=0) + 1e-4)) ** 2).mean()
            loss = loss + w_output * loss_out * 100.0
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % 50 == 0 or step == steps - 1:
            history.append({"step": step + 1, "seconds": time.perf_counter() - t0, "loss": float(loss.detach()),
                            "feature": float(loss_feat.detach()), "acc": float(loss_acc.detach()),
                            "depth": float(loss_depth.detach()), "output": float(loss_out.detach())})
            if log is not None and step % 500 == 0:
                log(f"distil step {step + 1}/{steps}: loss {float(loss):.4f} (feature {float(loss_feat):.4f}, "
                    f"output {float(loss_out):.5f})")
    student.eval()
    for p in teacher.parameters():
        p.requires_grad_(True)
    return {"seconds": time.perf_counter() - t0, "history": history}


def psnr_db(mse: float) -> float:
    return -10.0 * math.log10(max(mse, 1e-12))
