"""Stage render and `pipeline render`: timelines (format, interpolation, errors), camera paths,
the student's mesh texture, the real-time path against the radiance library's `render_view`,
the distilled student, progressive refinement and the benchmark's contract (render_bench.json)."""

from __future__ import annotations

import itertools
import json

import cv2
import numpy as np
import pytest
import torch
import yaml

from pipeline.cli import main
from pipeline.manifest import load_manifest
from pipeline.registry import default_registry
from stages.render.camera_path import look_at_pose, make_camera_path
from stages.render.student import MeshTexture
from stages.render.timeline import TimelineError, parse_timeline
from tests.stages.conftest import CHAIN, run_stages, stage_dir
from tests.stages.test_nerf_stage import (
    FAST,  # the same nerf settings: one nerf output in the shared work dir
)

# Cheap render settings: a short distillation on quarter-size training views, a 1 s benchmark
# timeline at 10 fps at one small size, the full model on 3 of its frames.
RENDER = ["render.distill_steps=80", "render.distill_scale=0.25", "render.output_batch=256",
          'render.resolutions=["64x48"]', "render.bench_seconds=1", "render.bench_fps=10", "render.full_frames=3",
          "render.refine_rays=1500"]


def _sets(items):
    return [a for item in items for a in ("--set", item)]


def _write(path, doc):
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


# -- timelines -----------------------------------------------------------------------------------


def test_timeline_interpolation_is_continuous_and_hits_its_keys(tiny_capture):
    capture = load_manifest(tiny_capture)
    l0, l1 = list(capture.lights)[:2]
    p0 = np.array(capture.lights[l0].position)
    doc = {"fps": 24, "lights": {
        l0: {"interpolation": "linear", "keys": [
            {"time": 0.0, "intensity": 1.0, "colour": [1, 1, 1]},
            {"time": 1.0, "intensity": 0.2, "colour": [1, 0.5, 0.0], "position": (p0 + [0.5, 0, 0]).tolist()},
            {"time": 1.5, "intensity": 2.0}]},
        l1: {"interpolation": "smooth", "keys": [{"time": 0.5, "intensity": 0.0}, {"time": 2.0, "intensity": 3.0}]}}}
    tl = parse_timeline(doc, capture)
    assert tl.duration == 2.0 and tl.fps == 24
    intens = {k: np.ones(3) for k in capture.lights}
    # at the keys: the key's values (intensity · colour), the manifest position until moved
    assert np.allclose(tl.at(0.0, intens).weights[0], [1, 1, 1])
    assert np.allclose(tl.at(1.0, intens).weights[0], [0.2, 0.1, 0.0])
    assert np.allclose(tl.at(1.5, intens).weights[0], [2.0, 1.0, 0.0])  # colour carried over from the previous key
    assert np.allclose(tl.at(0.0, intens).lights.pos[0], p0)
    assert np.allclose(tl.at(1.0, intens).lights.pos[0], p0 + [0.5, 0, 0])
    assert np.allclose(tl.at(0.0, intens).weights[1], 0) and np.allclose(tl.at(3.0, intens).weights[1], 3)
    # continuity: on a fine grid the largest step is bounded by the steepest key segment's slope
    # (linear: 2.0 / 0.5 s = 4 per s; smooth: 1.5 · 3 / 1.5 s = 3 per s) times the step
    dt = 1e-3
    ts = np.arange(0.0, 2.2, dt)
    w = np.array([tl.at(t, intens).weights for t in ts])  # (T, 2, 3)
    pos = np.array([tl.at(t, intens).lights.pos[0] for t in ts])
    steps = np.abs(np.diff(w, axis=0)).max(axis=(0, 2))
    assert steps[0] <= 4.0 * dt * 1.001 and steps[1] <= 3.0 * dt * 1.001
    assert np.linalg.norm(np.diff(pos, axis=0), axis=1).max() <= 0.5 * dt * 1.001
    # and on both sides of every key the values agree to first order
    for t in (0.5, 1.0, 1.5, 2.0):
        a, b = tl.at(t - 1e-7, intens).weights, tl.at(t + 1e-7, intens).weights
        assert np.abs(a - b).max() < 1e-5, t


def test_malformed_timelines_exit_2_naming_the_key(tiny_capture, tmp_path, capsys):
    capture = load_manifest(tiny_capture)
    light = next(iter(capture.lights))
    cases = {
        "lights.L99": {"lights": {"L99": [{"time": 0, "intensity": 1}]}},
        f"lights.{light}.keys[1].time": {"lights": {light: {"keys": [{"time": 0}, {"time": -0.5}]}}},
        f"lights.{light}[2].time": {"lights": {light: [{"time": 0}, {"time": 2}, {"time": 1}]}},
        f"lights.{light}[0].colour": {"lights": {light: [{"time": 0, "colour": [1, 1]}]}},
    }
    for key, doc in cases.items():
        path = _write(tmp_path / "bad.yaml", doc)
        capsys.readouterr()
        code = main(["render", str(tiny_capture), "--work", str(tmp_path / "work"), "--camera", "orbit",
                     "--lighting", str(path), "--out", str(tmp_path / "out")], registry=default_registry())
        err = capsys.readouterr().err
        assert code == 2, (key, err)
        assert key in err, (key, err)
    assert "negative" in main_err(tiny_capture, tmp_path, cases[f"lights.{light}.keys[1].time"], capsys)
    assert "increasing" in main_err(tiny_capture, tmp_path, cases[f"lights.{light}[2].time"], capsys)
    with pytest.raises(TimelineError, match="unknown light id"):
        parse_timeline(cases["lights.L99"], capture)


def main_err(capture_dir, tmp_path, doc, capsys) -> str:
    path = _write(tmp_path / "bad.yaml", doc)
    capsys.readouterr()
    main(["render", str(capture_dir), "--work", str(tmp_path / "work"), "--camera", "orbit", "--lighting", str(path),
          "--out", str(tmp_path / "out")], registry=default_registry())
    return capsys.readouterr().err


# -- camera paths and the student's texture --------------------------------------------------------


def test_camera_paths_look_at_the_garment_and_reject_bad_keys(tmp_path):
    R, t = look_at_pose([2.0, 0.0, 0.5], [0.0, 0.0, 0.0])
    R, t = np.array(R), np.array(t)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0
    cam_pt = R @ np.zeros(3) + t  # the target sits on the optical axis, in front
    assert abs(cam_pt[0]) < 1e-9 and abs(cam_pt[1]) < 1e-9 and cam_pt[2] > 0
    assert (R @ [0, 0, 1.0])[1] < 0  # world up is image up (OpenCV y points down)
    cams = {"cameras": {"c0": {"width": 64, "height": 48, "fx": 60.0, "fy": 60.0, "cx": 31.5, "cy": 23.5, "R": R.tolist(),
                               "t": t.tolist(), "distortion": [0] * 5}}}
    orbit = make_camera_path("orbit:turns=1", cams, ["c0"], [0, 0, 0], (32, 24), 4.0)
    c0, c1 = orbit.at(0.0), orbit.at(2.0)
    centre0 = -np.array(c0["R"]).T @ np.array(c0["t"])
    centre1 = -np.array(c1["R"]).T @ np.array(c1["t"])
    assert np.allclose(centre0, [2.0, 0.0, 0.5], atol=1e-9)  # starts at the first test camera
    assert np.allclose(centre1, [-2.0, 0.0, 0.5], atol=1e-9)  # half a turn at half time
    keys = _write(tmp_path / "path.yaml", {"keys": [{"time": 0, "position": [2, 0, 0.5]}, {"time": 1, "camera": "c0"},
                                                    {"time": 2, "position": [0, 2, 0.5], "fov": 30}]})
    path = make_camera_path(str(keys), cams, ["c0"], [0, 0, 0], (32, 24), 2.0)
    ts = np.linspace(0, 2, 401)
    centres = np.array([-np.array(path.at(t)["R"]).T @ np.array(path.at(t)["t"]) for t in ts])
    assert np.linalg.norm(np.diff(centres, axis=0), axis=1).max() < 0.02  # continuous
    assert np.isclose(path.at(2.0)["fy"], 0.5 * 24 / np.tan(np.radians(15)))
    for doc, key in (({"keys": [{"time": 1, "position": [1, 0, 0]}, {"time": 0.5, "position": [0, 1, 0]}]}, "keys[1].time"),
                     ({"keys": [{"time": 0, "camera": "nope"}]}, "keys[0].camera")):
        with pytest.raises(TimelineError, match=key.replace("[", r"\[").replace("]", r"\]")):
            make_camera_path(str(_write(tmp_path / "bad.yaml", doc)), cams, ["c0"], [0, 0, 0], (32, 24), 2.0)


def test_mesh_texture_is_continuous_across_shared_edges():
    # two triangles sharing the edge (1, 2), walked in opposite directions
    faces = np.array([[0, 1, 2], [3, 2, 1]])
    tex = MeshTexture(faces, 4, 3)
    assert tex.n_texels == 4 + 5 * 2 + 2 * 1  # vertices + edges·(n−1) + faces·(n−1)(n−2)/2
    # corners are the vertices themselves
    ids, w = tex.lookup(torch.tensor([0, 0, 0]), torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    top = ids[torch.arange(3), w.argmax(1)]
    assert top.tolist() == [0, 1, 2] and torch.allclose(w.max(1).values, torch.ones(3))
    # a point on the shared edge: face 0 at (u, v) = (1 − s, s), face 1 at (s, 1 − s) (v1 = 2, v2 = 1)
    for s in (0.1, 0.4, 0.5, 0.9):
        a_ids, a_w = tex.lookup(torch.tensor([0]), torch.tensor([[1 - s, s]]))
        b_ids, b_w = tex.lookup(torch.tensor([1]), torch.tensor([[s, 1 - s]]))
        da = {int(i): float(x) for i, x in zip(a_ids[0], a_w[0]) if x > 1e-6}
        db = {int(i): float(x) for i, x in zip(b_ids[0], b_w[0]) if x > 1e-6}
        assert da.keys() == db.keys() and all(abs(da[k] - db[k]) < 1e-6 for k in da), (s, da, db)
    rng = np.random.default_rng(0)
    uv = rng.dirichlet([1, 1, 1], 200)[:, 1:]
    ids, w = tex.lookup(torch.zeros(200, dtype=torch.long), torch.tensor(uv, dtype=torch.float32))
    assert torch.allclose(w.sum(1), torch.ones(200), atol=1e-6) and (w >= 0).all()
    # barycentrics a rounding error past the far edge (u + v > 1, as Embree can return) stay on it
    for n in (1, 2, 3, 4):
        tex = MeshTexture(faces, 4, n)
        uv = torch.tensor([[0.7, 0.3 + 1e-6], [1.0 + 1e-6, 0.0], [0.0, 1.0 + 1e-6], [0.5, 0.5 + 3e-7]])
        ids, w = tex.lookup(torch.zeros(4, dtype=torch.long), uv)
        assert (ids >= 0).all() and (ids < tex.n_texels).all(), n
        assert torch.allclose(w.sum(1), torch.ones(4), atol=1e-6) and (w >= 0).all()


# -- on the trained field ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_render(tiny_capture, tiny_chain):
    metrics = run_stages(tiny_capture, tiny_chain, CHAIN + ",nerf,render", *_sets(FAST + RENDER))
    return tiny_chain, stage_dir(tiny_chain, "render"), metrics


def _render(capture, work, tmp_path, name, doc, *args):
    lighting = _write(tmp_path / f"{name}.yaml", doc)
    out = tmp_path / name
    code = main(["render", str(capture), "--work", str(work), "--lighting", str(lighting), "--out", str(out),
                 *_sets(FAST + RENDER), *args], registry=default_registry())
    assert code == 0
    return out


def test_timeline_frames_match_render_view_of_the_same_patterns(tiny_capture, tiny_chain, tmp_path):
    from stages.radiance.data import LightTable
    from stages.radiance.model_io import load_model
    from stages.radiance.train import TrainSettings, render_view
    from stages.raycast import MeshCaster

    run_stages(tiny_capture, tiny_chain, CHAIN + ",nerf", *_sets(FAST))
    capture = load_manifest(tiny_capture)
    l0, l1 = list(capture.lights)[:2]
    cam_id = capture.manifest.split.test_cameras[0]
    # frame 0: light l0 alone at weight 1 (its OLAT pattern); frame 1: l0 at [0.5, 0.1, 0.1] and l1 at 1
    doc = {"lights": {l0: [{"time": 0, "intensity": 1.0}, {"time": 1, "intensity": 0.5, "colour": [1, 0.2, 0.2]}],
                      l1: [{"time": 0, "intensity": 0.0}, {"time": 1, "intensity": 1.0}]}}
    out = _render(tiny_capture, tiny_chain, tmp_path, "olat", doc, "--camera", cam_id, "--size", "120x90", "--fps", "1",
                  "--duration", "2", "--linear", "--model", "full")
    frames = [cv2.imread(str(out / f"frame_{i:05d}.png"), cv2.IMREAD_UNCHANGED)[..., ::-1] / 65535.0 for i in (0, 1)]
    log = json.loads((out / "frame_times.json").read_text())
    assert log["frames"] == 2 and len(log["frames_log"]) == 2 and all(f["frame_ms"] > 0 for f in log["frames_log"])

    model, extra = load_model(stage_dir(tiny_chain, "nerf") / "model.pt")
    caster = MeshCaster.from_ply(stage_dir(tiny_chain, "mesh") / "mesh.ply", extra["normal_smoothing"])
    cam = json.loads((stage_dir(tiny_chain, "sfm") / "cameras.json").read_text())["cameras"][cam_id]
    s = 120 / cam["width"]
    small = dict(cam, width=120, height=90, fx=cam["fx"] * s, fy=cam["fy"] * s, cx=(cam["cx"] + 0.5) * s - 0.5,
                 cy=(cam["cy"] + 0.5) * s - 0.5)
    lights = LightTable.from_capture(capture, [l0, l1])
    W = np.array([[[1, 1, 1], [0, 0, 0]], [[0.5, 0.1, 0.1], [1, 1, 1]]], np.float32)
    settings = TrainSettings(samples=extra["samples"], mesh_guided=extra["mesh_guided"],
                             uniform_samples=extra["uniform_samples"])
    ref = render_view(model, small, caster, lights, W, settings, extra["half_width"], extra["shadow_offset"],
                      extra["bbox_margin"])
    ref = np.clip(ref, 0, 1)
    assert ref[0].max() > 0.01 and (ref[0] > 0).mean() > 0.05  # the garment is in view and lit
    for k in (0, 1):
        # same model, camera, samples and shadows: equal up to float32 summation order and the
        # 16-bit quantisation of the frame (half a step: 7.6e-6)
        assert np.abs(frames[k] - ref[k]).max() < 2e-5, k


def test_render_stage_distils_benchmarks_and_previews(tiny_render, tiny_capture, tmp_path):
    work, folder, m = tiny_render
    bench = json.loads((folder / "render_bench.json").read_text())
    runs = bench["runs"]
    assert {(r["model"], r["camera"]) for r in runs} == {(a, b) for a in ("student", "full") for b in ("static", "orbit")}
    for r in runs:
        assert (r["width"], r["height"]) == (64, 48) and r["device"] == "cpu"
        assert r["frames"] == (10 if r["model"] == "student" else 3) == len(r["frame_ms"])
        assert all(v > 0 for v in r["frame_ms"]) and r["latency_ms_p95"] >= r["latency_ms_p50"] > 0
        assert np.isclose(r["fps"], r["frames"] / (sum(r["frame_ms"]) / 1000), rtol=1e-3)
        assert r["peak_mem_mb"] >= 0
    for key in ("render.fps", "render.latency_ms_p50", "render.latency_ms_p95", "render.peak_mem_mb",
                "render.student_psnr_gap_db", "render.student_64x48_fps", "render.full_64x48_latency_ms_p95"):
        assert m[key] is not None and np.isfinite(m[key]), key
    head = next(r for r in runs if r["model"] == "student" and r["camera"] == "orbit")
    assert m["render.fps"] == head["fps"]
    # the student reproduces the full field: measured on tiny after 80 steps, 60 training rays per
    # texel-ish (quarter-size views): student vs full 30.4 dB, gap to the shots 0.05 dB; bounds with margin
    ev = json.loads((folder / "evaluation.json").read_text())
    assert ev["student_vs_full_psnr"] > 25.0
    assert abs(bench["student_psnr_gap_db"]) < 1.5
    assert np.isclose(bench["student_psnr_gap_db"], bench["full_psnr"] - bench["student_psnr"])

    # `pipeline render` with the student: an mp4 and its frame-time log
    capture = load_manifest(tiny_capture)
    light = next(iter(capture.lights))
    doc = {"duration": 0.5, "fps": 8, "lights": {light: [{"time": 0, "colour": [1, 0, 0]}, {"time": 0.5}]}}
    video = _render(tiny_capture, work, tmp_path, "student.mp4", doc, "--camera", "orbit", "--size", "64x48",
                    "--model", "student")
    reader = cv2.VideoCapture(str(video))
    count = 0
    while reader.read()[0]:
        count += 1
    assert count == 4
    assert json.loads(video.with_suffix(".frame_times.json").read_text())["frames"] == 4

    # progressive refinement on a still view: the student first, the full field's image once refined
    cam_id = capture.manifest.split.test_cameras[0]
    doc = {"fps": 4, "duration": 3, "lights": {light: [{"time": 0}]}}
    prog = _render(tiny_capture, work, tmp_path, "prog", doc, "--camera", cam_id, "--size", "96x72",
                   "--model", "progressive", "--linear")
    full = _render(tiny_capture, work, tmp_path, "full", doc, "--camera", cam_id, "--size", "96x72",
                   "--model", "full", "--linear", "--duration", "0.25")
    log = json.loads((prog / "frame_times.json").read_text())["frames_log"]
    refined = [f["refined"] for f in log]
    assert refined[0] == 0.0 and refined[-1] == 1.0 and all(b >= a for a, b in itertools.pairwise(refined))
    first = cv2.imread(str(prog / "frame_00000.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / 65535
    last = cv2.imread(str(prog / f"frame_{len(log) - 1:05d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / 65535
    ref = cv2.imread(str(full / "frame_00000.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / 65535
    assert np.abs(last - ref).max() < 2e-5  # fully refined = the full model
    # while the student's is not a copy: differences well above the 16-bit step (1.5e-5) the refined
    # frame stays within (on tiny's thin-shell field the student is within 7e-4 of the full one)
    assert np.abs(first - ref).max() > 1e-4
