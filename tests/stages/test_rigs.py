"""Rigs as studios have them: every pose given (no SfM), some poses given (SfM in their frame,
a bad entry named), one camera under a light dome (no mesh, photometric stereo alone), and the
ground-truth layout a real benchmark brings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.registry import default_registry
from tests.stages.conftest import CHAIN, posed_capture, stage_dir

SFM = "ingest,calibrate,sfm"


def _run(capture, work, only: str, capfd, *args: str) -> tuple[dict, str]:
    code = main(["run", str(capture), "--work", str(work), "--json", "--only", only, *args],
                registry=default_registry())
    out, err = capfd.readouterr()
    assert code == 0, err
    return json.loads(out)["stages"], err


def _record(work, stage: str) -> dict:
    return json.loads((stage_dir(work, stage) / "_record.json").read_text())


def _cameras(work) -> dict:
    return json.loads((stage_dir(work, "sfm") / "cameras.json").read_text())


def _rotate(R, axis, degrees: float) -> list:
    import cv2

    dR, _ = cv2.Rodrigues(np.radians(degrees) * np.asarray(axis, float) / np.linalg.norm(axis))
    return (dR @ np.asarray(R)).tolist()


def test_a_calibrated_rig_runs_the_chain_at_its_given_poses(tiny_capture, tmp_path, capfd):
    """Every camera's intrinsics and extrinsics in the manifest: calibrate skips, sfm triangulates
    at the given poses instead of mapping, and mesh and normals run on them (without the mesh's
    refinement sweep, to keep the test short)."""
    capture = posed_capture(tiny_capture, tmp_path / "rig", intrinsics=True)
    work = tmp_path / "work"
    stages, err = _run(capture, work, CHAIN, capfd, "--set", "mesh.refine_scale=0")
    assert stages["calibrate"]["status"] == "skipped"
    assert stages["calibrate"]["reason"] == "intrinsics are given in the manifest for every camera"
    assert all(stages[s]["status"] == "ran" for s in ("ingest", "sfm", "mesh", "normals"))
    assert "skipped mapping: the manifest gives extrinsics for every camera" in err
    doc = _cameras(work)
    assert doc["frame"]["kind"] == "stage" and doc["frame"]["source"] == "manifest"
    assert doc["frame"]["given_contradicted"] == {}
    gt = json.loads((tiny_capture / "ground_truth" / "cameras.json").read_text())
    for cam_id, cam in doc["cameras"].items():
        assert cam["pose_source"] == "manifest" and cam["intrinsics_source"] == "manifest"
        assert np.allclose(cam["R"], gt[cam_id]["R"], atol=1e-9) and np.allclose(cam["t"], gt[cam_id]["t"], atol=1e-9)
        assert cam["fx"] == pytest.approx(gt[cam_id]["fx"], rel=1e-9)
    given = _record(work, "sfm")["metrics"]
    assert given["sfm.poses_given"] == 16 and given["sfm.points3d"] > 300
    assert given["sfm.stage_rot_err_deg_median"] < 1e-4
    # tiny, seed 0, no refinement sweep: Chamfer 0.0026, F-score 0.986, fused normals 7.54°. With
    # the sweep (the default), given against SfM poses: Chamfer 0.0023 / 0.0025, F-score 0.987 /
    # 0.984, fused normals 6.77° / 7.91°.
    ours = {**_record(work, "mesh")["metrics"], **_record(work, "normals")["metrics"]}
    assert ours["mesh.chamfer_rel"] < 0.0035 and ours["mesh.fscore"] > 0.97
    assert ours["normals.mae_deg"] < 9.0


def test_a_given_pose_the_matches_contradict_is_named(tiny_capture, tmp_path, capfd):
    """All poses given, intrinsics given for half the cameras and calibrated for the others; one
    given pose 25 cm off is named, in the terminal, cameras.json and the report."""
    def edit(manifest, gt):
        for i, cam in enumerate(manifest["cameras"]):
            if i % 2 == 0:
                g = gt[cam["id"]]
                cam["intrinsics"] = {"fx": g["fx"], "fy": g["fy"], "cx": g["cx"], "cy": g["cy"],
                                     "distortion": g["distortion"]}
            if cam["id"] == "cam05":
                cam["extrinsics"]["t"] = (np.asarray(cam["extrinsics"]["t"]) + [0.25, 0.0, 0.0]).tolist()

    capture = posed_capture(tiny_capture, tmp_path / "rig", edit=edit)
    work = tmp_path / "work"
    stages, err = _run(capture, work, SFM, capfd)
    assert stages["calibrate"]["status"] == "ran"
    assert "WARNING: the given pose of cam05 disagrees with the matches" in err
    doc = _cameras(work)
    assert set(doc["frame"]["given_contradicted"]) == {"cam05"}
    assert {k: c["intrinsics_source"] for k, c in doc["cameras"].items()} == \
        {f"cam{i:02d}": "manifest" if i % 2 == 0 else "calibrate" for i in range(16)}
    tables = _sfm_report_tables(capture, work, tmp_path)
    assert {row[1] for row in tables["Where the poses and intrinsics came from"]["rows"]} == {"manifest", "calibrate"}
    verdicts = {row[0]: row[3] for row in tables["Given poses against the matches"]["rows"]}
    assert verdicts["cam05"] != "agrees" and verdicts["cam04"] == "agrees"


def _sfm_report_tables(capture, work, tmp_path) -> dict:
    """The report's camera-pose section built from the sfm stage's output alone."""
    import logging

    from pipeline.config import RunConfig
    from pipeline.manifest import load_manifest
    from pipeline.stage import StageContext, UpstreamView
    from stages.evaluate import EvaluateConfig
    from stages.evaluation import sections

    folder = stage_dir(work, "sfm")
    record = json.loads((folder / "_record.json").read_text())
    upstream = {"sfm": UpstreamView("sfm", "cached", "", folder, record["artifacts"], record["metrics"])}
    (tmp_path / "eval").mkdir()
    ctx = StageContext(name="evaluate", capture=load_manifest(capture), config=EvaluateConfig(),
                       run_config=RunConfig(threads=1), out_dir=tmp_path / "eval", upstream=upstream,
                       log=logging.getLogger("test_rigs"), log_path=tmp_path / "log", declared_inputs=frozenset())
    section = sections.sfm_section(sections.Evaluation(ctx, tmp_path / "eval"))
    return {t["title"]: t for t in section.tables}


def test_a_partly_known_rig_registers_every_camera_in_the_given_frame(tiny_capture, tiny_chain, tmp_path, capfd):
    """Extrinsics for 4 of 16 cameras: SfM registers all, in the given frame (no similarity needed
    to score it), the given poses held exactly, about as accurate as full SfM (tiny, seed 0:
    median 0.12°, worst 0.43° against full SfM's 0.09° and 0.19°; the tiny rig's few features
    make either figure move by a tenth of a degree with the mapper's path)."""
    given_ids = ["cam00", "cam04", "cam08", "cam12"]
    capture = posed_capture(tiny_capture, tmp_path / "rig", pose_ids=given_ids)
    work = tmp_path / "work"
    _, err = _run(capture, work, SFM, capfd)
    assert "stage frame from 4 given poses (held fixed)" in err
    metrics = _record(work, "sfm")["metrics"]
    full = _record(tiny_chain, "sfm")["metrics"]
    assert metrics["sfm.registered"] == metrics["sfm.images"] == 16
    assert metrics["sfm.rot_err_deg_median"] <= full["sfm.rot_err_deg_median"] + 0.1
    assert metrics["sfm.rot_err_deg_max"] <= max(full["sfm.rot_err_deg_max"], 1.0)
    assert metrics["sfm.stage_rot_err_deg_median"] < 0.3 and metrics["sfm.stage_scale_err"] < 0.005
    doc = _cameras(work)
    assert doc["frame"]["source"] == "manifest" and doc["frame"]["given_rejected"] == []
    assert set(doc["frame"]["given_residuals"]) == set(given_ids)
    gt = json.loads((tiny_capture / "ground_truth" / "cameras.json").read_text())
    for cam_id, cam in doc["cameras"].items():
        assert cam["pose_source"] == ("manifest" if cam_id in given_ids else "sfm")
        if cam_id in given_ids:
            assert np.allclose(cam["R"], gt[cam_id]["R"], atol=1e-9) and np.allclose(cam["t"], gt[cam_id]["t"], atol=1e-9)


def test_a_bad_entry_among_the_given_poses_is_named_and_left_out(tiny_capture, tmp_path, capfd):
    given_ids = ["cam00", "cam04", "cam08", "cam12"]

    def turn_cam04(manifest, gt):
        cam = next(c for c in manifest["cameras"] if c["id"] == "cam04")
        cam["extrinsics"]["R"] = _rotate(cam["extrinsics"]["R"], [0.3, 1.0, 0.2], 12.0)

    capture = posed_capture(tiny_capture, tmp_path / "rig", pose_ids=given_ids, edit=turn_cam04)
    work = tmp_path / "work"
    _, err = _run(capture, work, SFM, capfd)
    assert "WARNING: the given pose of cam04 disagrees with the SfM fit by 1" in err
    doc = _cameras(work)
    assert doc["frame"]["given_rejected"] == ["cam04"]
    assert doc["frame"]["given_residuals"]["cam04"]["rot_deg"] > 10.0
    assert max(r["rot_deg"] for k, r in doc["frame"]["given_residuals"].items() if k != "cam04") < 3.0
    assert doc["cameras"]["cam04"]["pose_source"] == "sfm"
    used = {row[0]: row[4] for row in _sfm_report_tables(capture, work, tmp_path)["Given poses against the SfM fit"]["rows"]}
    assert used == {"cam00": "held fixed", "cam04": "no: contradicted", "cam08": "held fixed", "cam12": "held fixed"}
    metrics = _record(work, "sfm")["metrics"]
    assert metrics["sfm.registered"] == 16 and metrics["sfm.rot_err_deg_median"] < 0.4


@pytest.fixture(scope="module")
def single_camera(tmp_path_factory):
    from sample_data_gen import generate

    return generate(tmp_path_factory.mktemp("single") / "dome", size="tiny", seed=0, single_camera=True,
                    progress=False)


def test_one_camera_under_the_dome_gives_photometric_normals_and_skips_what_needs_views(single_camera, tmp_path,
                                                                                        capfd):
    code = main(["run", str(single_camera), "--work", str(tmp_path / "work"), "--json"], registry=default_registry())
    out, err = capfd.readouterr()
    assert code == 0, err
    stages = json.loads(out)["stages"]
    mesh_reason = "one camera (cam08): a mesh needs two or more views"
    assert stages["mesh"] == {"status": "skipped", "reason": mesh_reason, "seconds": 0.0}
    for name in ("nerf", "render"):
        assert stages[name]["status"] == "skipped" and stages[name]["reason"] == f"needs mesh, which is skipped ({mesh_reason})"
    assert all(stages[s]["status"] == "ran" for s in ("calibrate", "ingest", "sfm", "normals", "evaluate"))
    assert "skipped mesh normals and shadow rays" in err and "photometric stereo runs alone" in err
    doc = json.loads((stage_dir(tmp_path / "work", "sfm") / "cameras.json").read_text())
    assert doc["frame"]["source"] == "manifest" and doc["cameras"]["cam08"]["intrinsics_source"] == "calibrate"
    metrics = _record(tmp_path / "work", "normals")["metrics"]
    assert metrics["normals.ps_views"] == 1 and "normals.mesh.mae_deg" not in metrics
    # tiny, seed 0, 32 lights: least squares 19.1°, robust 10.0° (7.2° where it made its own
    # estimate, 86 % of the garment; sequins abstain most).
    assert metrics["normals.robust.mae_deg"] < metrics["normals.ls.mae_deg"] - 5.0
    assert metrics["normals.ps_pixels.robust.mae_deg"] < 9.0
    assert metrics["normals.robust.cotton.mae_deg"] < 8.0
    listing = json.loads((stage_dir(tmp_path / "work", "normals") / "normals" / "index.json").read_text())
    assert "mesh" not in listing["cameras"]["cam08"]
    sections = json.loads((stage_dir(tmp_path / "work", "evaluate") / "sections.json").read_text())["sections"]
    normals = next(s for s in sections if s["stage"] == "normals")
    assert len(normals["figures"]) == 3


def test_the_generator_keeps_the_rigs_camera_and_garment_for_one_camera(single_camera, tiny_capture):
    import yaml

    one = yaml.safe_load((single_camera / "capture.yaml").read_text())
    rig = yaml.safe_load((tiny_capture / "capture.yaml").read_text())
    assert [c["id"] for c in one["cameras"]] == [rig["split"]["test_cameras"][0]] == ["cam08"]
    assert one["split"]["test_cameras"] == [] and len(one["lights"]) - 6 == 32  # 6 spots of the dynamic sequence
    gt_one = json.loads((single_camera / "ground_truth" / "cameras.json").read_text())["cam08"]
    gt_rig = json.loads((tiny_capture / "ground_truth" / "cameras.json").read_text())["cam08"]
    assert gt_one == gt_rig and one["cameras"][0]["extrinsics"]["t"] == pytest.approx(gt_rig["t"], abs=1e-12)
    assert (single_camera / "ground_truth" / "mesh.ply").read_bytes() == (tiny_capture / "ground_truth" / "mesh.ply").read_bytes()


# ---------------------------------------------------------------------------------------------
# The ground-truth layout of a real benchmark


def test_normal_maps_read_the_same_from_npy_png_and_mat(tmp_path):
    """One normal in OpenGL axes (x right, y up, z towards the viewer) stored three ways reads
    back in OpenCV axes: (x, −y, −z)."""
    import cv2
    from scipy.io import savemat

    from stages.ground_truth import read_normals

    n = np.zeros((2, 3, 3))
    n[0, 0] = [0.6, 0.0, 0.8]  # tilted right, towards the viewer
    n[1, 2] = [0.0, 0.6, 0.8]  # tilted up
    np.save(tmp_path / "normal.npy", n)
    savemat(tmp_path / "normal.mat", {"Normal_gt": n})
    png = np.where(np.linalg.norm(n, axis=2, keepdims=True) > 0, np.round((n + 1) / 2 * 65535), 0).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "normal.png"), png[..., ::-1])
    expected = np.zeros_like(n)
    expected[0, 0] = [0.6, 0.0, -0.8]
    expected[1, 2] = [0.0, -0.6, -0.8]
    for name in ("normal.npy", "normal.mat", "normal.png"):
        got = read_normals(tmp_path / name, "opengl", "Normal_gt")
        assert np.allclose(got, expected, atol=3e-5), name
    assert np.allclose(read_normals(tmp_path / "normal.npy"), n)
    savemat(tmp_path / "two.mat", {"a": n, "b": n})
    with pytest.raises(ValueError, match="name the normal array with normals.mat_key"):
        read_normals(tmp_path / "two.mat")


def test_the_fit_to_given_poses_leaves_out_the_entry_that_contradicts_it():
    """Five cameras on a ring; the model is the rig under a known similarity (scale 0.5, 30° about
    z, shifted). With one given centre 40 cm off, the fit recovers the similarity from the other
    four, names that camera and puts its residual at 0.4 m; the others' residuals are 0."""
    from stages.poses import fit_to_given

    ring = [np.array([2.0 * np.cos(a), 2.0 * np.sin(a), 0.3 * i]) for i, a in enumerate(np.linspace(0, 5, 5))]
    Rz = np.array([[np.cos(0.5236), -np.sin(0.5236), 0], [np.sin(0.5236), np.cos(0.5236), 0], [0, 0, 1.0]])
    given, centres, rotations = {}, {}, {}
    for i, c in enumerate(ring):
        R = _rotate(np.eye(3), [0.2, 1.0, 0.1 * i], 40.0 * i)
        k = f"c{i}"
        given[k] = (np.array(R), -np.array(R) @ c)
        model_c = Rz.T @ (c - [0.1, 0.2, 0.3]) / 0.5  # the model's frame: X_given = 0.5 Rz X + t
        centres[k], rotations[k] = model_c, np.array(R) @ Rz
    bad_c = ring[2] + [0.4, 0.0, 0.0]
    given["c2"] = (given["c2"][0], -given["c2"][0] @ bad_c)
    fit = fit_to_given(centres, rotations, given, max_deg=3.0, max_rel=0.03)
    assert fit.rejected == ["c2"] and fit.used == ["c0", "c1", "c3", "c4"]
    assert fit.scale == pytest.approx(0.5) and np.allclose(fit.rotation, Rz, atol=1e-9)
    assert fit.residuals["c2"]["center"] == pytest.approx(0.4, abs=1e-9)
    assert max(fit.residuals[k]["center"] for k in fit.used) < 1e-9
    assert max(fit.residuals[k]["rot_deg"] for k in fit.used) < 1e-5  # arccos near 1 resolves ~1e-6°


def test_one_camera_without_enough_one_light_shots_is_refused_with_one_line(single_camera, tmp_path, capfd):
    """No mesh (one view) and 2 one-light shots (3 are needed): nothing to compute normals from."""
    import os
    import shutil

    import yaml

    capture = tmp_path / "few"
    shutil.copytree(single_camera, capture, ignore=shutil.ignore_patterns(".pipeline", "capture.yaml"),
                    copy_function=os.link)
    manifest = yaml.safe_load((single_camera / "capture.yaml").read_text())
    manifest["shots"] = [s for s in manifest["shots"] if s["pattern"] in ("olat_L00", "olat_L01", "all_on")]
    manifest["split"]["test_patterns"] = []
    (capture / "capture.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    code = main(["run", str(capture), "--work", str(tmp_path / "work"), "--only", "ingest,calibrate,sfm,normals"],
                registry=default_registry())
    err = capfd.readouterr().err
    assert code == 2
    assert err.strip().splitlines()[-1].startswith("error: stage normals: normals: no camera has a mesh or 3 or more "
                                                   "one-light shots")
    assert "skipped photometric stereo of cam08: it has 2 one-light shots; 3 or more are needed" in err
