"""Stage normals on the tiny capture after the real chain (ingest → calibrate → sfm → mesh):
accuracy against ground truth, outputs, and the photometric-stereo skip rules.

The skip rules are checked by running the stage on the chain's own artifacts with one thing
changed (a single-light manifest; a cameras.json that says its frame is normalised)."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.config import RunConfig
from pipeline.manifest import load_manifest
from pipeline.stage import StageContext, UpstreamView
from stages.normals import Normals, NormalsConfig
from tests.stages.conftest import CHAIN, run_stages, stage_dir


@pytest.fixture(scope="module")
def tiny_normals(tiny_capture, tiny_chain):
    metrics = run_stages(tiny_capture, tiny_chain, CHAIN)  # cached: a fresh report of the chain
    return tiny_chain, metrics


def _context(capture_dir: Path, work: Path, tmp_path: Path, frame_kind: str | None = None) -> StageContext:
    """The normals stage's context over the chain's artifacts (optionally with another frame kind)."""
    views = {}
    for name in ("ingest", "sfm", "mesh"):
        folder = stage_dir(work, name)
        record = json.loads((folder / "_record.json").read_text())
        views[name] = UpstreamView(name, "cached", "", folder, record["artifacts"], {})
    if frame_kind is not None:
        sfm = tmp_path / "sfm"
        shutil.copytree(views["sfm"].dir, sfm)
        doc = json.loads((sfm / "cameras.json").read_text())
        doc["frame"]["kind"] = frame_kind
        (sfm / "cameras.json").write_text(json.dumps(doc))
        views["sfm"] = UpstreamView("sfm", "cached", "", sfm, views["sfm"].artifacts, {})
    out = tmp_path / "out"
    out.mkdir()
    return StageContext(name="normals", capture=load_manifest(capture_dir), config=NormalsConfig(),
                        run_config=RunConfig(threads=2), out_dir=out, upstream=views,
                        log=logging.getLogger("test_normals"), log_path=tmp_path / "log",
                        declared_inputs=frozenset())


def test_tiny_normals_within_tolerance(tiny_normals):
    _, m = tiny_normals
    # Measured on tiny (seed 0; 16 views, 6 lights) after the real chain: fused MAE 12.2° (median
    # 7.0°, 73 % below 11.25°), mesh 12.9°, cotton fused 5.9°; least squares 25.1°. tiny's mesh
    # misses much of the sequinned hem band (35° there) and robust PS needs 4+ usable lights, which
    # 6 lights give on 17 % of the pixels; there it beats least squares everywhere (cotton 1.3° vs
    # 23.2°, silk 5.0° vs 22.3°, velvet 16.5° vs 39.2°). `small` is the set held to the targets.
    assert m["normals.views"] == m["normals.ps_views"] == 16
    assert m["normals.coverage"] > 0.97
    assert m["normals.mae_deg"] == m["normals.fused.mae_deg"] < 16.0
    assert m["normals.fused.mae_deg"] <= m["normals.mesh.mae_deg"] + 0.5
    assert m["normals.fused.cotton.mae_deg"] < 8.0
    assert m["normals.pct_below_11_25"] > 60.0
    assert m["normals.median_deg"] < m["normals.mae_deg"]
    assert m["normals.robust.mae_deg"] < 0.7 * m["normals.ls.mae_deg"]
    for kind in ("cotton", "denim", "silk", "velvet", "sequins"):
        for est in ("ls", "robust", "mesh", "fused"):
            assert f"normals.{est}.{kind}.mae_deg" in m
    for kind in ("cotton", "silk", "velvet"):
        assert m[f"normals.ps_pixels.robust.{kind}.mae_deg"] < 0.8 * m[f"normals.ps_pixels.ls.{kind}.mae_deg"]
    assert m["normals.robust.seconds"] > 0 and m["normals.ls.seconds"] > 0
    # tiny has six lights: too few for the specular and sheen lobes, which the stage says.
    assert m["normals.lobes.fraction"] == 0 and m["normals.lobes.mae_deg"] == m["normals.robust.mae_deg"]
    notes = json.loads((stage_dir(tiny_normals[0], "normals") / "_record.json").read_text())["notes"]
    assert any(n["skipped"] == "specular and sheen lobes" and "at most 6 one-light shots" in n["reason"]
               for n in notes)


def test_outputs_are_consistent(tiny_normals, tiny_capture):
    work, _ = tiny_normals
    folder = stage_dir(work, "normals")
    index = json.loads((folder / "normals" / "index.json").read_text())
    cams = json.loads((stage_dir(work, "sfm") / "cameras.json").read_text())["cameras"]
    assert sorted(index["cameras"]) == sorted(k for k, c in cams.items() if c["registered"])
    for cam_id, files in index["cameras"].items():
        world = np.load(folder / "normals" / files["world"]).astype(np.float32)
        camera = np.load(folder / "normals" / files["camera"]).astype(np.float32)
        conf = np.load(folder / "normals" / files["confidence"]).astype(np.float32)
        albedo = np.load(folder / "normals" / files["albedo"]).astype(np.float32)
        assert world.shape == camera.shape == albedo.shape == (360, 480, 3) and conf.shape == (360, 480)
        for a in (world, camera, conf, albedo):
            assert np.isfinite(a).all()
        fg = np.linalg.norm(world, axis=2) > 0.5
        assert fg.mean() > 0.05
        assert np.allclose(np.linalg.norm(world[fg], axis=1), 1.0, atol=2e-3)
        assert np.allclose(camera[fg], world[fg] @ np.array(cams[cam_id]["R"]).T, atol=3e-3)
        assert camera[fg][:, 2].mean() < -0.5  # facing the camera (OpenCV: camera looks down +z)
        assert 0.0 <= conf.min() and conf.max() <= 1.0 and conf[fg].mean() > 0.15
        assert (albedo[fg] > 0).mean() > 0.5


def test_single_lighting_condition_skips_photometric_stereo(tiny_capture, tiny_chain, tmp_path):
    capture = tmp_path / "one_light"
    capture.mkdir()
    manifest = yaml.safe_load((tiny_capture / "capture.yaml").read_text())
    manifest["shots"] = [s for s in manifest["shots"] if s["pattern"] == "all_on"]
    manifest["split"] = {"test_cameras": [], "test_patterns": []}
    manifest["calibration"] = []
    manifest.pop("ground_truth")
    for rel in [s["file"] for s in manifest["shots"]] + [m["swatch"] for m in manifest["materials"]]:
        (capture / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(tiny_capture / rel, capture / rel)
    (capture / "capture.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    ctx = _context(capture, tiny_chain, tmp_path)
    result = Normals().run(ctx)
    assert {"skipped": "photometric stereo",
            "reason": "the capture has a single lighting condition; the output is the mesh normals"} in ctx.notes
    assert result.metrics["normals.ps_views"] == 0 and "normals.ls.mae_deg" not in result.metrics


def test_normalised_frame_skips_photometric_stereo(tiny_capture, tiny_chain, tmp_path):
    ctx = _context(tiny_capture, tiny_chain, tmp_path, frame_kind="normalised")
    result = Normals().run(ctx)
    assert any(n["skipped"] == "photometric stereo" and "normalised frame" in n["reason"] for n in ctx.notes)
    assert result.metrics["normals.ps_views"] == 0
