"""Stress: volume rendering (stages.radiance.render) and the full field over extreme densities,
step sizes and precisions. Expected values are computed by hand from the compositing formulas
w_i = T_i α_i, α_i = 1 − exp(−σ_i δ_i), T_i = exp(−Σ_{j<i} σ_j δ_j) (nerfacc's conventions)."""

from __future__ import annotations

import math

import pytest
import torch

from stages.radiance.field import FieldSpec, GarmentField
from stages.radiance.render import composite, composite_weights, interval_samples, shell_samples, trunc_exp
from stages.radiance.train import TrainSettings, forward_rays

DENSITIES = [0.0, 1e-8, 1e-3, 1.0, 1e3, 1e6, 1e8]
STEPS = [0.0, 1e-8, 1e-3, 1.0, 1e3]
DTYPES = [torch.float16, torch.float32]
SUM_TOL = 1e-5  # float32 accumulation of up to 64 terms


def _leaf(value, shape, dtype):
    # Built in float32 and cast, as an autocast region would: 1e8 becomes +inf in float16.
    return torch.full(shape, float(value)).to(dtype).requires_grad_()


@pytest.mark.parametrize("dtype", DTYPES, ids=["fp16", "fp32"])
@pytest.mark.parametrize("step", STEPS)
@pytest.mark.parametrize("density", DENSITIES)
def test_constant_rays_match_the_closed_form(density, step, dtype):
    """n equal samples: acc = 1 − exp(−n σδ), colour = acc · c, all finite, with finite gradients."""
    n = 16
    sigma = _leaf(density, (3, n), dtype)
    delta = _leaf(step, (3, n), dtype)
    colour = torch.tensor([0.25, 0.5, 1.0]).to(dtype).expand(3, n, 3).clone().requires_grad_()
    weights, acc, rgb = composite(sigma, delta, colour)
    weights_, acc_ = weights.detach(), acc.detach()
    assert weights.dtype == acc.dtype == rgb.dtype == torch.float32
    # The values the function actually saw (fp16 rounds and overflows), in float64.
    s64 = min(float(sigma.detach().double()[0, 0]), 1e10)
    d64 = float(delta.detach().double()[0, 0])
    tau = min(s64 * d64, 1e4)
    expected_acc = -math.expm1(-n * tau)
    assert torch.allclose(acc_.double(), torch.full((3,), expected_acc, dtype=torch.float64), atol=1e-5, rtol=1e-4)
    assert float(weights_.sum(-1).max()) <= 1.0 + SUM_TOL
    assert torch.allclose(rgb.detach(), acc_[:, None] * torch.tensor([0.25, 0.5, 1.0]), atol=1e-3 if dtype == torch.float16 else 1e-5)
    expected_w0 = -math.expm1(-tau)
    assert float(weights_[0, 0]) == pytest.approx(expected_w0, abs=1e-6)
    (rgb.sum() + acc.sum()).backward()
    assert torch.isfinite(sigma.grad).all() and torch.isfinite(colour.grad).all()
    if dtype == torch.float32:
        # ∂acc/∂δ = nσ·exp(−nσδ) can exceed float16's range (65504) when σ is large: only
        # float32 inputs can hold it.
        assert torch.isfinite(delta.grad).all()


@pytest.mark.parametrize("dtype", DTYPES, ids=["fp16", "fp32"])
def test_all_empty_and_all_opaque_rays(dtype):
    n = 8
    sigma = torch.stack([torch.zeros(n), torch.full((n,), 1e8)]).to(dtype).requires_grad_()
    delta = torch.full((2, n), 0.5).to(dtype)
    values = torch.rand(2, n, 3, generator=torch.Generator().manual_seed(0)).to(dtype)
    weights, acc, rgb = composite(sigma, delta, values)
    weights, acc, rgb_ = weights.detach(), acc.detach(), rgb.detach()
    # Empty: nothing is accumulated. Opaque: the first sample takes everything.
    assert torch.equal(weights[0], torch.zeros(n)) and float(acc[0]) == 0.0 and torch.equal(rgb_[0], torch.zeros(3))
    assert float(weights[1, 0]) == 1.0 and torch.equal(weights[1, 1:], torch.zeros(n - 1))
    assert torch.allclose(rgb_[1], values[1, 0].float())
    _, t_final = composite_weights(sigma, delta)
    assert t_final.tolist() == [1.0, 0.0]
    rgb.sum().backward()
    assert torch.isfinite(sigma.grad).all()


def test_hand_computed_three_sample_ray():
    sigma = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    delta = torch.tensor([[0.5, 0.5, 0.5]], dtype=torch.float64)
    weights, acc, _ = composite(sigma, delta)
    a = [1 - math.exp(-0.5), 1 - math.exp(-1.0), 1 - math.exp(-1.5)]
    t = [1.0, math.exp(-0.5), math.exp(-1.5)]
    assert weights[0].tolist() == pytest.approx([t[i] * a[i] for i in range(3)], rel=1e-6)
    assert float(acc[0]) == pytest.approx(1 - math.exp(-3.0), rel=1e-6)


def test_nan_and_negative_inputs_are_sanitised():
    sigma = torch.tensor([[float("nan"), -5.0, float("inf"), 1.0]])
    delta = torch.tensor([[1.0, float("nan"), 1.0, -1.0]])
    weights, acc, _ = composite(sigma, delta)
    # NaN and negative densities count as empty; +inf is opaque: the third sample takes all.
    assert weights[0].tolist() == [0.0, 0.0, 1.0, 0.0] and float(acc[0]) == 1.0


@pytest.mark.parametrize("dtype", DTYPES, ids=["fp16", "fp32"])
def test_many_samples_keep_the_sum_below_one(dtype):
    g = torch.Generator().manual_seed(1)
    sigma = (10 ** (torch.rand(64, 256, generator=g) * 16 - 8)).to(dtype)  # 1e-8 … 1e8
    delta = (10 ** (torch.rand(64, 256, generator=g) * 11 - 8)).to(dtype)  # 1e-8 … 1e3
    weights, acc, _ = composite(sigma, delta)
    assert torch.isfinite(weights).all() and (weights >= 0).all()
    assert float(acc.max()) <= 1.0 + SUM_TOL
    _, t_final = composite_weights(sigma, delta)
    assert torch.allclose(acc + t_final, torch.ones(64), atol=SUM_TOL)


@pytest.mark.parametrize("dtype", DTYPES, ids=["fp16", "fp32"])
def test_trunc_exp_is_finite_for_any_raw_density(dtype):
    x = torch.tensor([-1e30, -100.0, 0.0, 10.0, 15.0, 16.0, 1e30, float("inf"), float("-inf")]).to(dtype)
    x.requires_grad_()
    y = trunc_exp(x)
    assert y.dtype == torch.float32 and torch.isfinite(y).all()
    yd = y.detach()
    assert float(yd[2]) == 1.0 and float(yd.max()) == pytest.approx(math.exp(15.0), rel=1e-6)
    assert float(yd[-1]) == 0.0
    # The gradient's exponent is clamped to [−15, 15]; upstream gradients below 65504/e^15 keep
    # it representable in float16 too.
    (y * 1e-3).sum().backward()
    assert torch.isfinite(x.grad).all()
    # Hand value (float16 flushes it to 0, its smallest subnormal being 6e-8).
    expected = float(torch.tensor(1e-3 * math.exp(-15.0)).to(dtype))
    assert float(x.grad[0]) == pytest.approx(expected, rel=1e-2)
    assert float(x.grad[6]) == pytest.approx(float(torch.tensor(1e-3 * math.exp(15.0)).to(dtype)), rel=1e-2)


@pytest.mark.parametrize("half_width", [0.0, 1e-9, 1.0, 1e3])
def test_shell_and_interval_samples_at_extreme_widths(half_width):
    t_hit = torch.tensor([0.0, 1.0, 1e3])
    t, delta = shell_samples(t_hit, 8, half_width, jitter=True, generator=torch.Generator().manual_seed(0))
    assert t.shape == delta.shape == (3, 8) and torch.isfinite(t).all()
    assert torch.allclose(delta, torch.full_like(delta, 2 * half_width / 8))
    assert ((t >= t_hit[:, None] - half_width) & (t <= t_hit[:, None] + half_width + 1e-6 * (1 + t_hit[:, None]))).all()
    near = torch.tensor([1.0, 5.0, 0.0])
    far = near + torch.tensor([half_width, 0.0, -1.0])  # a zero-length and an inverted interval too
    t2, d2 = interval_samples(near, far, 8, jitter=False)
    assert torch.isfinite(t2).all() and (d2 > 0).all() and float(d2.min()) >= 1e-6 / 8 * (1 - 1e-6)


# ---------------------------------------------------------------------------------------------
# The full field: forward_rays → colours, opacity, gradients of every parameter

R = 12


def _rays():
    g = torch.Generator().manual_seed(1)
    d = torch.nn.functional.normalize(torch.tensor([[0.0, 0.0, -1.0]]) + 0.05 * torch.randn(R, 3, generator=g), dim=-1)
    return {"origins": torch.tensor([[0.0, 0.0, 3.0]]).repeat(R, 1), "dirs": d, "t_hit": torch.full((R,), 3.0),
            "normals": -d, "near": torch.full((R,), 2.5), "far": torch.full((R,), 3.5)}


LIGHTS = {"pos": torch.tensor([[0.0, 2.0, 2.0], [0.0, -0.7, 0.7]]), "is_point": torch.tensor([True, False]),
          "intensity": torch.ones(2, 3)}


def _field(encoding: str, bias: float) -> GarmentField:
    torch.manual_seed(0)
    return GarmentField(FieldSpec(bbox_min=[-1, -1, -1], bbox_max=[1, 1, 1], encoding=encoding, density_bias=bias,
                                  levels=4, log2_table=10, hidden=32))


@pytest.mark.parametrize("mesh_guided", [True, False], ids=["shell", "interval"])
@pytest.mark.parametrize("half_width", [0.0, 1e-6, 0.01, 1e3])
@pytest.mark.parametrize("bias", [-1e8, 0.0, 1e8], ids=["empty", "init", "opaque"])
def test_field_forward_and_backward_stay_finite(bias, half_width, mesh_guided):
    """Raw densities ±1e8 (σ = 0 or e^15) and shells from 0 to 1e3 wide: finite colours, opacity in
    [0, 1], finite gradients; early-terminated inference agrees with the full composite."""
    model = _field("hash", bias)
    s = TrainSettings(samples=8, mesh_guided=mesh_guided, uniform_samples=16)
    out = forward_rays(model, _rays(), torch.ones(R, 2), LIGHTS, torch.ones(1, 2, 3), s, half_width, False)
    colours, acc = out["colours"], out["march"]["acc"]
    c_, acc_ = colours.detach(), acc.detach()
    assert torch.isfinite(c_).all() and (c_ >= 0).all()
    assert float(acc_.min()) >= 0.0 and float(acc_.max()) <= 1.0 + SUM_TOL
    step = 2 * half_width / 8 if mesh_guided else 1.0 / 16
    if bias < 0 or step == 0.0:  # σ = 0 or zero-length steps: nothing is accumulated
        assert float(acc_.max()) == 0.0 and float(c_.abs().max()) == 0.0
    else:  # σ = e^15 (trunc_exp's ceiling): acc = 1 − exp(−8 e^15 step) per ray
        expected = -math.expm1(-min(8 * math.exp(15.0) * step, 8e4))
        if bias > 0:
            assert torch.allclose(acc_, torch.full((R,), expected), atol=1e-4)
    model.zero_grad()
    (colours.sum() + acc.sum()).backward()
    bad = [name for name, p in model.named_parameters() if p.grad is not None and not torch.isfinite(p.grad).all()]
    assert bad == []
    with torch.no_grad():
        early = forward_rays(model, _rays(), torch.ones(R, 2), LIGHTS, torch.ones(1, 2, 3), s, half_width, False,
                             early_stop=1e-4)
    assert torch.isfinite(early["colours"]).all()
    assert torch.allclose(early["march"]["acc"], acc.detach(), atol=2e-4)


@pytest.mark.parametrize("half_width", [0.0, 1e3])
def test_field_gradients_are_finite_under_float16_autocast(half_width):
    model = _field("frequency", 0.0)
    s = TrainSettings(samples=8)
    with torch.autocast("cpu", dtype=torch.float16):
        out = forward_rays(model, _rays(), torch.ones(R, 2), LIGHTS, torch.ones(1, 2, 3), s, half_width, True,
                           torch.Generator().manual_seed(0))
        loss = out["colours"].float().sum() + out["march"]["acc"].float().sum()
    assert torch.isfinite(out["colours"]).all()
    loss.backward()
    bad = [name for name, p in model.named_parameters() if p.grad is not None and not torch.isfinite(p.grad).all()]
    assert bad == []


def test_field_forward_under_float16_autocast_is_finite_and_bounded():
    """The forward pass in float16 (what CUDA autocast runs) keeps opacity in [0, 1] and colours finite
    at every extreme; only the gradient case above is broken."""
    for bias in (-1e8, 0.0, 1e8):
        for half_width in (0.0, 0.01, 1e3):
            model = _field("hash", bias)
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.float16):
                out = forward_rays(model, _rays(), torch.ones(R, 2), LIGHTS, torch.ones(1, 2, 3),
                                   TrainSettings(samples=8), half_width, False)
            acc = out["march"]["acc"]
            assert torch.isfinite(out["colours"].float()).all(), (bias, half_width)
            assert 0.0 <= float(acc.min()) and float(acc.max()) <= 1.0 + SUM_TOL, (bias, half_width)
