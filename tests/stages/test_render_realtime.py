"""The real-time student path: the baked student (per-texel outputs of the student and the
field's view-independent heads) against the student proper, the split first layer of the
indirect MLP, and texel shadows against per-pixel shadow rays, on hand-made meshes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stages.radiance.data import LightTable
from stages.radiance.encoding import sh_encode
from stages.radiance.field import FieldSpec, GarmentField
from stages.raycast import MeshCaster
from stages.render.realtime import GeometryPass, TexelShadows
from stages.render.student import BakedStudent, Student, StudentSpec
from stages.render.timeline import FrameLights


def _grid(n=6, size=1.0, z=0.0):
    """A flat n×n-quad sheet in the plane z, normals +z (counter-clockwise seen from above)."""
    xs = np.linspace(-size / 2, size / 2, n + 1)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    F = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = i * (n + 1) + j, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1, i * (n + 1) + j + 1
            F += [[a, b, c], [a, c, d]]
    return V, np.array(F)


def _field(seed=0):
    torch.manual_seed(seed)
    spec = FieldSpec(bbox_min=[-1, -1, -1], bbox_max=[1, 1, 1], n_materials=3, levels=4, log2_table=10,
                     base_resolution=4, max_resolution=32, hidden=16)
    model = GarmentField(spec)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return model


def test_split_indirect_layer_equals_the_concatenated_one():
    # responses() adds the view part (SH) to surface_params' ray_code instead of running the
    # indirect MLP's first layer on [h, m, sh]: the same linear map, split
    model = _field()
    g, dm = model.spec.geo_features, model.spec.material_dim
    h = torch.randn(50, g)
    sh = sh_encode(torch.nn.functional.normalize(torch.randn(50, 3), dim=-1), model.spec.sh_degree)
    params = model.surface_params(h)
    full = model.indirect_ray(torch.cat([h, params["m"], sh], -1))
    split = params["ray_code"] + torch.nn.functional.linear(sh, model.indirect_ray.weight[:, g + dm:])
    assert torch.allclose(split, full, atol=1e-5)


@pytest.fixture()
def student_on_a_sheet():
    V, F = _grid(4)
    model = _field(1)
    spec = StudentSpec(n_faces=len(F), n_vertices=len(V), texels_per_edge=3, features=8, hidden=16,
                       geo_features=model.spec.geo_features, half_width=0.02)
    torch.manual_seed(2)
    student = Student(spec, F)
    with torch.no_grad():
        student.table.normal_(0, 1.0)  # far from its start: every output varies across texels
    return V, F, model, student


def _rays_at(V, F, prim, uv, below=False):
    """Rays from above (or below) onto barycentric points (open3d's u, v) of faces `prim`."""
    p0, p1, p2 = (V[F[prim, k]] for k in range(3))
    pts = (1 - uv[:, :1] - uv[:, 1:]) * p0 + uv[:, :1] * p1 + uv[:, 1:] * p2
    o = pts + np.array([0.3, -0.2, -2.0 if below else 2.0])
    d = pts - o
    t = np.linalg.norm(d, axis=1)
    f = lambda x: torch.tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
    up = f(np.tile([0.0, 0, -1.0 if below else 1.0], (len(t), 1)))  # the sheet's normal, towards the camera
    side = torch.full((len(t),), 1 if below else 0)  # the sheet's faces point up (MeshCaster.side)
    return {"origins": f(o), "dirs": f(d / t[:, None]), "t_hit": f(t), "normals": up, "side": side,
            "prim": torch.tensor(prim), "uv": f(uv)}


def test_baked_student_equals_the_student_at_texels_and_stays_close_between(student_on_a_sheet):
    V, F, model, student = student_on_a_sheet
    n = student.spec.texels_per_edge
    baked = BakedStudent(student, model, np.tile([0.0, 0.0, 1.0], (student.texture.n_texels, 1)))
    lattice = np.array([(i / n, j / n) for i in range(n + 1) for j in range(n + 1) if i + j <= n])
    prim = np.repeat(np.arange(len(F)), len(lattice))
    uv = np.tile(lattice, (len(F), 1))
    rays = _rays_at(V, F, prim, uv)
    lights = {"pos": torch.tensor([[0.5, 0.5, 1.5], [-1.0, 0.2, 0.8]]), "is_point": torch.tensor([True, True]),
              "intensity": torch.tensor([[1.0, 0.9, 0.8], [0.3, 0.3, 0.6]])}
    vis = torch.ones(len(prim), 2)
    with torch.no_grad():
        march = student.march(rays)
        surf = model.surface(rays, march)
        ref = model.responses(rays, march, surf, lights, vis)["total"]
        b_march, b_surf = baked.surface(rays, model)
        got = model.responses(rays, b_march, b_surf, lights, vis)["total"]
    # at texels the blend is the texel's own value: equal up to float32 rounding
    assert torch.allclose(b_march["acc"], march["acc"], atol=1e-5)
    assert torch.allclose(b_march["depth"], march["depth"], atol=1e-5)
    for key in ("albedo", "f0", "alpha_t", "sheen", "normal", "ray_code", "gamma"):
        assert torch.allclose(b_surf[key], surf[key], atol=1e-4), key
    assert torch.allclose(got, ref, rtol=1e-4, atol=1e-6)
    # the other side of the cloth: its own tilted normal, as the field tilts it there
    rays = _rays_at(V, F, np.repeat(np.arange(len(F)), len(lattice)), np.tile(lattice, (len(F), 1)), below=True)
    with torch.no_grad():
        surf = model.surface(rays, student.march(rays))
        b_surf = baked.surface(rays, model)[1]
    assert torch.allclose(b_surf["normal"], surf["normal"], atol=1e-4) and (b_surf["normal"][:, 2] < 0).all()
    # between texels it blends outputs instead of features: close, but not a copy
    rng = np.random.default_rng(0)
    uv = rng.dirichlet([1, 1, 1], 400)[:, 1:]
    prim = rng.integers(0, len(F), 400)
    rays = _rays_at(V, F, prim, uv)
    with torch.no_grad():
        march = student.march(rays)
        a = model.surface(rays, march)["albedo"]
        b = baked.surface(rays, model)[1]["albedo"]
    diff = (a - b).abs()
    assert 0 < diff.max() and diff.mean() < 0.05
    assert torch.isfinite(b).all()


def test_baked_student_is_made_once_per_weights(student_on_a_sheet):
    V, F, model, student = student_on_a_sheet
    caster = MeshCaster(V, F)
    first = BakedStudent.of(student, model, caster)
    assert BakedStudent.of(student, model, caster) is first
    with torch.no_grad():
        student.table.add_(0.1)
    assert BakedStudent.of(student, model, caster) is not first


def _sheet_with_occluder():
    """The sheet z=0 (1 m, 16×16 quads) under a square roof at z=0.3 over x, y ∈ [0, 0.3]."""
    V, F = _grid(16)
    Vo, Fo = _grid(1, size=0.3, z=0.3)
    Vo[:, :2] += 0.15
    return np.concatenate([V, Vo]), np.concatenate([F, Fo + len(V)])


def test_texel_shadows_agree_with_shadow_rays_away_from_shadow_edges_and_pick_the_side():
    V, F = _sheet_with_occluder()
    caster = MeshCaster(V, F)
    texture = Student(StudentSpec(n_faces=len(F), n_vertices=len(V), texels_per_edge=3), F).texture
    shadows = TexelShadows(caster, texture, offset=1e-3, hold_frames=0)
    light = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -2.0]])
    keys = ["above", "below"]
    vis = shadows.lookup(keys, light, np.array([True, True]), set(keys))
    # pixels: rays straight down onto the sheet (or the roof), which they see from above
    rng = np.random.default_rng(1)
    o = np.concatenate([rng.uniform(-0.45, 0.45, (3000, 2)), np.ones((3000, 1))], 1)
    down = np.tile([0.0, 0.0, -1.0], (3000, 1))
    hits = caster.cast_hits(o, down)
    p = o[hits["pix"]] + hits["t"][:, None] * down[hits["pix"]]
    on_sheet = np.abs(p[:, 2]) < 1e-6
    ref = caster.visibility(p, hits["normal"], light, np.array([True, True]), 1e-3)
    ids, w = texture.lookup(torch.from_numpy(hits["prim"]), torch.from_numpy(hits["uv"]))
    side = torch.from_numpy(caster.side(hits["prim"], hits["geom"]))
    got = {}
    for key in keys:
        v = torch.take(vis[key], side[:, None] * vis[key].shape[1] + ids)
        got[key] = (v * w).sum(1).numpy()
    # the roof's shadow from (0, 0, 1) on the sheet covers x, y ∈ [0, 0.3/0.7]
    edges = np.array([0.0, 0.3 / 0.7])
    margin = 1.5 / 16 / 3  # one and a half texels
    near_edge = (np.abs(p[:, :2, None] - edges) < margin).any((1, 2))
    far = on_sheet & ~near_edge
    assert far.sum() > 2000
    assert np.abs(got["above"] - ref[:, 0])[far].max() < 1e-6
    assert np.abs(got["above"] - ref[:, 0]).mean() < 0.05
    umbra = far & (p[:, :2] > 0).all(1) & (p[:, :2] < edges[1]).all(1)
    assert umbra.sum() > 50 and ref[umbra, 0].max() == 0 and got["above"][umbra].max() == 0
    assert got["above"][far & ~umbra].min() > 1 - 1e-6  # weights sum to 1 up to rounding
    # a light below the sheet lights the side the camera does not see
    assert ref[:, 1].max() == 0 and got["below"].max() == 0


def test_geometry_pass_uses_texel_shadows_only_for_lights_that_hold_still():
    V, F = _sheet_with_occluder()
    caster = MeshCaster(V, F)
    texture = Student(StudentSpec(n_faces=len(F), n_vertices=len(V)), F).texture
    geo = GeometryPass(caster, 1e-3, 0.05, False, texture=texture)
    table = LightTable(ids=["spot", "key"], pos=np.array([[0.0, 0.0, 2.0], [0.5, 0.0, 2.0]]),
                       is_point=np.array([True, True]), intensity=np.ones((2, 3)))
    cam = {"width": 32, "height": 32, "fx": 40.0, "fy": 40.0, "cx": 15.5, "cy": 15.5, "distortion": [],
           "R": [[1, 0, 0], [0, -1, 0], [0, 0, -1]], "t": [0, 0, 1.5]}
    weights = np.ones((2, 3))
    calls = []
    real = caster.visibility

    def counting(points, *a, **k):
        calls.append(len(points))
        return real(points, *a, **k)

    caster.visibility = counting
    for frame in range(3):
        pos = table.pos.copy()
        pos[0, 0] = 0.1 * frame  # the spot moves, the key light holds still
        lights = LightTable(ids=table.ids, pos=pos, is_point=table.is_point, intensity=table.intensity)
        cam_f = dict(cam, t=[0.01 * frame, 0, 1.5])  # and the camera moves
        out = geo.run(cam_f, (frame,), FrameLights(lights, weights))
        assert len(out.vis) == 2 and all(torch.isfinite(v).all() for v in out.vis.values())
    n_tex = 2 * texture.n_texels
    # frame 0: both lights by shadow rays; frame 1: the key light's texels once, the spot by rays;
    # frame 2: only the spot by rays
    assert calls[0] < n_tex and n_tex in calls[1:3] and calls.count(n_tex) == 1 and len(calls) == 4
