"""The normals stage's per-view normal maps baked onto the surface: a sparse voxel grid of mean
normals that the field reads its base shading normal from, at any view.

Every training pixel that sees the mesh gives a sample: its mesh hit point and the fused normal of
that pixel, weighted by the map's confidence and turned to the mesh face's own side (so that the two
sides of the cloth add up instead of cancelling). A cell of side `cell` holds the weighted mean of
its samples; its length (≤ 1) says how well they agree. A lookup blends the 8 cells around a point
trilinearly and mixes in the mesh normal by what that blend lacks in length: full agreement gives
the baked normal, an empty or contradictory neighbourhood the mesh normal, and everything between
is continuous.
"""

from __future__ import annotations

import numpy as np
import torch

_BITS = 21
_OFF = 1 << (_BITS - 1)
_CORNERS = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=torch.int64)


def pack(ijk):
    """Cell indices (N, 3) int64, each within ±2²⁰, as one sortable int64 key (numpy or torch)."""
    a = (ijk if isinstance(ijk, torch.Tensor) else np.asarray(ijk, np.int64)) + _OFF
    return (a[..., 0] << (2 * _BITS)) | (a[..., 1] << _BITS) | a[..., 2]


def cell_indices(points: np.ndarray, cell: float, origin, what: str) -> np.ndarray:
    """Indices (N, 3) int64 of the cells of side `cell` from `origin` holding `points` (N, 3);
    ValueError naming `what` when the cell is too small for `pack`'s ±2²⁰ range."""
    ijk = np.floor((np.asarray(points, np.float64) - np.asarray(origin, np.float64)) / cell).astype(np.int64)
    if len(ijk) and np.abs(ijk).max() >= _OFF:
        raise ValueError(f"{what}: cell {cell:g} is too small for a scene this size")
    return ijk


def bake(points: np.ndarray, normals: np.ndarray, weights: np.ndarray, side: np.ndarray, cell: float,
         origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sorted keys (C,) int64, mean normals (C, 3) float32) of the cells of side `cell` (world
    units) from grid `origin` that hold samples: points (N, 3), unit normals (N, 3) facing the
    camera, weights (N,) ≥ 0, `side` (N,) 0/1 as `MeshCaster.side` (1: the camera sees the back of
    the face, so the normal is flipped to the face's own side). Zero-weight samples are left out."""
    keep = (np.asarray(weights) > 0) & np.isfinite(points).all(1) & (np.linalg.norm(normals, axis=1) > 0.5)
    p = np.asarray(points, np.float64)[keep]
    sign = np.where(np.asarray(side)[keep] > 0, -1.0, 1.0)[:, None]
    n = np.asarray(normals, np.float64)[keep] * sign
    w = np.asarray(weights, np.float64)[keep]
    if len(p) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3), np.float32)
    ijk = cell_indices(p, cell, origin, "normal bake")
    keys, inv = np.unique(pack(ijk), return_inverse=True)
    acc = np.zeros((len(keys), 3))
    wsum = np.zeros(len(keys))
    np.add.at(acc, inv, n * w[:, None])
    np.add.at(wsum, inv, w)
    return keys, (acc / np.maximum(wsum, 1e-12)[:, None]).astype(np.float32)


def lookup(keys: torch.Tensor, vectors: torch.Tensor, cell: float, origin: torch.Tensor, points: torch.Tensor,
           fallback: torch.Tensor) -> torch.Tensor:
    """Unit base normals (R, 3) at `points` (R, 3): the trilinear blend m of the 8 surrounding cells'
    mean normals (cell centres at origin + (i + ½)·cell; a missing cell counts as 0), turned to the
    side of `fallback` (R, 3, unit: the mesh normal facing the viewer), plus (1 − |m|)·fallback."""
    if keys.numel() == 0:
        return fallback
    f = (points.float() - origin) / cell - 0.5
    base = torch.floor(f)
    frac = f - base
    base = base.long()
    m = torch.zeros_like(fallback, dtype=torch.float32)
    for c in _CORNERS.to(points.device):
        key = pack(base + c)
        idx = torch.searchsorted(keys, key).clamp(max=keys.numel() - 1)
        found = (keys[idx] == key)[:, None]
        w = torch.where(c.bool(), frac, 1.0 - frac).prod(-1, keepdim=True)
        m = m + torch.where(found, vectors[idx].float(), torch.zeros_like(m)) * w
    fb = fallback.float()
    m = m * torch.where((m * fb).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    length = m.norm(dim=-1, keepdim=True).clamp(max=1.0)
    out = m + (1.0 - length) * fb
    return (out / out.norm(dim=-1, keepdim=True).clamp(min=1e-8)).to(fallback.dtype)
