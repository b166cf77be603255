"""Garment geometry: a dress as a thin two-sided sheet with folds, seams and material regions.

The surface is a surface of revolution about +z (bodice, waist, flared skirt) whose radius is
displaced by seeded fold waves that deepen towards the hem, so each seed drapes differently.
Panels of the skirt, the bodice, a waistband and a hem band are the material regions; panel
boundaries and u = 0 are seams. The surface is a single open sheet, seen from both sides.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TOP_Z = 0.55
"""Height of the neckline (m); the garment hangs down from here."""
HEIGHT = 1.1
"""Neckline-to-hem length (m)."""
SKIRT_PANELS = 8
REGION_SLOTS = ("bodice", "waistband", "panel_a", "panel_b", "hem")
REGION_BOUNDS = (0.27, 0.33, 0.9)
"""v where the bodice ends, the waistband ends and the hem band starts."""

# Radius profile: (v, radius in m) control points, blended with smoothstep between them.
_PROFILE = ((0.0, 0.115), (0.12, 0.15), (0.27, 0.118), (0.33, 0.122), (0.5, 0.2), (1.0, 0.42))


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _profile(v):
    v = np.clip(np.asarray(v, dtype=np.float64), 0.0, 1.0)
    out = np.full_like(v, _PROFILE[-1][1])
    for (v0, r0), (v1, r1) in zip(_PROFILE, _PROFILE[1:]):
        inside = (v >= v0) & (v <= v1)
        out = np.where(inside, r0 + (r1 - r0) * _smoothstep((v - v0) / (v1 - v0)), out)
    return out


@dataclass(frozen=True)
class Drape:
    """Seeded fold waves: radius offset = fold_amp(v) · Σ a_k sin(2π f_k u + φ_k + c_k v)."""

    freqs: np.ndarray
    amps: np.ndarray
    phases: np.ndarray
    twists: np.ndarray
    amplitude: float
    sway: np.ndarray
    """Low-frequency offset of the skirt's centre line (x, y) at the hem (m)."""

    @classmethod
    def random(cls, rng: np.random.Generator) -> "Drape":
        k = 6
        freqs = rng.integers(4, 14, size=k).astype(np.float64)
        amps = rng.uniform(0.4, 1.0, size=k)
        amps /= amps.sum()
        return cls(freqs=freqs, amps=amps, phases=rng.uniform(0, 2 * np.pi, k), twists=rng.uniform(-3, 3, k),
                   amplitude=float(rng.uniform(0.04, 0.065)), sway=rng.uniform(-0.04, 0.04, size=2))

    def surface(self, u, v):
        """Points of the sheet at parameters u ∈ [0, 1) (around), v ∈ [0, 1] (down)."""
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        angle = 2 * np.pi * u
        waves = np.zeros(np.broadcast(u, v).shape)
        for f, a, p, c in zip(self.freqs, self.amps, self.phases, self.twists):
            waves = waves + a * np.sin(f * angle + p + c * v)
        fold = self.amplitude * (0.08 + 0.92 * _smoothstep((v - 0.3) / 0.7)) * waves
        r = _profile(v) + fold
        sway = _smoothstep((v - 0.3) / 0.7)[..., None] * self.sway
        x = r * np.cos(angle) + sway[..., 0]
        y = r * np.sin(angle) + sway[..., 1]
        z = TOP_Z - HEIGHT * v
        return np.stack([x, y, np.broadcast_to(z, x.shape)], axis=-1)

    def normals(self, u, v, eps: float = 1e-5):
        """Outward unit normals from the analytic surface's partial derivatives."""
        du = self.surface(u + eps, v) - self.surface(u - eps, v)
        dv = self.surface(u, v + eps) - self.surface(u, v - eps)
        n = np.cross(dv, du)  # u runs counter-clockwise seen from above, v runs down: outward
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


def region_slot(u, v) -> np.ndarray:
    """Index into REGION_SLOTS for parameters (u, v)."""
    u = np.asarray(u)
    v = np.asarray(v)
    panel = np.floor(np.mod(u, 1.0) * SKIRT_PANELS).astype(np.int64) % 2
    slot = np.where(v < REGION_BOUNDS[0], 0, np.where(v < REGION_BOUNDS[1], 1, 2 + panel))
    return np.where(v >= REGION_BOUNDS[2], 4, slot)


@dataclass(frozen=True)
class GarmentMesh:
    vertices: np.ndarray
    """(N, 3) float64 metres."""
    faces: np.ndarray
    """(F, 3) int32, counter-clockwise seen from outside."""
    vertex_normals: np.ndarray
    vertex_uv: np.ndarray
    """(N, 2) the (u, v) surface parameters of each vertex."""
    face_slot: np.ndarray
    """(F,) region slot of each face."""

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)


def build_mesh(drape: Drape, n_u: int, n_v: int) -> GarmentMesh:
    """Triangulate the sheet on a grid aligned with the panel and band boundaries."""
    n_u = int(np.ceil(n_u / SKIRT_PANELS) * SKIRT_PANELS)
    v_grid = np.linspace(0.0, 1.0, n_v + 1)
    for bound in REGION_BOUNDS:  # snap the nearest grid row onto each boundary
        v_grid[np.argmin(np.abs(v_grid - bound))] = bound
    u_grid = np.arange(n_u) / n_u
    uu, vv = np.meshgrid(u_grid, v_grid, indexing="xy")  # (n_v+1, n_u)
    vertices = drape.surface(uu, vv).reshape(-1, 3)
    normals = drape.normals(uu, vv).reshape(-1, 3)
    uv = np.stack([uu, vv], axis=-1).reshape(-1, 2)
    rows, cols = np.meshgrid(np.arange(n_v), np.arange(n_u), indexing="ij")
    a = rows * n_u + cols
    b = rows * n_u + (cols + 1) % n_u
    c = (rows + 1) * n_u + cols
    d = (rows + 1) * n_u + (cols + 1) % n_u
    # Outward orientation: u runs counter-clockwise seen from above and v runs down.
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    centre_u = (np.concatenate([cols, cols]).reshape(-1) + 0.5) / n_u
    centre_v = np.concatenate([(v_grid[rows] + v_grid[rows + 1]) / 2] * 2).reshape(-1)
    face_slot = region_slot(centre_u, centre_v)
    return GarmentMesh(vertices=vertices, faces=faces.astype(np.int32), vertex_normals=normals, vertex_uv=uv,
                       face_slot=face_slot.astype(np.int32))


def write_ply(path, mesh: GarmentMesh, face_values: np.ndarray | None = None) -> None:
    """Binary little-endian PLY with vertex normals and an optional per-face material id."""
    n, f = len(mesh.vertices), len(mesh.faces)
    header = ["ply", "format binary_little_endian 1.0", "comment garment ground truth (metres)",
              f"element vertex {n}", "property float x", "property float y", "property float z",
              "property float nx", "property float ny", "property float nz",
              f"element face {f}", "property list uchar int vertex_indices"]
    if face_values is not None:
        header.append("property uchar material")
    header.append("end_header")
    vertex = np.concatenate([mesh.vertices, mesh.vertex_normals], axis=1).astype("<f4")
    face_dtype = [("n", "u1"), ("idx", "<i4", (3,))] + ([("material", "u1")] if face_values is not None else [])
    faces = np.zeros(f, dtype=face_dtype)
    faces["n"] = 3
    faces["idx"] = mesh.faces
    if face_values is not None:
        faces["material"] = face_values
    with open(path, "wb") as handle:
        handle.write(("\n".join(header) + "\n").encode("ascii"))
        handle.write(vertex.tobytes())
        handle.write(faces.tobytes())
