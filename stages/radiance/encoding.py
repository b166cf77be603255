"""Position and direction encodings in plain torch (CPU and CUDA alike).

- `HashGrid`: the multiresolution hash encoding of Instant-NGP (Müller et al. 2022): L levels of
  a geometric series of grid resolutions; each level's corners index a table of T feature
  vectors (dense indexing while the level fits, spatial hash beyond); trilinear interpolation.
  All levels live in one parameter table and are read with one gather, which keeps the pure-torch
  version fast enough on 2 CPU cores for the ~10-20 k samples of a batch.
- `FrequencyEncoding`: the sinusoidal positional encoding of the NeRF paper (the option).
- `sh_encode`: real spherical harmonics of a unit direction, degree 0..3 (1, 4, 9 or 16 values),
  the view-dependence basis of the colour head.
"""

from __future__ import annotations

import math

import torch
from torch import nn

PRIMES = (1, 2654435761, 805459861)


class _Gather(torch.autograd.Function):
    """table[idx] whose backward is one index_add (3x faster on the CPU than embedding's
    backward, and deterministic there)."""

    @staticmethod
    def forward(ctx, table, idx):
        ctx.save_for_backward(idx)
        ctx.rows = table.shape[0]
        return nn.functional.embedding(idx, table)

    @staticmethod
    def backward(ctx, grad):
        (idx,) = ctx.saved_tensors
        out = torch.zeros(ctx.rows, grad.shape[-1], dtype=grad.dtype, device=grad.device)
        out.index_add_(0, idx.reshape(-1), grad.reshape(-1, grad.shape[-1]))
        return out, None


class HashGrid(nn.Module):
    """Points in [0, 1]^3 → (n, levels · features)."""

    def __init__(self, levels: int = 12, features: int = 2, log2_table: int = 16, base_resolution: int = 16,
                 max_resolution: int = 1024):
        super().__init__()
        self.levels, self.features, self.table_size = levels, features, 2 ** log2_table
        growth = math.exp((math.log(max_resolution) - math.log(base_resolution)) / max(levels - 1, 1))
        res = [int(math.floor(base_resolution * growth ** i)) for i in range(levels)]
        self.register_buffer("resolution", torch.tensor(res, dtype=torch.float32), persistent=False)
        dense = [(r + 1) ** 3 <= self.table_size for r in res]
        self.register_buffer("dense", torch.tensor(dense), persistent=False)
        self.register_buffer("stride_y", torch.tensor([r + 1 for r in res], dtype=torch.int64), persistent=False)
        self.register_buffer("offsets", torch.arange(levels, dtype=torch.int64) * self.table_size, persistent=False)
        corners = torch.tensor([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=torch.int64)
        self.register_buffer("corners", corners, persistent=False)
        self.table = nn.Parameter(torch.empty(levels * self.table_size, features).uniform_(-1e-4, 1e-4))

    @property
    def out_dim(self) -> int:
        return self.levels * self.features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.float().clamp(0.0, 1.0)
        n = x.shape[0]
        scaled = x[:, None, :] * self.resolution[None, :, None]  # (n, L, 3)
        base_f = torch.floor(scaled)
        frac = scaled - base_f
        base = base_f.long()
        # Per axis the two corner coordinates (n, L, 2); corners are their broadcast combinations,
        # which keeps the integer work at 6 values per level instead of 24.
        lo_hi = torch.stack([base, base + 1], dim=-1)  # (n, L, 3, 2)
        cx, cy, cz = lo_hi[:, :, 0], lo_hi[:, :, 1], lo_hi[:, :, 2]
        stride = self.stride_y[None, :, None]
        dense = (cx[..., :, None, None] + (cy * stride)[..., None, :, None]
                 + (cz * stride * stride)[..., None, None, :])
        hashed = ((cx * PRIMES[0])[..., :, None, None] ^ (cy * PRIMES[1])[..., None, :, None]
                  ^ (cz * PRIMES[2])[..., None, None, :])
        idx = torch.where(self.dense[None, :, None, None, None], dense, hashed) % self.table_size
        idx = (idx + self.offsets[None, :, None, None, None]).reshape(n, self.levels, 8)
        wx = torch.stack([1.0 - frac[:, :, 0], frac[:, :, 0]], -1)
        wy = torch.stack([1.0 - frac[:, :, 1], frac[:, :, 1]], -1)
        wz = torch.stack([1.0 - frac[:, :, 2], frac[:, :, 2]], -1)
        w = (wx[..., :, None, None] * wy[..., None, :, None] * wz[..., None, None, :]).reshape(n, self.levels, 8)
        feats = _Gather.apply(self.table, idx)  # (n, L, 8, F)
        out = torch.einsum("nlcf,nlc->nlf", feats, w.to(feats.dtype))
        return out.reshape(n, -1)


class FrequencyEncoding(nn.Module):
    """γ(p) = (p, sin(2^k π p), cos(2^k π p)) for k < frequencies (NeRF, Mildenhall et al. 2020)."""

    def __init__(self, frequencies: int = 10):
        super().__init__()
        self.register_buffer("freqs", (2.0 ** torch.arange(frequencies)) * math.pi, persistent=False)

    @property
    def out_dim(self) -> int:
        return 3 + 6 * len(self.freqs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.float() * 2.0 - 1.0
        arg = (x[:, None, :] * self.freqs[None, :, None]).reshape(x.shape[0], -1)
        return torch.cat([x, torch.sin(arg), torch.cos(arg)], dim=1)


def sh_encode(d: torch.Tensor, degree: int = 2) -> torch.Tensor:
    """Real SH basis (the Instant-NGP / Sloan constants) of unit directions (n, 3) → (n, (degree+1)²)."""
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    out = [torch.full_like(x, 0.28209479177387814)]
    if degree >= 1:
        out += [-0.48860251190291987 * y, 0.48860251190291987 * z, -0.48860251190291987 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [1.0925484305920792 * x * y, -1.0925484305920792 * y * z, 0.94617469575755997 * zz - 0.31539156525251999,
                -1.0925484305920792 * x * z, 0.54627421529603959 * (xx - yy)]
    if degree >= 3:
        out += [0.59004358992664352 * y * (-3.0 * xx + yy), 2.8906114426405538 * x * y * z,
                0.45704579946446572 * y * (1.0 - 5.0 * zz), 0.3731763325901154 * z * (5.0 * zz - 3.0),
                0.45704579946446572 * x * (1.0 - 5.0 * zz), 1.4453057213202769 * z * (xx - yy),
                0.59004358992664352 * x * (-xx + 3.0 * yy)]
    return torch.stack(out, dim=1)


def sh_dim(degree: int) -> int:
    return (degree + 1) ** 2
