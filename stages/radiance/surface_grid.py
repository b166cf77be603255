"""A collision-free feature grid on the garment's surface: one learned feature vector per occupied
cell of a sparse voxel grid, read with trilinear interpolation between cell centres.

The hash grid's fine levels are shared: on `small` the surface crosses about 456 k cells of the
2.5 mm level and 1.5 M of the finest, against 2^16 rows a level, so each of their rows serves
7-22 places on the garment. This grid holds exactly the cells the training pixels' mesh hits fall
in (sorted keys; a point's 8 cells are found with one binary search in a table built from the
keys), so every cell's feature is its own. Its features are appended to the hash grid's before
the density MLP.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .encoding import _Gather
from .normal_bake import _BITS, _CORNERS, _OFF, cell_indices, pack


def occupied_cells(points: np.ndarray, cell: float, origin: np.ndarray) -> np.ndarray:
    """Sorted unique keys (C,) int64 (`normal_bake.pack`) of the cells of side `cell` (world
    units, grid from `origin`) that hold at least one of `points` (N, 3); non-finite points are
    left out."""
    p = np.asarray(points, np.float64)
    p = p[np.isfinite(p).all(1)]
    if len(p) == 0:
        return np.zeros(0, np.int64)
    return np.unique(pack(cell_indices(p, cell, origin, "surface grid")))


def unpack(keys: np.ndarray) -> np.ndarray:
    """Cell indices (N, 3) int64 of keys (N,) made by `normal_bake.pack`."""
    k = np.asarray(keys, np.int64)
    mask = (1 << _BITS) - 1
    return np.stack([(k >> (2 * _BITS)) & mask, (k >> _BITS) & mask, k & mask], axis=-1) - _OFF


class SurfaceGrid(nn.Module):
    """Features (n, F) at world points: the trilinear blend of the 8 surrounding cells' rows
    (cell centres at origin + (i + ½)·cell), renormalised over the cells the grid holds, so that
    the edge of the occupied set reads its nearest rows instead of fading to 0; a point with none
    of its 8 cells in the grid reads 0."""

    def __init__(self, cells: int, features: int, cell: float):
        super().__init__()
        self.cell = float(cell)
        self.features = int(features)
        self.register_buffer("keys", torch.zeros(cells, dtype=torch.int64))
        self.table = nn.Parameter(torch.empty(cells, features).uniform_(-1e-4, 1e-4))
        self._corners = None  # (base keys, (B, 8) rows), built from `keys` on first use
        self._corners_of = None

    @property
    def out_dim(self) -> int:
        return self.features

    def set_keys(self, keys: torch.Tensor) -> None:
        """Install the sorted cell keys (`occupied_cells`); their count must be the table's rows."""
        if keys.numel() != self.table.shape[0]:
            raise ValueError(f"surface grid: {keys.numel()} keys for a table of {self.table.shape[0]} rows")
        self.keys = keys.to(self.keys.device, torch.int64)

    def corner_rows(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Every cell some point's 8 surrounding cells start from (sorted keys (B,)) and those 8
        cells' table rows (B, 8), −1 where the grid lacks the cell: one binary search a point
        instead of eight. Rebuilt whenever `keys` changes (a new grid, a loaded checkpoint)."""
        stamp = (self.keys.data_ptr(), self.keys._version, self.keys.device)
        if self._corners_of != stamp:
            keys = self.keys.cpu().numpy()
            ijk = unpack(keys)
            offsets = _CORNERS.numpy()
            base = np.unique(pack((ijk[:, None, :] - offsets[None]).reshape(-1, 3)))
            rows = np.full((len(base), 8), -1, np.int64)
            b_ijk = unpack(base)
            for c, off in enumerate(offsets):
                k = pack(b_ijk + off)
                i = np.searchsorted(keys, k).clip(max=max(len(keys) - 1, 0))
                rows[:, c] = np.where(keys[i] == k, i, -1) if len(keys) else -1
            dev = self.keys.device
            self._corners = (torch.from_numpy(base).to(dev), torch.from_numpy(rows).to(dev))
            self._corners_of = stamp
        return self._corners

    def forward(self, points: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
        n = points.shape[0]
        if self.keys.numel() == 0:
            return torch.zeros(n, self.features, device=points.device, dtype=self.table.dtype)
        f = (points.float() - origin) / self.cell - 0.5
        base_f = torch.floor(f)
        frac = f - base_f
        base_keys, rows = self.corner_rows()
        key = pack(base_f.long())
        at = torch.searchsorted(base_keys, key).clamp(max=base_keys.numel() - 1)
        idx = rows[at]  # (n, 8)
        found = (idx >= 0) & (base_keys[at] == key)[:, None]
        corners = _CORNERS.to(points.device)
        w = torch.where(corners.bool()[None], frac[:, None, :], 1.0 - frac[:, None, :]).prod(-1)  # (n, 8)
        w = w * found
        w = w / w.sum(-1, keepdim=True).clamp(min=1e-6)
        feats = _Gather.apply(self.table, idx.clamp(min=0))  # (n, 8, F)
        return (feats * w[..., None].to(feats.dtype)).sum(1)
