"""The relightable garment field (c, σ) = F(x, d, m, ℓ).

The shell's centre is the mesh hit moved along the ray by a learned displacement u(p)/|n·d|
(a coarse hash grid over the mesh points, zero at the start): the mesh is a few millimetres
off the cloth, and without it every view would read the texture at a different cloth point.

Per sample x (a few per ray, in a shell around the mesh): encoding (hash grid or sinusoidal,
with the collision-free surface grid's features beside it, `surface_grid`) → density MLP →
σ = trunc_exp(raw) and a geometry/texture feature h. Features are composited along the ray
with the volume-rendering weights (deferred shading: the heads then run once per ray instead of
once per sample, which is what makes the per-light shading affordable on the CPU).

Per ray, from the composited feature h̄:
- material: a softmax assignment a = softmax(A h̄) over the K material codes (one per manifest
  material), m = Σ a_k code_k, γ = Σ a_k γ_k (material-dependent indirect weight);
- appearance head [h̄, m] → albedo, F0 (RGB), anisotropic GGX roughness (α_t, α_b), sheen colour,
  and a normal tilt in the tangent frame of the base normal (the normals stage's maps baked onto
  the surface, `normal_bake`; the mesh normal where none saw it);
- for every light ℓ = (position or direction, RGB intensity): c_dir = BRDF·cos · I/r² · V
  (V: shadow ray against the mesh), and c_indir = softplus(N([h̄, m, light direction and
  distance in the local frame, SH(view direction in the local frame)])) · I/r² (no shadowing);
  response = exposure · opacity · (c_dir + γ c_indir). A light pattern's colour is the
  weight-sum of the responses (light transport is linear), so any pattern, light position and
  colour can be rendered, not only the OLAT set.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn
from torch.nn import functional as F

from . import normal_bake
from .encoding import FrequencyEncoding, HashGrid, sh_dim, sh_encode
from .render import composite, interval_samples, shell_samples, trunc_exp
from .shading import brdf_cos_local, light_geometry, tangent_frame
from .surface_grid import SurfaceGrid


@dataclass
class FieldSpec:
    """Architecture of a field; stored in the checkpoint so that `load_model` can rebuild it."""

    bbox_min: list
    bbox_max: list
    n_materials: int = 1
    encoding: str = "hash"
    levels: int = 12
    features: int = 2
    log2_table: int = 16
    base_resolution: int = 16
    max_resolution: int = 1024
    frequencies: int = 10
    hidden: int = 64
    geo_features: int = 15
    material_dim: int = 8
    sh_degree: int = 2
    indirect_hidden: int = 32
    max_normal_tilt: float = 0.6
    density_bias: float = 0.0
    """Added to the raw density: its exp is the initial σ (an opaque shell from the first step)."""
    max_displacement: float = 0.0
    """Largest learned surface correction u (world units) along the surface normal; 0 = off. A
    ray's shell moves by u/|n·d|, |n·d| clamped at 0.3."""
    displacement_resolution: int = 128
    """Finest grid resolution of the displacement field (a coarse, smooth field)."""
    use_lighting: bool = True
    use_material: bool = True
    material_names: list = field(default_factory=list)
    appearance_codes: int = 0
    """Without lighting: one learned appearance code per training pattern (0 = none), as
    nerfstudio's per-image appearance embedding; renders use their mean."""
    appearance_dim: int = 16
    shading_cell: float = 0.0
    """Cell side (world units) of the normal bake the base shading normal is read from; 0: the
    mesh normal."""
    shading_cells: int = 0
    """Cells the normal bake holds (its buffers' size)."""
    surface_cell: float = 0.0
    """Cell side (world units) of the collision-free surface feature grid (`surface_grid`), whose
    features join the hash grid's; 0: none."""
    surface_cells: int = 0
    """Cells the surface grid holds (its table's rows)."""
    surface_features: int = 8
    """Features per surface grid cell."""

    def to_json(self) -> dict:
        return asdict(self)


APPEARANCE_OUT = 3 + 3 + 2 + 3 + 2  # albedo, f0, alpha_t/b, sheen, normal tilt


class GarmentField(nn.Module):
    def __init__(self, spec: FieldSpec, material_init: torch.Tensor | None = None):
        super().__init__()
        self.spec = spec
        self.register_buffer("bbox_min", torch.tensor(spec.bbox_min, dtype=torch.float32))
        self.register_buffer("bbox_size", (torch.tensor(spec.bbox_max, dtype=torch.float32)
                                           - torch.tensor(spec.bbox_min, dtype=torch.float32)).clamp(min=1e-6))
        if spec.encoding == "hash":
            self.encoder = HashGrid(spec.levels, spec.features, spec.log2_table, spec.base_resolution,
                                    spec.max_resolution)
        elif spec.encoding == "frequency":
            self.encoder = FrequencyEncoding(spec.frequencies)
        else:
            raise ValueError(f"unknown encoding {spec.encoding!r}")
        self.surface_grid = (SurfaceGrid(spec.surface_cells, spec.surface_features, spec.surface_cell)
                             if spec.surface_cell > 0 else None)
        g, hdim, k, dm = spec.geo_features, spec.hidden, spec.n_materials, spec.material_dim
        enc_dim = self.encoder.out_dim + (self.surface_grid.out_dim if self.surface_grid is not None else 0)
        self.density_net = nn.Sequential(nn.Linear(enc_dim, hdim), nn.ReLU(), nn.Linear(hdim, 1 + g))
        self.assign = nn.Linear(g, k)
        codes = material_init if material_init is not None else torch.randn(k, dm) * 0.1
        self.codes = nn.Parameter(codes.float().clone())
        self.gamma_logit = nn.Parameter(torch.full((k,), -2.0))
        self.appearance = nn.Sequential(nn.Linear(g + dm, hdim), nn.ReLU(), nn.Linear(hdim, hdim), nn.ReLU(),
                                        nn.Linear(hdim, APPEARANCE_OUT))
        sh = sh_dim(spec.sh_degree)
        # The indirect MLP's first layer is split into a per-ray part and a per-light part, so that
        # the (rays × lights) work is one small matmul and an add (no concatenated copy).
        self.indirect_ray = nn.Linear(g + dm + sh, spec.indirect_hidden)
        self.indirect_light = nn.Linear(4, spec.indirect_hidden, bias=False)
        self.indirect = nn.Sequential(nn.ReLU(), nn.Linear(spec.indirect_hidden, 3))
        na = spec.appearance_dim if spec.appearance_codes > 0 else 0
        self.unlit = nn.Sequential(nn.Linear(g + dm + sh + na, hdim), nn.ReLU(), nn.Linear(hdim, 3))
        if na:
            self.pattern_codes = nn.Parameter(torch.zeros(spec.appearance_codes, na))
        self.log_exposure = nn.Parameter(torch.zeros(()))
        # The normal bake (`normal_bake`, on the grid from `bbox_min`): sorted cell keys and their
        # mean normals.
        self.register_buffer("shade_keys", torch.zeros(spec.shading_cells, dtype=torch.int64))
        self.register_buffer("shade_vectors", torch.zeros(spec.shading_cells, 3))
        if spec.max_displacement > 0:
            # The mesh is a few mm off the cloth: each view then reads the texture at a different
            # cloth point. A smooth scalar field u(p) moves the sampled surface u/|n·d| along
            # every ray (u > 0: behind the mesh), learned from multi-view consistency.
            self.disp_encoder = HashGrid(6, 2, 15, 16, spec.displacement_resolution)
            self.disp_head = nn.Linear(self.disp_encoder.out_dim, 1)
            with torch.no_grad():
                self.disp_head.bias.zero_()
        with torch.no_grad():
            bias = self.appearance[-1].bias
            bias.zero_()
            bias[3:6] = -3.0  # F0 ≈ 0.05: dielectric cloth
            bias[8:11] = -4.0  # little sheen until the data asks for it
            self.indirect[-1].bias.fill_(-4.0)

    # -- per sample -------------------------------------------------------------------------

    def density(self, x: torch.Tensor, half_width: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """σ (n,) and feature h (n, G) at world points (n, 3)."""
        u = (x - self.bbox_min) / self.bbox_size
        enc = self.encoder(u)
        if self.surface_grid is not None:
            enc = torch.cat([enc, self.surface_grid(x, self.bbox_min).to(enc.dtype)], dim=-1)
        out = self.density_net(enc)
        return trunc_exp(out[:, 0] + self.spec.density_bias), out[:, 1:]

    # -- per ray ----------------------------------------------------------------------------

    def march(self, rays: dict, n_samples: int, half_width: float, jitter: bool, mesh_guided: bool = True,
              generator: torch.Generator | None = None, early_stop: float = 0.0):
        """Samples, densities and composited features of a batch of rays."""
        o, d = rays["origins"], rays["dirs"]
        if mesh_guided:
            t_surf = rays["t_hit"] + self.displacement(rays)
            t, delta = shell_samples(t_surf, n_samples, half_width, jitter, generator)
        else:
            t, delta = interval_samples(rays["near"], rays["far"], n_samples, jitter, generator)
        r, n = t.shape
        if early_stop > 0 and not torch.is_grad_enabled():
            return self._march_early(o, d, t, delta, early_stop)
        x = o[:, None, :] + t[..., None] * d[:, None, :]
        sigma, h = self.density(x.reshape(-1, 3))
        sigma, h = sigma.reshape(r, n), h.reshape(r, n, -1)
        weights, acc, h_bar = composite(sigma, delta, h)
        t_bar = (weights * t).sum(-1)
        return {"weights": weights, "acc": acc, "h": h_bar / acc[:, None].clamp(min=1e-4),
                "depth": t_bar / acc.clamp(min=1e-4), "t": t}

    def displacement(self, rays: dict) -> torch.Tensor:
        """Per ray, the learned shift (R,) of the surface along the ray from the mesh hit."""
        if self.spec.max_displacement <= 0:
            return torch.zeros_like(rays["t_hit"])
        p = rays["origins"] + rays["t_hit"][:, None] * rays["dirs"]
        raw = self.disp_head(self.disp_encoder((p - self.bbox_min) / self.bbox_size))[:, 0]
        u = self.spec.max_displacement * torch.tanh(raw)
        cos = (rays["normals"] * rays["dirs"]).sum(-1).abs().clamp(min=0.3)
        return u / cos

    def _march_early(self, o, d, t, delta, eps):
        """Inference: samples are evaluated front to back only on rays whose transmittance is
        still above `eps` (early ray termination)."""
        r, n = t.shape
        g = self.spec.geo_features
        log_t = torch.zeros(r, device=o.device)
        h_acc = torch.zeros(r, g, device=o.device)
        depth = torch.zeros(r, device=o.device)
        acc = torch.zeros(r, device=o.device)
        log_eps = math.log(eps)
        for i in range(n):
            active = torch.nonzero(log_t > log_eps).squeeze(1)
            if active.numel() == 0:
                break
            x = o[active] + t[active, i:i + 1] * d[active]
            sigma, h = self.density(x)
            tau = (torch.nan_to_num(sigma.float()).clamp(0, 1e10) * delta[active, i]).clamp(max=1e4)
            w = torch.exp(log_t[active]) * -torch.expm1(-tau)
            h_acc[active] += w[:, None] * h.float()
            depth[active] += w * t[active, i]
            acc[active] += w
            log_t[active] = log_t[active] - tau
        return {"weights": None, "acc": acc, "h": h_acc / acc[:, None].clamp(min=1e-4),
                "depth": depth / acc.clamp(min=1e-4), "t": t}

    def materials(self, h: torch.Tensor, code_override: torch.Tensor | None = None):
        logits = self.assign(h)
        a = torch.softmax(logits, dim=-1)
        codes = self.codes if code_override is None else code_override
        if not self.spec.use_material:
            return a, torch.zeros(h.shape[0], codes.shape[1], device=h.device), torch.sigmoid(self.gamma_logit[:1]).expand(h.shape[0])
        return a, a @ codes, a @ torch.sigmoid(self.gamma_logit)

    def surface(self, rays: dict, march: dict, code_override=None) -> dict:
        """BRDF parameters and the shading frame of every ray."""
        base = self.base_normals(rays["origins"] + rays["t_hit"][:, None] * rays["dirs"], rays["normals"])
        return self.shading_frame(base, self.surface_params(march["h"], code_override))

    def set_normal_bake(self, keys: torch.Tensor, vectors: torch.Tensor) -> None:
        """Install a normal bake (`normal_bake.bake` on the grid from `bbox_min`, cell
        `spec.shading_cell`)."""
        self.spec.shading_cells = int(keys.numel())
        self.shade_keys = keys.to(self.shade_keys.device, torch.int64)
        self.shade_vectors = vectors.to(self.shade_vectors.device, torch.float32)

    def set_surface_cells(self, keys: torch.Tensor) -> None:
        """Install the surface grid's sorted cell keys (`surface_grid.occupied_cells` on the grid
        from `bbox_min`, cell `spec.surface_cell`, `spec.surface_cells` of them)."""
        self.surface_grid.set_keys(keys)

    def base_normals(self, points: torch.Tensor, mesh_normals: torch.Tensor) -> torch.Tensor:
        """The normal the shading tilt starts from at surface points (R, 3): the normal bake's
        where it has one (`normal_bake.lookup`), else `mesh_normals` (R, 3, facing the viewer)."""
        if self.spec.shading_cell <= 0 or self.shade_keys.numel() == 0:
            return mesh_normals
        return normal_bake.lookup(self.shade_keys, self.shade_vectors, self.spec.shading_cell, self.bbox_min,
                                  points, mesh_normals)

    def surface_params(self, h: torch.Tensor, code_override=None) -> dict:
        """What a surface point's composited feature h decides, whatever the view and the lights:
        material assignment and code, γ, BRDF parameters, the normal's tilt from the mesh
        normal, and `ray_code`, the view-independent part of the indirect MLP's first layer. The
        real-time student bakes these per texel."""
        a, m, gamma = self.materials(h, code_override)
        out = self.appearance(torch.cat([h, m], dim=-1))
        k = h.shape[1] + m.shape[1]
        ray_code = F.linear(torch.cat([h, m], dim=-1), self.indirect_ray.weight[:, :k], self.indirect_ray.bias)
        params = {"assign": a, "m": m, "gamma": gamma,
                  "albedo": torch.sigmoid(out[:, 0:3]) * 0.95, "f0": torch.sigmoid(out[:, 3:6]),
                  "alpha_t": 0.02 + 0.98 * torch.sigmoid(out[:, 6:7]),
                  "alpha_b": 0.02 + 0.98 * torch.sigmoid(out[:, 7:8]),
                  "sheen": torch.sigmoid(out[:, 8:11]) * 1.5,
                  "tilt": torch.tanh(out[:, 11:13]) * self.spec.max_normal_tilt, "ray_code": ray_code}
        if self.training:  # the saturation penalty of training reads the raw head outputs
            params["logits"] = out
        return params

    def shading_frame(self, mesh_normals: torch.Tensor, params: dict) -> dict:
        """`params` plus the shading normal (the mesh normal tilted by `tilt`) and its tangents."""
        t0, b0 = tangent_frame(mesh_normals)
        tilt = params["tilt"]
        n = F.normalize(mesh_normals + tilt[:, :1] * t0 + tilt[:, 1:2] * b0, dim=-1)
        t, b = tangent_frame(n)
        return {**params, "normal": n, "tangent": t, "bitangent": b}

    def responses(self, rays: dict, march: dict, surf: dict, lights: dict, visibility: torch.Tensor) -> dict:
        """Per-light linear responses (R, L, 3): direct, indirect and their exposed sum."""
        points = rays["origins"] + march["depth"][:, None] * rays["dirs"]
        dirs, dist, falloff = light_geometry(points, lights["pos"], lights["is_point"])
        v = -rays["dirs"]
        n, t, b = surf["normal"], surf["tangent"], surf["bitangent"]
        irr = falloff[..., None] * lights["intensity"][None]  # (R, L, 3)
        frame = torch.stack([n, t, b], dim=-1)
        local_l = torch.bmm(dirs, frame)  # (R, L, 3) in (n, t, b)
        local_v = torch.bmm(v[:, None, :], frame)  # (R, 1, 3)
        direct = brdf_cos_local(surf["albedo"], surf["f0"], surf["alpha_t"], surf["alpha_b"], surf["sheen"],
                                local_l, local_v) * irr * visibility[..., None]
        r, nl = dist.shape
        local_v = local_v[:, 0]
        sh = sh_encode(local_v, self.spec.sh_degree)
        k = self.indirect_ray.weight.shape[1] - sh.shape[1]
        per_ray = surf["ray_code"] + F.linear(sh.to(surf["ray_code"].dtype), self.indirect_ray.weight[:, k:])
        per_light = self.indirect_light(torch.cat([local_l, torch.log(dist.clamp(min=1e-3))[..., None]], dim=-1))
        indirect = F.softplus(self.indirect(per_ray[:, None, :] + per_light)) * irr
        scale = torch.exp(self.log_exposure) * march["acc"][:, None, None]
        total = scale * (direct + surf["gamma"][:, None, None] * indirect)
        return {"direct": direct, "indirect": indirect, "total": total}

    def unlit_colour(self, rays: dict, march: dict, surf: dict, n_patterns: int | None = None) -> torch.Tensor:
        """The field without the lighting input: one colour per ray whatever the pattern (R, 3).
        With appearance codes, while training on their `n_patterns` patterns: a colour per ray and
        pattern (R, P, 3); otherwise the codes' mean (R, 3), as nerfstudio renders a new view."""
        sh = sh_encode(-rays["dirs"], self.spec.sh_degree)
        feats = torch.cat([march["h"], surf["m"], sh], dim=-1)
        if self.spec.appearance_codes <= 0:
            return F.softplus(self.unlit(feats) - 2.0) * march["acc"][:, None]
        codes = self.pattern_codes
        if not (self.training and n_patterns == codes.shape[0]):
            code = codes.mean(dim=0, keepdim=True).to(feats.dtype)
            return F.softplus(self.unlit(torch.cat([feats, code.expand(feats.shape[0], -1)], dim=-1)) - 2.0) \
                * march["acc"][:, None]
        R, P = feats.shape[0], codes.shape[0]
        x = torch.cat([feats[:, None, :].expand(R, P, -1), codes.to(feats.dtype)[None].expand(R, P, -1)], dim=-1)
        return F.softplus(self.unlit(x) - 2.0) * march["acc"][:, None, None]


def pattern_colours(responses: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Colours (R, P, 3) of P patterns from per-light responses (R, L, 3) and weights (P, L, 3):
    c_p = Σ_l w_pl ⊙ response_l — linearity of light transport."""
    return torch.einsum("plc,rlc->rpc", weights.to(responses.dtype), responses)
