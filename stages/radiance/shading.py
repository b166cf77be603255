"""Direct lighting: a physically based cloth BRDF evaluated per (ray, light), in torch.

f·cos = Lambert (albedo/π, energy left after the specular F0) + anisotropic GGX (Smith
height-correlated masking, Schlick Fresnel) + Charlie sheen (Estevez & Kulla 2017, Neubelt's
visibility), times max(n·l, 0). Point lights fall off as 1/r²; distant lights do not. Every
division is guarded so that grazing, back-facing and l = −v configurations stay finite.
"""

from __future__ import annotations

import math

import torch

SHEEN_R = 0.35


def tangent_frame(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A tangent t (horizontal, around the body: up × n) and bitangent b = n × t for normals (..., 3).
    The stage frame is z-up; near-vertical normals fall back to x × n."""
    up = torch.zeros_like(n)
    up[..., 2] = 1.0
    t = torch.cross(up, n, dim=-1)
    alt = torch.zeros_like(n)
    alt[..., 0] = 1.0
    t_alt = torch.cross(alt, n, dim=-1)
    small = t.norm(dim=-1, keepdim=True) < 1e-3
    t = torch.where(small, t_alt, t)
    t = t / t.norm(dim=-1, keepdim=True).clamp(min=1e-8)
    b = torch.cross(n, t, dim=-1)
    return t, b


def _smith_lambda(w_n, w_t, w_b, at, ab):
    cos2 = (w_n * w_n).clamp(min=1e-12)
    return 0.5 * (-1.0 + torch.sqrt(1.0 + (at * at * w_t * w_t + ab * ab * w_b * w_b) / cos2))


def brdf_cos(albedo, f0, alpha_t, alpha_b, sheen, n, t, b, l, v):
    """Reflected radiance per unit irradiance. Per-ray tensors (R, 3)/(R, 1) broadcast against
    light directions l (R, L, 3); v is (R, 3). Returns (R, L, 3).

    Directions are first taken into the local frame (n, t, b) with one batched matmul, so every
    dot product below is a component read (tiny last-dimension reductions are slow on the CPU)."""
    frame = torch.stack([n, t, b], dim=-1)  # (R, 3, 3): columns n, t, b
    ll = torch.bmm(l, frame)  # (R, L, 3): l·n, l·t, l·b
    vl = torch.bmm(v[:, None, :], frame)  # (R, 1, 3)
    return brdf_cos_local(albedo, f0, alpha_t, alpha_b, sheen, ll, vl)


def brdf_cos_local(albedo, f0, alpha_t, alpha_b, sheen, ll, vl):
    """`brdf_cos` with light (R, L, 3) and view (R, 1, 3) directions in the local frame (n, t, b).

    Always evaluated in float32, also under fp16 autocast: its clamps (1e-12 on cos²) are 0 in
    float16 and its squared denominators overflow, which made NaN gradients under CUDA AMP."""
    with torch.autocast(device_type=ll.device.type, enabled=False):
        return _brdf_cos_local_fp32(*(x.float() for x in (albedo, f0, alpha_t, alpha_b, sheen, ll, vl)))


def _brdf_cos_local_fp32(albedo, f0, alpha_t, alpha_b, sheen, ll, vl):
    # Every per-(ray, light) quantity is a scalar of shape (R, L, 1); the colours are mixed in
    # at the end by one batched matmul (R, L, 4) @ (R, 4, 3): broadcasting (R, 1, 3) against
    # (R, L, 1) element by element was most of the BRDF's time on the CPU.
    at, ab = alpha_t[:, None], alpha_b[:, None]  # (R, 1, 1)
    l_n, l_t, l_b = ll[..., 0:1], ll[..., 1:2], ll[..., 2:3]
    v_n_raw, v_t, v_b = vl[..., 0:1], vl[..., 1:2], vl[..., 2:3]
    n_v = v_n_raw.clamp(min=1e-4)
    lit = (l_n > 0).to(ll.dtype)
    n_l_c = l_n.clamp(min=1e-6)
    h_n, h_t, h_b = l_n + v_n_raw, l_t + v_t, l_b + v_b
    h_len = torch.sqrt(h_n * h_n + h_t * h_t + h_b * h_b)
    degenerate = h_len <= 1e-8  # l = −v: take the normal as the half vector
    inv = 1.0 / h_len.clamp(min=1e-12)
    h_n = torch.where(degenerate, torch.ones_like(h_n), h_n * inv)
    h_t = torch.where(degenerate, torch.zeros_like(h_t), h_t * inv)
    h_b = torch.where(degenerate, torch.zeros_like(h_b), h_b * inv)
    xt, xb = h_t / at, h_b / ab
    denom = (xt * xt + xb * xb + h_n * h_n).clamp(min=1e-30)
    d = 1.0 / (math.pi * at * ab * (denom * denom))
    lam_l = _smith_lambda(n_l_c, l_t, l_b, at, ab)
    lam_v = _smith_lambda(n_v, v_t, v_b, at, ab)
    g = 1.0 / (1.0 + lam_l + lam_v)
    v_h = (v_n_raw * h_n + v_t * h_t + v_b * h_b).clamp(0.0, 1.0)
    one_m = 1.0 - v_h
    f5 = one_m * one_m
    f5 = f5 * f5 * one_m  # (1 − v·h)^5
    spec = d * g / (4.0 * n_l_c * n_v)
    sin_h = torch.sqrt((1.0 - h_n * h_n).clamp(min=1e-12, max=1.0))
    d_sheen = (2.0 + 1.0 / SHEEN_R) * sin_h ** (1.0 / SHEEN_R) / (2.0 * math.pi)
    v_sheen = 1.0 / (4.0 * (n_l_c + n_v - n_l_c * n_v))
    cos = n_l_c * lit
    # colour = cos·[diffuse + F0·spec + (1 − F0)·spec·F5 + sheen·D·V] (Schlick's F = F0 + (1 − F0) F5)
    weights = torch.cat([cos, cos * spec, cos * spec * f5, cos * d_sheen * v_sheen], dim=-1)  # (R, L, 4)
    diffuse = albedo / math.pi * (1.0 - f0.amax(-1, keepdim=True))
    colours = torch.stack([diffuse, f0, 1.0 - f0, sheen], dim=1)  # (R, 4, 3)
    return torch.bmm(weights, colours)


def light_geometry(points: torch.Tensor, light_pos: torch.Tensor, light_is_point: torch.Tensor):
    """Unit directions to the lights (R, L, 3), distances (R, L) and the fall-off 1/r² (1 for
    distant lights, whose `light_pos` row holds the direction towards the light)."""
    diff = light_pos[None] - points[:, None]
    dist = diff.norm(dim=-1).clamp(min=1e-6)
    dir_point = diff / dist[..., None]
    # The usual stage has only point lights: skipping the distant branch (broadcast normalise and
    # wheres over (R, L, 3)) took the real-time shading of 13.7 k rays × 4 lights from about
    # 25 to 15 ms on one CPU thread.
    if not light_is_point.is_cuda and bool(light_is_point.all()):
        return dir_point, dist, 1.0 / (dist * dist)
    dir_far = light_pos[None].expand_as(diff)
    dir_far = dir_far / dir_far.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    is_point = light_is_point[None, :, None]
    dirs = torch.where(is_point, dir_point, dir_far)
    falloff = torch.where(light_is_point[None], 1.0 / (dist * dist), torch.ones_like(dist))
    dist = torch.where(light_is_point[None], dist, torch.full_like(dist, 1e3))
    return dirs, dist, falloff
