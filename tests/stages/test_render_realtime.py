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
from stages.render.ray_worker import RayWorker, worker_for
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


def test_cell_boxes_hold_every_triangle_and_the_frame_casts_only_their_image():
    # two small sheets at opposite corners of a 2 m box: the whole box fills the image, its
    # cells' boxes only two patches of it
    Va, Fa = _grid(4, 0.2, z=0.0)
    Vb, Fb = _grid(4, 0.2, z=0.6)
    V = np.concatenate([Va + [-0.7, -0.7, 0.0], Vb + [0.7, 0.7, 0.0]])
    F = np.concatenate([Fa, Fb + len(Va)])
    caster = MeshCaster(V, F)
    boxes = caster.cell_boxes()
    tri = V[F]
    inside = ((tri.min(1)[:, None] >= boxes[None, :, 0] - 1e-12) &
              (tri.max(1)[:, None] <= boxes[None, :, 1] + 1e-12)).all(2).any(1)
    assert inside.all() and 2 <= len(boxes) <= 16
    geo = GeometryPass(caster, 1e-3, 0.05, False)
    cam = {"width": 128, "height": 96, "fx": 60.0, "fy": 60.0, "cx": 63.5, "cy": 47.5, "distortion": [],
           "R": [[1, 0, 0], [0, -1, 0], [0, 0, -1]], "t": [0.05, -0.02, 2.5]}
    R = np.asarray(cam["R"], np.float64)
    centre = -R.T @ np.asarray(cam["t"], np.float64)
    cand = geo._candidates(cam, R, centre)
    every = geo._camera_dirs(cam) @ R
    ref = caster.cast_hits(centre[None], every)
    assert len(ref["pix"]) > 50
    assert np.isin(ref["pix"], cand).all()  # no pixel that sees the mesh is left out
    # the whole box's image would be some 50 × 50 pixels; the two cells' about 3 × the hits
    assert len(cand) < 4 * len(ref["pix"]) and len(cand) < 0.05 * cam["width"] * cam["height"]
    out = geo.run(cam, ("pose",), FrameLights(LightTable(ids=["a"], pos=np.array([[0.0, 0.0, 3.0]]),
                                                         is_point=np.array([True]), intensity=np.ones((1, 3))),
                                              np.ones((1, 3))))
    assert np.array_equal(out.pix, ref["pix"])
    assert np.allclose(out.rays["t_hit"].numpy(), ref["t"], atol=1e-6)
    # a camera inside the box (a box behind it): every pixel is a candidate
    inside_cam = dict(cam, t=[0.0, 0.0, 0.0])
    R2 = np.asarray(inside_cam["R"], np.float64)
    assert geo._candidates(inside_cam, R2, -R2.T @ np.zeros(3)) is None


def test_ray_worker_answers_as_the_caster_does_by_ticket_and_says_when_it_fails():
    V, F = _sheet_with_occluder()
    caster = MeshCaster(V, F)
    worker = RayWorker(caster)
    try:
        rng = np.random.default_rng(3)
        o = np.array([[0.05, -0.1, 1.0]])
        d = rng.normal(size=(5000, 3)) * [0.4, 0.4, 0.0] + [0.0, 0.0, -1.0]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        # a large request sent while a large answer waits unread (each far over a pipe's buffer)
        pts = np.concatenate([rng.uniform(-0.5, 0.5, (200_000, 2)), np.zeros((200_000, 1))], 1)
        up = np.tile([0.0, 0.0, 1.0], (200_000, 1))
        light = np.array([[0.2, 0.2, 1.0], [-0.3, 0.1, 0.8]])
        t_vis = worker.submit("visibility", pts, up, light, np.array([True, True]), 1e-3, nthreads=1)
        t_cast = worker.submit("cast_hits", o, d, 1, smooth=True)
        t_trace = worker.submit("trace", o, d, 1, False, light, np.array([True, True]), 1e-3)
        t_dropped = worker.submit("cast_hits", o, d[:10], 1)
        worker.drop(t_dropped)
        # answers taken in another order than sent
        hits, vis = worker.result(t_trace)
        ref = caster.cast_hits(o, d, 1, smooth=True)
        got = worker.result(t_cast)
        assert set(got) == set(ref) and all(np.array_equal(got[k], ref[k]) for k in ref)
        flat = caster.cast_hits(o, d, 1, smooth=False)
        assert all(np.array_equal(hits[k], flat[k]) for k in flat)
        p = o + flat["t"][:, None] * d[flat["pix"]]
        assert np.array_equal(vis, caster.visibility(p, flat["normal"], light, np.array([True, True]), 1e-3))
        assert 0 < vis.mean() < 1  # the roof shadows some of the hits
        assert np.array_equal(worker.result(t_vis), caster.visibility(pts, up, light, np.array([True, True]), 1e-3))
        with pytest.raises(RuntimeError, match="ray query failed.*unknown_query|ray query failed.*KeyError"):
            worker.call("unknown_query")
        down = np.tile([0.0, 0.0, -1.0], (3, 1))
        assert worker.call("cast_hits", o, down, 1)["pix"].shape == (3,)  # and it goes on answering
    finally:
        worker.close()
    assert not worker.alive()
    with pytest.raises(RuntimeError, match="ended unexpectedly"):
        worker.call("cast_hits", o, d, 1)


def test_geometry_pass_with_the_ray_worker_and_traces_sent_ahead_gives_the_same_frames():
    V, F = _sheet_with_occluder()
    caster = MeshCaster(V, F)
    texture = Student(StudentSpec(n_faces=len(F), n_vertices=len(V)), F).texture
    here = GeometryPass(caster, 1e-3, 0.05, False, texture=texture)
    ahead = GeometryPass(caster, 1e-3, 0.05, False, texture=texture, worker=worker_for(caster))
    assert worker_for(caster) is ahead.worker  # one process per caster
    ids = ["spot", "key", "fill"]
    cam = {"width": 32, "height": 32, "fx": 40.0, "fy": 40.0, "cx": 15.5, "cy": 15.5, "distortion": [],
           "R": [[1, 0, 0], [0, -1, 0], [0, 0, -1]], "t": [0, 0, 1.5]}

    def frame(i):
        pos = np.array([[0.1 * i, 0.0, 2.0], [0.5, 0.0, 2.0], [-0.4, 0.3, 1.5]])
        weights = np.ones((3, 3))
        if i >= 3:
            weights[2] = 0.0  # the fill goes off, then comes back at another place
        if i >= 5:
            weights[2], pos[2] = 1.0, [-0.4, -0.3, 1.5]
        pose = i if i not in (3, 4) else 3  # the camera holds still over frames 3-4
        return (dict(cam, t=[0.01 * pose, 0.005 * pose, 1.5]), (pose,),
                FrameLights(LightTable(ids=ids, pos=pos, is_point=np.ones(3, bool), intensity=np.ones((3, 3))),
                            weights))

    frames = [frame(i) for i in range(8)]
    sent = []
    submit = ahead.worker.submit
    ahead.worker.submit = lambda name, *a, **k: sent.append(name) or submit(name, *a, **k)
    for i, (c, key, lights) in enumerate(frames):
        if i + 1 < len(frames):
            ahead.prefetch(*frames[i + 1], key, lights)
        a, b = here.run(c, key, lights), ahead.run(c, key, lights)
        assert np.array_equal(a.pix, b.pix) and len(a.pix) > 300
        assert set(a.rays) == set(b.rays) and all(torch.equal(a.rays[k], b.rays[k]) for k in a.rays)
        assert set(a.vis) == set(b.vis) and all(torch.equal(a.vis[k], b.vis[k]) for k in a.vis)
    assert not ahead._ahead
    # the first pose traced when needed, the 6 other new poses ahead; the moving spot's shadow
    # rays came with them, and the fill's at its new place (frame 5)
    assert sent.count("cast_hits") == 1 and sent.count("trace") == 6
    ahead.prefetch(*frames[1], frames[0][1], frames[0][2])
    ahead.cancel()
    assert not ahead._ahead
