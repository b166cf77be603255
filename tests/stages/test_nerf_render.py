"""Stage nerf, numerics: volume rendering against hand-computed values, extreme densities and
steps, fp16 inputs, the hash grid, the BRDF and light linearity."""

from __future__ import annotations

import math

import pytest
import torch

from stages.radiance.encoding import FrequencyEncoding, HashGrid, sh_encode
from stages.radiance.field import FieldSpec, GarmentField, pattern_colours
from stages.radiance.render import composite, composite_weights, shell_samples, trunc_exp
from stages.radiance.shading import brdf_cos, light_geometry, tangent_frame
from stages.radiance.train import TrainSettings, forward_rays, saturation_penalty


def test_composite_matches_hand_computed_values():
    sigma = torch.tensor([[1.0, 2.0]])
    delta = torch.tensor([[0.5, 0.5]])
    values = torch.tensor([[[1.0], [3.0]]])
    weights, acc, out = composite(sigma, delta, values)
    w0 = 1 - math.exp(-0.5)
    w1 = math.exp(-0.5) * (1 - math.exp(-1.0))
    assert weights[0].tolist() == pytest.approx([w0, w1], abs=1e-6)
    assert float(acc[0]) == pytest.approx(1 - math.exp(-1.5), abs=1e-6)
    assert float(out[0, 0]) == pytest.approx(w0 + 3 * w1, abs=1e-6)
    _, t_final = composite_weights(sigma, delta)
    assert float(t_final[0]) == pytest.approx(math.exp(-1.5), abs=1e-6)


def test_opaque_first_sample_takes_all_weight_and_empty_ray_none():
    w, acc, _ = composite(torch.tensor([[1e8, 5.0, 5.0]]), torch.tensor([[0.1, 0.1, 0.1]]))
    assert w[0].tolist() == pytest.approx([1.0, 0.0, 0.0], abs=1e-7)
    w, acc, _ = composite(torch.zeros(1, 4), torch.full((1, 4), 0.1))
    assert float(acc[0]) == 0.0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_extreme_densities_and_steps_stay_finite_with_finite_gradients(dtype):
    raw = torch.tensor([-1e4, -30.0, 0.0, 30.0, 1e4, 18.42], dtype=dtype)  # exp(18.42) ≈ 1e8
    raw = raw[None, :].repeat(6, 1).requires_grad_(True)
    steps = torch.tensor([0.0, 1e-12, 1e-3, 1.0, 1e10, float("inf")], dtype=dtype)[:, None].expand(6, 6)
    sigma = trunc_exp(raw)
    values = torch.linspace(0, 1, 6, dtype=dtype)[None, :, None].expand(6, 6, 3).clone().requires_grad_(True)
    weights, acc, out = composite(sigma, steps, values)
    assert torch.isfinite(weights).all() and torch.isfinite(acc).all() and torch.isfinite(out).all()
    assert out.dtype == torch.float32  # the fp32 accumulation path
    assert (acc <= 1 + 1e-6).all() and (acc >= 0).all()
    (out.sum() + acc.sum()).backward()
    assert torch.isfinite(raw.grad).all() and torch.isfinite(values.grad).all()
    # Explicit 0, 1e8 and inf densities (and NaN) with zero and huge steps.
    sig = torch.tensor([[0.0, 1e8, float("inf"), float("nan")]], dtype=dtype).repeat(3, 1).requires_grad_(True)
    dl = torch.tensor([[0.0], [1e8], [float("inf")]], dtype=dtype).expand(3, 4)
    w, a, _ = composite(sig, dl)
    a.sum().backward()
    assert torch.isfinite(w).all() and torch.isfinite(sig.grad).all()


def test_trunc_exp_forward_and_gradient_are_bounded():
    x = torch.tensor([-1e6, 0.0, 20.0, 1e6], requires_grad=True)
    y = trunc_exp(x)
    y.sum().backward()
    assert torch.isfinite(y).all() and torch.isfinite(x.grad).all()
    assert float(y[1].detach()) == 1.0


def test_shell_samples_cover_the_shell():
    t, d = shell_samples(torch.tensor([2.0, 3.0]), 4, 0.1, jitter=False)
    assert t[0].tolist() == pytest.approx([1.925, 1.975, 2.025, 2.075])
    assert torch.allclose(d.sum(1), torch.tensor([0.2, 0.2]))


def test_hash_grid_shapes_gradients_and_continuity():
    torch.manual_seed(0)
    grid = HashGrid(levels=6, features=2, log2_table=12, base_resolution=4, max_resolution=128)
    with torch.no_grad():
        grid.table.normal_()
    x = torch.rand(100, 3, requires_grad=True)
    y = grid(x)
    assert y.shape == (100, 12)
    y.sum().backward()
    assert torch.isfinite(grid.table.grad).all() and grid.table.grad.abs().sum() > 0
    a = torch.tensor([[0.3, 0.4, 0.5]])
    assert torch.allclose(grid(a), grid(a + 1e-6), atol=1e-3)
    assert FrequencyEncoding(4)(torch.rand(5, 3)).shape == (5, 27)
    d = torch.nn.functional.normalize(torch.randn(10, 3), dim=-1)
    assert sh_encode(d, 3).shape == (10, 16)


def test_brdf_is_finite_at_grazing_backfacing_and_opposite_directions():
    n = torch.tensor([[0.0, 0.0, 1.0]] * 4)
    t, b = tangent_frame(n)
    v = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 1e-7], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    v = torch.nn.functional.normalize(v, dim=-1)
    l = torch.stack([torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]), torch.tensor([[-1.0, 0.0, 1e-7], [0, 0, 1.0]]),
                     torch.tensor([[0.0, -1.0, 0.0], [0, 0, 1.0]]), torch.tensor([[1.0, 0, 0], [0, 0, -1.0]])])
    l = torch.nn.functional.normalize(l, dim=-1)
    one = torch.ones(4, 1)
    albedo = torch.full((4, 3), 0.5, requires_grad=True)
    out = brdf_cos(albedo, torch.full((4, 3), 0.04), one * 0.02, one * 0.02, torch.full((4, 3), 0.5), n, t, b, l, v)
    out.sum().backward()
    assert torch.isfinite(out).all() and torch.isfinite(albedo.grad).all()
    assert float(out[0, 1].detach().abs().sum()) == 0.0  # light behind the surface
    # A Lambertian-only surface lit head-on: albedo/π · (1 − F0) · I.
    out = brdf_cos(torch.full((1, 3), 0.5), torch.zeros(1, 3), torch.ones(1, 1), torch.ones(1, 1), torch.zeros(1, 3),
                   n[:1], t[:1], b[:1], torch.tensor([[[0.0, 0.0, 1.0]]]), n[:1])
    diffuse_only = 0.5 / math.pi
    assert float(out[0, 0, 0]) == pytest.approx(diffuse_only, rel=1e-5)  # F0 = 0: no specular
    dirs, dist, fall = light_geometry(torch.zeros(1, 3), torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 1.0]]),
                                      torch.tensor([True, False]))
    assert fall[0].tolist() == pytest.approx([0.25, 1.0])


def _toy_field_and_rays(n_rays=64, seed=0):
    torch.manual_seed(seed)
    spec = FieldSpec(bbox_min=[-1, -1, -1], bbox_max=[1, 1, 1], n_materials=3, levels=4, log2_table=10,
                     base_resolution=4, max_resolution=32, hidden=16, density_bias=3.0)
    model = GarmentField(spec)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    o = torch.tensor([[0.0, 0.0, 3.0]]).expand(n_rays, 3).contiguous()
    target = torch.rand(n_rays, 3) * 1.0 - 0.5
    target[:, 2] = 0.0
    d = torch.nn.functional.normalize(target - o, dim=-1)
    t_hit = (target - o).norm(dim=-1)
    rays = {"origins": o, "dirs": d, "t_hit": t_hit, "normals": torch.tensor([[0.0, 0.0, 1.0]]).expand(n_rays, 3),
            "near": t_hit - 0.5, "far": t_hit + 0.5}
    return model, rays


def test_two_light_pattern_equals_weighted_sum_of_one_light_renders():
    model, rays = _toy_field_and_rays()
    lights = {"pos": torch.tensor([[1.0, 0.5, 2.0], [-1.0, -0.5, 1.5]]), "is_point": torch.tensor([True, True]),
              "intensity": torch.tensor([[1.0, 0.9, 0.8], [0.5, 0.7, 1.2]])}
    w0, w1 = torch.tensor([1.0, 0.6, 0.3]), torch.tensor([0.5, 0.5, 0.5])
    W = torch.stack([torch.stack([w0, torch.zeros(3)]), torch.stack([torch.zeros(3), w1]), torch.stack([w0, w1]),
                     torch.stack([torch.ones(3), torch.zeros(3)]), torch.stack([torch.zeros(3), torch.ones(3)])])
    vis = torch.tensor([[1.0, 0.0]]).repeat(64, 1)
    vis[::2, 1] = 1.0
    s = TrainSettings(samples=4)
    with torch.no_grad():
        out = forward_rays(model, rays, vis, lights, W, s, 0.05, jitter=False)
    c = out["colours"]
    assert c.abs().sum() > 0 and torch.isfinite(c).all()
    assert torch.allclose(c[:, 2], c[:, 0] + c[:, 1], rtol=1e-5, atol=1e-7)
    # Separate one-light renders (unit weights) scaled by the pattern weights give the same.
    assert torch.allclose(c[:, 2], w0 * c[:, 3] + w1 * c[:, 4], rtol=1e-5, atol=1e-7)
    # The indirect part is linear too: responses scale with the light's intensity.
    lights2 = dict(lights, intensity=lights["intensity"] * 2.0)
    with torch.no_grad():
        c2 = forward_rays(model, rays, vis, lights2, W, s, 0.05, jitter=False)["colours"]
    assert torch.allclose(c2, 2.0 * c, rtol=1e-5, atol=1e-7)


def test_early_ray_termination_matches_full_compositing():
    model, rays = _toy_field_and_rays(seed=1)
    with torch.no_grad():
        full = model.march(rays, 8, 0.05, jitter=False)
        early = model.march(rays, 8, 0.05, jitter=False, early_stop=1e-6)
    assert torch.allclose(full["acc"], early["acc"], atol=1e-5)
    assert torch.allclose(full["h"], early["h"], atol=1e-4)


def test_pattern_colours_einsum():
    resp = torch.rand(5, 2, 3)
    W = torch.rand(3, 2, 3)
    out = pattern_colours(resp, W)
    assert torch.allclose(out[:, 1], W[1, 0] * resp[:, 0] + W[1, 1] * resp[:, 1])


def _flat_rays(n_rays=256, seed=0):
    """Rays from above onto the plane z = 0 at up to ~35° incidence, normals +z."""
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(n_rays, 3, generator=g) * 1.0 - 0.5
    target[:, 2] = 0.0
    o = torch.tensor([[0.0, 0.0, 1.0]]).expand(n_rays, 3).contiguous()
    d = torch.nn.functional.normalize(target - o, dim=-1)
    t_hit = (target - o).norm(dim=-1)
    return {"origins": o, "dirs": d, "t_hit": t_hit, "normals": torch.tensor([[0.0, 0.0, 1.0]]).expand(n_rays, 3),
            "near": t_hit - 0.5, "far": t_hit + 0.5}


def test_displacement_is_off_by_default_and_bounded_when_on():
    rays = _flat_rays()
    off = GarmentField(FieldSpec(bbox_min=[-1, -1, -1], bbox_max=[1, 1, 1], levels=4, log2_table=10,
                                 base_resolution=4, max_resolution=32, hidden=16))
    assert not hasattr(off, "disp_encoder") and torch.equal(off.displacement(rays), torch.zeros(256))
    on = GarmentField(FieldSpec(bbox_min=[-1, -1, -1], bbox_max=[1, 1, 1], levels=4, log2_table=10,
                                base_resolution=4, max_resolution=32, hidden=16, max_displacement=0.004,
                                displacement_resolution=32))
    assert on.displacement(rays).abs().max() < 1e-4  # starts at the mesh
    with torch.no_grad():
        for p in on.parameters():
            p.add_(1e3 * torch.randn_like(p))  # saturate the tanh
    rays["normals"] = torch.tensor([[1.0, 0.0, 0.0]]).expand(256, 3)  # grazing: |n·d| clamps at 0.3
    shift = on.displacement(rays)
    assert torch.isfinite(shift).all() and shift.abs().max() <= 0.004 / 0.3 + 1e-6


def test_displacement_learns_a_surface_behind_the_mesh():
    # The true surface lies 3 mm behind the mesh (the plane z = -0.003): a loss on the composited
    # depth alone must move every ray's samples there, by 3 mm / cos(incidence) along the ray.
    torch.manual_seed(0)
    rays = _flat_rays()
    model = GarmentField(FieldSpec(bbox_min=[-1, -1, -1], bbox_max=[1, 1, 1], levels=4, log2_table=10,
                                   base_resolution=4, max_resolution=32, hidden=16, density_bias=3.0,
                                   max_displacement=0.01, displacement_resolution=32))
    cos = -rays["dirs"][:, 2]
    target = rays["t_hit"] + 0.003 / cos
    params = list(model.disp_encoder.parameters()) + list(model.disp_head.parameters())
    opt = torch.optim.Adam(params, lr=1e-2)
    for _ in range(300):
        depth = model.march(rays, 4, 0.0005, jitter=False)["depth"]
        loss = ((depth - target) ** 2).mean() / 1e-6
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        depth = model.march(rays, 4, 0.0005, jitter=False)["depth"]
    assert (depth - target).abs().max() < 3e-4  # within 0.3 mm of the surface, from 3 mm off


def test_saturation_penalty_matches_hand_values_and_pushes_logits_back_inside():
    logits = torch.tensor([[-5.0, 0.0, 4.5, 3.9]], requires_grad=True)
    penalty = saturation_penalty(logits, 4.0)
    assert float(penalty) == pytest.approx((1.0 ** 2 + 0.5 ** 2) / 4, abs=1e-7)
    penalty.backward()
    # d/dx of (|x| - 4)^2 / 4 is (|x| - 4) sign(x) / 2 outside the bound, 0 inside.
    assert logits.grad[0].tolist() == pytest.approx([-0.5, 0.0, 0.25, 0.0], abs=1e-7)


def test_raw_appearance_outputs_are_returned_only_while_training():
    model = GarmentField(FieldSpec(bbox_min=[-1, -1, -1], bbox_max=[1, 1, 1], levels=4, log2_table=10,
                                   base_resolution=4, max_resolution=32, hidden=16))
    h = torch.randn(8, model.spec.geo_features)
    model.train()
    params = model.surface_params(h)
    assert params["logits"].shape == (8, 13)
    assert torch.allclose(params["albedo"], torch.sigmoid(params["logits"][:, 0:3]) * 0.95)
    model.eval()
    assert "logits" not in model.surface_params(h)


def test_appearance_codes_give_each_training_pattern_its_colour_and_renders_their_mean():
    """The nerfstudio-style peer: no lighting model, one learned code per training pattern; a
    render (eval) uses the codes' mean, as nerfstudio renders a new view."""
    torch.manual_seed(0)
    spec = FieldSpec(bbox_min=[-1, -1, -1], bbox_max=[1, 1, 1], levels=4, log2_table=10, base_resolution=4,
                     max_resolution=32, hidden=16, density_bias=3.0, use_lighting=False, appearance_codes=3,
                     appearance_dim=4)
    model = GarmentField(spec)
    _, rays = _toy_field_and_rays()
    with torch.no_grad():
        model.pattern_codes.copy_(torch.tensor([[1.0, 0, 0, 0], [0, 2.0, 0, 0], [0, 0, -1.0, 0.5]]))
    lights = {"pos": torch.zeros(1, 3), "is_point": torch.tensor([True]), "intensity": torch.ones(1, 3)}
    W = torch.ones(3, 1, 3)
    vis = torch.ones(64, 1)
    s = TrainSettings(samples=4)
    model.train()
    with torch.no_grad():
        per_pattern = forward_rays(model, rays, vis, lights, W, s, 0.05, jitter=False)["colours"]
    assert per_pattern.shape == (64, 3, 3) and torch.isfinite(per_pattern).all()
    assert not torch.allclose(per_pattern[:, 0], per_pattern[:, 1])  # the code changes the colour
    model.eval()
    with torch.no_grad():
        out = forward_rays(model, rays, vis, lights, W[:2], s, 0.05, jitter=False)
        march = model.march(rays, 4, 0.05, False, True)
        surf = model.surface(rays, march)
        feats = torch.cat([march["h"], surf["m"], sh_encode(-rays["dirs"], spec.sh_degree)], dim=-1)
        mean = model.pattern_codes.mean(0, keepdim=True).expand(64, -1)
        expect = torch.nn.functional.softplus(model.unlit(torch.cat([feats, mean], -1)) - 2.0) * march["acc"][:, None]
    assert out["colours"].shape == (64, 2, 3)
    assert torch.allclose(out["colours"][:, 0], expect, atol=1e-6) and torch.allclose(out["colours"][:, 1], expect)
    # a capture's new pattern count during training (not the codes' number) also takes the mean
    model.train()
    with torch.no_grad():
        assert forward_rays(model, rays, vis, lights, W[:2], s, 0.05, jitter=False)["colours"].shape == (64, 2, 3)
