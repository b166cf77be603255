"""Stage mesh: the tiny capture end to end (accuracy against ground truth, outputs) and bad inputs."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import RunConfig
from pipeline.errors import StageInputError
from pipeline.stage import StageContext, UpstreamView
from stages.mesh import Mesh, MeshConfig
from tests.stages.conftest import run_stages, stage_dir

STAGES = "ingest,calibrate,sfm,mesh"


@pytest.fixture(scope="module")
def tiny_mesh(tiny_capture, tiny_chain):
    """The shared chain's mesh (default settings); re-running it is cached and refreshes the report."""
    metrics = run_stages(tiny_capture, tiny_chain, STAGES)
    return tiny_chain, stage_dir(tiny_chain, "mesh"), metrics


def test_tiny_mesh_is_close_to_the_ground_truth(tiny_mesh):
    _, _, m = tiny_mesh
    # Measured on tiny (seed 0) with these settings in two runs: chamfer_rel 0.0049-0.0051,
    # F-score 0.917-0.918 (precision 0.995-0.997, recall 0.85; tiny's single-sample renders of
    # the sequinned hem band match poorly). Tolerances leave about 50 % margin on the distances.
    assert m["mesh.chamfer_rel"] < 0.008
    assert m["mesh.fscore"] > 0.85
    assert m["mesh.precision"] > 0.97
    assert 0 < m["mesh.depth_coverage"] <= 1


def test_outputs_mesh_preview_and_depth_maps(tiny_mesh, tiny_capture):
    import open3d as o3d

    _, folder, m = tiny_mesh
    mesh = o3d.io.read_triangle_mesh(str(folder / "mesh.ply"))
    preview = o3d.io.read_triangle_mesh(str(folder / "mesh_preview.ply"))
    faces = np.asarray(mesh.triangles)
    assert len(faces) == m["mesh.faces"] > 10_000
    assert 0 < len(preview.triangles) <= MeshConfig().preview_faces
    assert np.isfinite(np.asarray(mesh.vertices)).all()
    # Thin cloth stays an open sheet: TSDF meshes only observed space (no closed blob).
    assert not mesh.is_watertight()
    sfm_dir = next((folder.parent.parent / "sfm").iterdir())
    cameras = json.loads((sfm_dir / "cameras.json").read_text())["cameras"]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    registered = [k for k, c in cameras.items() if c["registered"]]
    for cam_id in registered:
        c = cameras[cam_id]
        depth = np.load(folder / "depth" / f"{cam_id}.npy")
        assert depth.shape == (c["height"], c["width"]) and depth.dtype == np.float32
        assert np.isfinite(depth).all() and (depth >= 0).all()
        assert (depth > 0).mean() > 0.05
    # The depth maps are on the original (distorted) pixel grid: rays through valid pixels hit
    # the mesh at the stored depth.
    import cv2

    c = cameras[registered[0]]
    depth = np.load(folder / "depth" / f"{registered[0]}.npy")
    v, u = np.nonzero(depth > 0)
    K = np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1.0]])
    norm = cv2.undistortPoints(np.stack([u, v], 1).astype(np.float64).reshape(-1, 1, 2), K,
                               np.array(c["distortion"])).reshape(-1, 2)
    R, t = np.array(c["R"]), np.array(c["t"])
    dirs = np.concatenate([norm, np.ones((len(norm), 1))], 1) @ R  # camera z = 1
    origins = np.broadcast_to(-R.T @ t, dirs.shape)
    hit = scene.cast_rays(o3d.core.Tensor(np.concatenate([origins, dirs], 1).astype(np.float32)))["t_hit"].numpy()
    ok = np.isfinite(hit)
    assert ok.mean() > 0.9
    assert np.median(np.abs(hit[ok] - depth[v, u][ok]) / depth[v, u][ok]) < 0.01


def _context(tmp_path: Path, cameras: dict, config: MeshConfig | None = None) -> StageContext:
    tmp_path.mkdir(parents=True, exist_ok=True)
    ingest = tmp_path / "ingest"
    sfm = tmp_path / "sfm"
    ingest.mkdir()
    sfm.mkdir()
    index = {"cameras": {k: {"width": 8, "height": 6, "array": f"shots/{k}.npy", "mask": f"masks/{k}.png",
                             "best_shot": 0, "shots": []} for k in cameras}}
    (ingest / "index.json").write_text(json.dumps(index))
    (sfm / "cameras.json").write_text(json.dumps({"frame": {}, "cameras": cameras}))
    out = tmp_path / "out"
    out.mkdir()
    upstream = {"ingest": UpstreamView("ingest", "ran", "", ingest, {"index": "index.json"}, {}),
                "sfm": UpstreamView("sfm", "ran", "", sfm, {"cameras": "cameras.json", "model": "sparse/0"}, {})}
    return StageContext(name="mesh", capture=None, config=config or MeshConfig(), run_config=RunConfig(threads=1),
                        out_dir=out, upstream=upstream, log=logging.getLogger("test_mesh"),
                        log_path=tmp_path / "log", declared_inputs=frozenset())


def test_fewer_than_two_registered_cameras_is_an_input_error(tmp_path):
    ctx = _context(tmp_path, {"cam00": {"registered": True}, "cam01": {"registered": False}})
    with pytest.raises(StageInputError, match="at least 2 registered cameras"):
        Mesh().run(ctx)


def test_bad_settings_are_input_errors(tmp_path):
    ctx = _context(tmp_path, {"cam00": {"registered": True}, "cam01": {"registered": True}},
                   MeshConfig(window=6, match_median=False))
    with pytest.raises(StageInputError, match="window=6.*match on something"):
        Mesh().run(ctx)
    ctx = _context(tmp_path / "smooth", {"cam00": {"registered": True}, "cam01": {"registered": True}},
                   MeshConfig(refine_smooth_px=-1.0))
    with pytest.raises(StageInputError, match="refine_smooth_px=-1.0"):
        Mesh().run(ctx)
    ctx = _context(tmp_path / "holes", {"cam00": {"registered": True}, "cam01": {"registered": True}},
                   MeshConfig(hull_hole_reject_rel=1.0))
    with pytest.raises(StageInputError, match=r"hull_hole_reject_rel=1.0 \(0 ≤ hull_hole_reject_rel < 1\)"):
        Mesh().run(ctx)


def test_matching_never_uses_test_patterns():
    """The radiance field is scored on the test patterns' images, so geometry must not see them."""
    shots = [{"pattern": p, "garment_level": lvl} for p, lvl in
             (("olat_L00", 0.1), ("all_on", 0.5), ("colour_2", 0.9), ("colour_0", 0.3))]
    index = {"cameras": {"a": {"shots": shots}, "b": {"shots": shots[:3]}}}
    assert Mesh._patterns(index, ["a", "b"]) == ["colour_2", "all_on", "olat_L00"]
    assert Mesh._patterns(index, ["a", "b"], {"colour_2"}) == ["all_on", "olat_L00"]
    with pytest.raises(StageInputError, match="training lighting pattern"):
        Mesh._patterns(index, ["a", "b"], {"colour_2", "all_on", "olat_L00"})


def test_the_refinement_sweep_says_what_it_kept_and_turns_off(tiny_mesh, tiny_capture, tmp_path):
    import shutil

    chain, folder, _ = tiny_mesh
    info = json.loads((folder / "mesh.json").read_text())
    assert info["refinement"]["applied"] and info["refinement"]["scale"] == 1.0
    assert 0.3 < info["refinement"]["kept"] <= 1 and 0 <= info["refinement"]["filled"] < 0.5
    assert 0 <= info["refinement"]["hull_filled"] < 0.1  # the coverage fill: a few pixels at most
    work = tmp_path / "work"
    shutil.copytree(chain, work, ignore=shutil.ignore_patterns("mesh", "normals"))
    m = run_stages(tiny_capture, work, STAGES, "--set", "mesh.refine_scale=0")
    assert json.loads((stage_dir(work, "mesh") / "mesh.json").read_text())["refinement"] == \
        {"scale": 0.0, "applied": False}
    assert m["mesh.chamfer_rel"] < 0.008 and m["mesh.fscore"] > 0.85  # the first mesh alone
