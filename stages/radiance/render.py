"""Volume rendering numerics and ray sampling.

Compositing works in log space: log T_i = −Σ_{j<i} σ_j δ_j and α_i = −expm1(−σ_i δ_i), so
transmittance never underflows through a product of many small factors, and everything is
accumulated in float32 whatever the inputs' precision (fp16 under CUDA autocast). Densities and
steps are sanitised first (NaN → 0, ±inf and huge values clamped), so any density in [0, ∞]
and any step in [0, ∞] gives finite weights and finite gradients.
"""

from __future__ import annotations

import torch

MAX_DENSITY = 1e10
MAX_STEP = 1e10
MAX_OPTICAL_DEPTH = 1e4
"""σ·δ beyond this is opaque to float32 precision (exp(−1e4) = 0); clamping it keeps the
backward pass finite."""
TRUNC_EXP_MAX = 15.0


class _TruncExp(torch.autograd.Function):
    """exp with its input clamped at 15 in the forward pass and the gradient's exponent clamped
    to [−15, 15] (Instant-NGP's trunc_exp): no overflow for any raw density."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return torch.exp(x.clamp(max=TRUNC_EXP_MAX))

    @staticmethod
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        return g * torch.exp(x.clamp(-TRUNC_EXP_MAX, TRUNC_EXP_MAX))


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    return _TruncExp.apply(x.float())


def composite_weights(sigma: torch.Tensor, delta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights w_i = T_i α_i (..., n) and the final transmittance T_n (...) in float32."""
    sigma = torch.nan_to_num(sigma.float(), nan=0.0, posinf=MAX_DENSITY).clamp(0.0, MAX_DENSITY)
    delta = torch.nan_to_num(delta.float(), nan=0.0, posinf=MAX_STEP).clamp(0.0, MAX_STEP)
    tau = (sigma * delta).clamp(max=MAX_OPTICAL_DEPTH)
    log_t = torch.cumsum(tau, dim=-1)
    log_t_excl = torch.cat([torch.zeros_like(log_t[..., :1]), log_t[..., :-1]], dim=-1)
    alpha = -torch.expm1(-tau)
    weights = torch.exp(-log_t_excl) * alpha
    return weights, torch.exp(-log_t[..., -1])


def composite(sigma: torch.Tensor, delta: torch.Tensor, values: torch.Tensor | None = None):
    """Volume rendering: (weights (..., n), accumulated opacity (...), Σ w·values (..., C) or None).
    `values` is (..., n, C); it is accumulated in float32."""
    weights, _ = composite_weights(sigma, delta)
    acc = weights.sum(-1)
    out = None
    if values is not None:
        out = (weights[..., None] * values.float()).sum(-2)
    return weights, acc, out


def shell_samples(t_hit: torch.Tensor, n: int, half_width: float, jitter: bool,
                  generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Mesh-guided samples: `n` stratified depths in [t_hit − w, t_hit + w] per ray and their
    step lengths. `jitter` draws a uniform offset inside each stratum (training)."""
    r = t_hit.shape[0]
    u = torch.arange(n, dtype=torch.float32, device=t_hit.device)[None, :].expand(r, n)
    if jitter:
        u = u + torch.rand(r, n, generator=generator, device=t_hit.device)
    else:
        u = u + 0.5
    step = 2.0 * half_width / n
    t = t_hit[:, None] - half_width + u * step
    delta = torch.full_like(t, step)
    return t, delta


def interval_samples(near: torch.Tensor, far: torch.Tensor, n: int, jitter: bool,
                     generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Uniform stratified samples over [near, far] per ray (the ablation without the mesh)."""
    r = near.shape[0]
    u = torch.arange(n, dtype=torch.float32, device=near.device)[None, :].expand(r, n)
    u = u + (torch.rand(r, n, generator=generator, device=near.device) if jitter else 0.5)
    step = (far - near).clamp(min=1e-6)[:, None] / n
    return near[:, None] + u * step, step.expand(r, n).contiguous()
