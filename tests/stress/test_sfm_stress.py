"""Stress: sfm (pycolmap) on rigs that cannot or barely can be reconstructed, derived from the tiny
capture: two views, three views rotating about one centre (no parallax), and a duplicated image.
Each ends in a stated outcome: refused with a one-line reason (exit 2), or a documented result."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import yaml

from pipeline.cli import main
from pipeline.registry import default_registry

PATTERNS = ["olat_L00", "olat_L01", "olat_L02"]


def _intrinsics(g: dict, distortion: bool = True) -> dict:
    return {"fx": g["fx"], "fy": g["fy"], "cx": g["cx"], "cy": g["cy"],
            "distortion": g["distortion"] if distortion else []}


def _derive(src: Path, dst: Path, cameras: list[tuple], ground_truth: bool = True) -> Path:
    """A capture of `cameras` = [(new id, source camera, image transform or None, intrinsics)] with
    three OLAT shots each and the intrinsics given (calibrate is skipped: its board is dropped)."""
    m = yaml.safe_load((src / "capture.yaml").read_text())
    dst.mkdir(parents=True)
    m["cameras"] = [{"id": new, "width": 480, "height": 360, "intrinsics": intr} for new, _, _, intr in cameras]
    m["calibration"], m["materials"], m["split"] = [], [], {}
    m.pop("board", None)
    m["shots"] = []
    for new, old, transform, _ in cameras:
        for p in PATTERNS:
            rel = f"images/{new}/{p}.png"
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            if transform is None:
                shutil.copyfile(src / f"images/{old}/{p}.png", dst / rel)
            else:
                image = cv2.imread(str(src / f"images/{old}/{p}.png"), cv2.IMREAD_UNCHANGED)
                assert cv2.imwrite(str(dst / rel), transform(image))
            m["shots"].append({"file": rel, "camera": new, "pattern": p})
    if ground_truth:
        shutil.copytree(src / "ground_truth", dst / "ground_truth")
    else:
        m.pop("ground_truth", None)
    (dst / "capture.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    return dst


def _run(capture: Path, work: Path, capsys) -> tuple[int, dict, str]:
    code = main(["run", str(capture), "--work", str(work), "--json", "--only", "ingest,calibrate,sfm"],
                registry=default_registry())
    out, err = capsys.readouterr()
    return code, json.loads(out)["stages"], err


def _gt(tiny_capture: Path) -> dict:
    return json.loads((tiny_capture / "ground_truth" / "cameras.json").read_text())


def test_two_neighbouring_views_are_refused_with_the_reason(tiny_capture, tmp_path, capsys):
    gt = _gt(tiny_capture)
    cap = _derive(tiny_capture, tmp_path / "cap", [(c, c, None, _intrinsics(gt[c])) for c in ("cam00", "cam01")])
    code, stages, err = _run(cap, tmp_path / "work", capsys)
    assert code == 2 and stages["sfm"]["status"] == "failed"
    assert err.strip().splitlines()[-1].startswith("error: stage sfm: COLMAP registered no model")
    assert "add cameras or give extrinsics" in err
    assert not list((tmp_path / "work").glob("stages/sfm/*/cameras.json"))


def test_pure_rotation_about_one_centre_is_refused(tiny_capture, tmp_path, capsys):
    """Three views of cam00 turned by −6°, 0° and +6° about its own centre (exact homographies
    K R K⁻¹ of its undistorted shots): no parallax, nothing to triangulate."""
    g = _gt(tiny_capture)["cam00"]
    K = np.array([[g["fx"], 0, g["cx"]], [0, g["fy"], g["cy"]], [0, 0, 1.0]])
    D = np.array(g["distortion"])
    cameras = []
    for k, yaw in enumerate((-6.0, 0.0, 6.0)):
        H = K @ cv2.Rodrigues(np.array([0.0, np.radians(yaw), 0.0]))[0] @ np.linalg.inv(K)
        cameras.append((f"rot{k}", "cam00",
                        lambda image, H=H: cv2.warpPerspective(cv2.undistort(image, K, D), H, (480, 360)),
                        _intrinsics(g, distortion=False)))
    cap = _derive(tiny_capture, tmp_path / "cap", cameras, ground_truth=False)
    code, stages, err = _run(cap, tmp_path / "work", capsys)
    assert stages["ingest"]["status"] == "ran"
    assert code == 2 and stages["sfm"]["status"] == "failed"
    assert "error: stage sfm: COLMAP registered no model" in err.strip().splitlines()[-1]


def test_a_duplicated_image_gets_its_original_pose(tiny_capture, tmp_path, capsys):
    """cam00's shots copied byte for byte as a fifth camera: COLMAP registers it at cam00's pose
    (the same image fixes the same pose) and every metric stays finite."""
    gt = _gt(tiny_capture)
    ids = ["cam00", "cam01", "cam02", "cam15"]
    cameras = [(c, c, None, _intrinsics(gt[c])) for c in ids] + [("cam00dup", "cam00", None, _intrinsics(gt["cam00"]))]
    cap = _derive(tiny_capture, tmp_path / "cap", cameras)
    code, stages, err = _run(cap, tmp_path / "work", capsys)
    assert code == 0, err
    (folder,) = (tmp_path / "work" / "stages" / "sfm").iterdir()
    record = json.loads((folder / "cameras.json").read_text())
    cams = record["cameras"]
    assert all(c["registered"] for c in cams.values()) and len(cams) == 5
    assert record["frame"]["kind"] == "normalised"  # no board, no extrinsics: documented frame
    # Normalised frame: unit mean distance, so 1e-4 is 0.01 % of the rig radius (measured 1e-7).
    assert np.linalg.norm(np.subtract(cams["cam00dup"]["center"], cams["cam00"]["center"])) < 1e-4
    rel = np.array(cams["cam00dup"]["R"]) @ np.array(cams["cam00"]["R"]).T
    assert np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1))) < 0.01
    metrics = json.loads((tmp_path / "work" / "report" / "metrics.json").read_text())["metrics"]
    assert metrics["sfm.registered"] == metrics["sfm.images"] == 5
    # The pose errors against ground truth are not bounded here: four tiny views give a weak model
    # with or without the duplicate (measured 17° median without it, 25° with it).
    for v in (metrics["sfm.reproj_err_px"], metrics["sfm.rot_err_deg_max"], metrics["sfm.center_err_rel_max"]):
        assert np.isfinite(v)
