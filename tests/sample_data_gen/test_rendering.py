"""Light linearity, ground-truth self-consistency and BRDF numerics of the synthetic captures."""

from __future__ import annotations

import json

import cv2
import numpy as np
import open3d as o3d
import pytest

from pipeline.manifest import load_manifest
from sample_data_gen import SIZES, build_scene
from sample_data_gen.fabrics import FABRIC_KINDS, Appearance, brdf_cos
from sample_data_gen.render import render_pattern, trace_view


CONVERGED = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
"""OpenCV's point undistortion iterated to convergence (its default stops after 5 steps)."""


@pytest.fixture(scope="module")
def scene():
    return build_scene("tiny", seed=0)


def test_all_lights_image_equals_the_sum_of_olat_images(scene):
    cam = scene.cameras[0]
    samples = trace_view(scene.model, cam, scene.spec.supersample)
    lights = scene.all_lights
    all_on = render_pattern(scene.model, samples, scene.patterns["all_on"], lights)
    olat_sum = sum(render_pattern(scene.model, samples, scene.patterns[f"olat_{light.id}"], lights)
                   for light in scene.lights)
    assert (all_on.max(axis=2) > 0).mean() > 0.1, "the garment must be lit in a good part of the frame"
    assert np.abs(all_on - olat_sum).sum() / np.abs(all_on).sum() < 1e-5
    assert np.abs(all_on - olat_sum).max() / all_on.max() < 1e-5
    # A coloured pattern is the RGB-weighted sum of its lights' responses.
    colour = scene.patterns["colour_0"]
    direct = render_pattern(scene.model, samples, colour, lights)
    summed = sum(np.asarray(w if isinstance(w, list) else [w] * 3)[None, None, :]
                 * render_pattern(scene.model, samples, {lid: 1.0}, lights) for lid, w in colour.items())
    assert np.abs(direct - summed).max() / max(direct.max(), 1e-12) < 1e-5


def test_another_seed_gives_another_garment_fabrics_and_lights():
    a, b = build_scene("tiny", 0), build_scene("tiny", 1)
    assert not np.allclose(a.model.mesh.vertices, b.model.mesh.vertices, atol=1e-3)
    assert not np.allclose([l.position for l in a.lights], [l.position for l in b.lights], atol=1e-2)
    assignments = {tuple(build_scene("tiny", s).slot_fabric.values()) for s in range(4)}
    assert len(assignments) > 1
    assert sorted(a.slot_fabric.values()) == sorted(FABRIC_KINDS)  # every fabric is on the garment


def _load_view(capture, cam_id):
    folder = capture / "ground_truth" / "views" / cam_id
    mask = cv2.imread(str(folder / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    return mask, np.load(folder / "depth.npy"), np.load(folder / "normal.npy")


def _camera(capture, cam_id):
    info = json.loads((capture / "ground_truth" / "cameras.json").read_text())[cam_id]
    K = np.array([[info["fx"], 0, info["cx"]], [0, info["fy"], info["cy"]], [0, 0, 1.0]])
    return K, np.array(info["distortion"]), np.array(info["R"]), np.array(info["t"])


def test_depth_back_projects_onto_the_mesh_and_reprojects_to_the_pixel(tiny_capture):
    mesh = o3d.t.io.read_triangle_mesh(str(tiny_capture / "ground_truth" / "mesh.ply"))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    for cam_id in ("cam00", "cam03", "cam06"):
        mask, depth, _ = _load_view(tiny_capture, cam_id)
        K, dist, R, t = _camera(tiny_capture, cam_id)
        ii, jj = np.nonzero(mask)
        pixels = np.stack([jj, ii], axis=1).astype(np.float64)
        # OpenCV's own inverse of the lens model, independent of the renderer's.
        undist = cv2.undistortPoints(pixels.reshape(-1, 1, 2), K, dist, criteria=CONVERGED).reshape(-1, 2)
        z = depth[ii, jj].astype(np.float64)
        cam_points = np.concatenate([undist * z[:, None], z[:, None]], axis=1)
        world = (cam_points - t) @ R
        distance = scene.compute_distance(o3d.core.Tensor(world.astype(np.float32))).numpy()
        assert np.percentile(distance, 99.9) < 2e-5 and distance.max() < 1e-4, cam_id
        reproj, _ = cv2.projectPoints(world, cv2.Rodrigues(R)[0], t, K, dist)
        assert np.abs(reproj.reshape(-1, 2) - pixels).max() < 1e-2, cam_id


def _rasterize_centres(tri_uv: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Pixels whose centre (integer coordinates, OpenCV convention) lies in a projected triangle."""
    raster = np.zeros(shape, bool)
    a, b, c = tri_uv[:, 0], tri_uv[:, 1], tri_uv[:, 2]
    lo = np.floor(tri_uv.min(axis=1)).astype(int)
    span = int(np.ceil((tri_uv.max(axis=1) - tri_uv.min(axis=1)).max())) + 2
    def edge(p, q, r):
        return (q[:, 0] - p[:, 0]) * (r[:, 1] - p[:, 1]) - (q[:, 1] - p[:, 1]) * (r[:, 0] - p[:, 0])
    for ox in range(span):
        for oy in range(span):
            centre = (lo + [ox, oy]).astype(np.float64)
            e0, e1, e2 = edge(a, b, centre), edge(b, c, centre), edge(c, a, centre)
            inside = ((e0 >= 0) & (e1 >= 0) & (e2 >= 0)) | ((e0 <= 0) & (e1 <= 0) & (e2 <= 0))
            x, y = centre[inside, 0].astype(int), centre[inside, 1].astype(int)
            ok = (x >= 0) & (x < shape[1]) & (y >= 0) & (y < shape[0])
            raster[y[ok], x[ok]] = True
    return raster


def test_masks_match_the_projected_mesh(tiny_capture):
    mesh = o3d.io.read_triangle_mesh(str(tiny_capture / "ground_truth" / "mesh.ply"))
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    for cam_id in ("cam01", "cam04"):
        mask, _, _ = _load_view(tiny_capture, cam_id)
        K, dist, R, t = _camera(tiny_capture, cam_id)
        uv, _ = cv2.projectPoints(vertices, cv2.Rodrigues(R)[0], t, K, dist)
        raster = _rasterize_centres(uv.reshape(-1, 2)[faces], mask.shape)
        differ = raster != mask
        # Only pixel centres within a hair of a silhouette edge may disagree (float32 rays).
        assert differ.sum() <= 0.002 * mask.sum(), f"{cam_id}: {differ.sum()} of {mask.sum()} pixels differ"
        boundary = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        assert not (differ & ~boundary).any(), f"{cam_id}: masks differ away from the silhouette"


def test_normals_are_unit_and_face_the_camera(tiny_capture):
    for cam_id in ("cam00", "cam05"):
        mask, depth, normal = _load_view(tiny_capture, cam_id)
        K, dist, R, t = _camera(tiny_capture, cam_id)
        n = normal[mask].astype(np.float64)
        assert np.abs(np.linalg.norm(n, axis=1) - 1).max() < 1e-5
        assert np.all(normal[~mask] == 0)
        ii, jj = np.nonzero(mask)
        undist = cv2.undistortPoints(np.stack([jj, ii], 1).astype(np.float64).reshape(-1, 1, 2), K, dist,
                                     criteria=CONVERGED).reshape(-1, 2)
        rays = np.concatenate([undist, np.ones((len(undist), 1))], axis=1) @ R  # world directions
        facing = -np.sum(n * rays, axis=1) / np.linalg.norm(rays, axis=1)
        # Shading normals carry weave bumps and sequin tilts on top of the geometric normal (which
        # always faces the camera): at grazing silhouettes a few lean up to ~8° past 90° (measured
        # with one sample per pixel: min -0.13, 0.11 % of the garment pixels).
        assert (facing > 0).mean() > 0.995 and facing.min() > -0.25, cam_id


def test_manifest_of_a_generated_capture(tiny_capture):
    capture = load_manifest(tiny_capture)
    m = capture.manifest
    stage_patterns = [p for p in capture.patterns if not p.startswith("dyn_")]
    dynamic = [s for s in m.shots if s.time is not None]
    assert len(m.shots) == len(m.cameras) * len(stage_patterns) + len(dynamic)
    assert len(dynamic) == SIZES["tiny"].dynamic_frames and {s.camera for s in dynamic} == {m.split.test_cameras[0]}
    times = [s.time for s in dynamic]
    assert times == sorted(times) and times[0] == 0.0
    assert set(m.split.test_patterns) >= {s.pattern for s in dynamic}
    posed = [c for c in m.calibration if c.board_pose is not None]
    assert len(m.calibration) - len(posed) == SIZES["tiny"].board_shots * len(m.cameras)
    # Turntable photos: every pose is photographed by 3+ cameras and every camera sees one.
    poses = {p.id for p in m.board.stage_poses}
    assert len(poses) == SIZES["tiny"].frame_poses and {c.board_pose for c in posed} == poses
    assert all(sum(c.board_pose == p for c in posed) >= 3 for p in poses)
    assert {c.camera for c in posed} == set(capture.cameras)
    assert {mat.id for mat in m.materials} == set(FABRIC_KINDS)
    assert all(c.intrinsics is None and c.extrinsics is None for c in m.cameras), "the pipeline must estimate them"


def test_brdf_is_finite_and_non_negative_at_grazing_and_degenerate_angles():
    rng = np.random.default_rng(0)
    n = 20000
    def unit(v):
        return v / np.linalg.norm(v, axis=1, keepdims=True)
    normal = np.tile([0.0, 0.0, 1.0], (n, 1))
    light = unit(rng.normal(size=(n, 3)))
    view = unit(rng.normal(size=(n, 3)) * [1, 1, 0.001] + [0, 0, 1e-7])  # grazing views
    view[:100] = normal[:100]
    light[100:200] = -view[100:200]  # retro-reflection and exactly opposite directions
    for alpha, sheen in ((0.001, 0.0), (0.05, 0.0), (1.0, 1.0)):
        app = Appearance(albedo=np.full((n, 3), 0.5), f0=np.full((n, 3), 0.9), alpha_t=np.full(n, alpha),
                         alpha_b=np.full(n, alpha * 3), sheen=np.full((n, 3), sheen), normal=normal,
                         tangent=np.tile([1.0, 0, 0], (n, 1)), bitangent=np.tile([0, 1.0, 0], (n, 1)))
        value = brdf_cos(app, light, view)
        assert np.isfinite(value).all() and (value >= 0).all()
        assert (value[light[:, 2] <= 0] == 0).all()


def test_lambertian_lobe_conserves_energy():
    # ∫ f cosθ dω over the hemisphere equals the albedo for a pure diffuse fabric (Monte Carlo).
    rng = np.random.default_rng(1)
    n = 400000
    u1, u2 = rng.random(n), rng.random(n)
    light = np.stack([np.sqrt(1 - u1 ** 2) * np.cos(2 * np.pi * u2), np.sqrt(1 - u1 ** 2) * np.sin(2 * np.pi * u2), u1], 1)
    app = Appearance(albedo=np.full((n, 3), 0.6), f0=np.zeros((n, 3)), alpha_t=np.ones(n), alpha_b=np.ones(n),
                     sheen=np.zeros((n, 3)), normal=np.tile([0.0, 0, 1], (n, 1)),
                     tangent=np.tile([1.0, 0, 0], (n, 1)), bitangent=np.tile([0, 1.0, 0], (n, 1)))
    view = np.tile([0.0, 0.0, 1.0], (n, 1))
    diffuse = brdf_cos(app, light, view)
    # Uniform hemisphere sampling: pdf = 1 / 2π. With f0 = 0 the specular lobe still adds its
    # own (small) share, so the integral is at least the albedo and below albedo + 0.05.
    integral = diffuse.mean(axis=0) * 2 * np.pi
    assert np.all(integral > 0.59) and np.all(integral < 0.65)
