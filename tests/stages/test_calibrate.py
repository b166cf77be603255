"""calibrate: ChArUco intrinsics per camera / shared-lens group, through the real CLI.

Tolerances come from measurements on an earlier tiny (12 cameras 480x360, 5 board photos each;
seeds 0, 1, 2): worst camera focal error 0.26 / 0.27 / 0.21 %, principal point 1.3 / 1.8 /
1.8 px, reprojection RMS 0.051 / 0.044 / 0.047 px; today's tiny (16 cameras, 4 photos, seed 0)
measures 0.17 %, 0.98 px, 0.051 px. (Tiny's few small photos pin the lens down
far less than `small`'s ten: 0.07 %, 0.44 px, 0.024 px.) The bounds leave 2-4x headroom over the
worst of those while the detector's corners without our refinement (seed 0: 0.52 %, 6.7 px,
0.11 px RMS) fail the principal-point bound.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.cli import main
from pipeline.manifest import Board
from pipeline.registry import Registry
from stages.calibrate import Calibrate, CalibrateConfig
from stages.calibration import GroupRefused, calibrate_group
from stages.charuco import View, check_geometry, make_board

PRESETS = Path(__file__).resolve().parents[2] / "configs"
FOCAL_REL_TOL = 0.006  # measured max 0.0027 (tiny seeds 0-2)
PRINCIPAL_POINT_TOL_PX = 4.0  # measured max 1.8 px
RMS_TOL_PX = 0.15  # measured max 0.051 px


def registry() -> Registry:
    return Registry.of([Calibrate()], presets_dir=PRESETS)


def run_cli(capture: Path, work: Path, *extra: str) -> int:
    return main(["run", str(capture), "--work", str(work), *extra], registry=registry())


def stage_dir(work: Path) -> Path:
    (folder,) = (work / "stages" / "calibrate").iterdir()
    return folder


def read_intrinsics(work: Path) -> dict:
    return json.loads((stage_dir(work) / "intrinsics.json").read_text())["cameras"]


def error_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, text
    return lines[0]


def subset_capture(src: Path, dst: Path, cameras: list[str], edit=None) -> Path:
    """A copy of `src` with only `cameras` (their board photos, one garment shot each and the
    ground-truth cameras), so that a test runs fast and may alter files. `edit(manifest)` may
    change the manifest before it is written."""
    m = yaml.safe_load((src / "capture.yaml").read_text())
    m["cameras"] = [c for c in m["cameras"] if c["id"] in cameras]
    m["calibration"] = [c for c in m["calibration"] if c["camera"] in cameras]
    shots = {}
    for shot in m["shots"]:
        shots.setdefault(shot["camera"], shot)
    m["shots"] = [shots[c] for c in cameras]
    m["materials"] = []
    m["split"] = {}
    if edit is not None:
        edit(m)
    for rel in [c["file"] for c in m["calibration"]] + [s["file"] for s in m["shots"]]:
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        if not (dst / rel).exists():
            shutil.copyfile(src / rel, dst / rel)
    (dst / "ground_truth").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src / "ground_truth" / "cameras.json", dst / "ground_truth" / "cameras.json")
    (dst / "capture.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    return dst


def write_dark_png(path: Path, like: Path) -> None:
    """A 16-bit photo of the same size with no board in it (lens cap on, dark noise)."""
    shape = cv2.imread(str(like), cv2.IMREAD_UNCHANGED).shape
    noise = np.random.default_rng(1).normal(300, 40, shape).clip(0, 65535).astype(np.uint16)
    assert cv2.imwrite(str(path), noise)


# ---------------------------------------------------------------------------------------------
# End to end on the tiny capture


@pytest.fixture(scope="module")
def tiny_run(tiny_capture, tmp_path_factory):
    work = tmp_path_factory.mktemp("calwork")
    rc = run_cli(tiny_capture, work, "--json")
    return rc, work


def test_every_camera_of_tiny_is_calibrated_close_to_ground_truth(tiny_run, tiny_capture):
    rc, work = tiny_run
    assert rc == 0
    cams = read_intrinsics(work)
    gt = json.loads((tiny_capture / "ground_truth" / "cameras.json").read_text())
    manifest = yaml.safe_load((tiny_capture / "capture.yaml").read_text())
    assert set(cams) == {c["id"] for c in manifest["cameras"]}
    for cid, cam in cams.items():
        g = gt[cid]
        assert cam["source"] == "calibrated" and cam["group"] is None
        assert (cam["width"], cam["height"]) == (g["width"], g["height"])
        assert len(cam["distortion"]) == 5 and cam["distortion"][4] == 0.0  # default model fixes k3
        assert all(math.isfinite(x) for x in [cam["fx"], cam["fy"], cam["cx"], cam["cy"], *cam["distortion"]])
        assert abs(cam["fx"] - g["fx"]) / g["fx"] < FOCAL_REL_TOL, cid
        assert abs(cam["fy"] - g["fy"]) / g["fy"] < FOCAL_REL_TOL, cid
        assert math.hypot(cam["cx"] - g["cx"], cam["cy"] - g["cy"]) < PRINCIPAL_POINT_TOL_PX, cid
        assert 0 < cam["rms_px"] < RMS_TOL_PX, cid
        shots = [c["file"] for c in manifest["calibration"] if c["camera"] == cid]
        assert sorted(cam["views_used"]) == sorted(shots) and cam["views_rejected"] == []
        # k1 is the lens's dominant term; the fit must at least get its sign where it is strong.
        if abs(g["distortion"][0]) > 0.05:
            assert np.sign(cam["distortion"][0]) == np.sign(g["distortion"][0]), cid


def test_tiny_metrics_reach_the_report(tiny_run, tiny_capture):
    rc, work = tiny_run
    manifest = yaml.safe_load((tiny_capture / "capture.yaml").read_text())
    metrics = json.loads((work / "report" / "metrics.json").read_text())["metrics"]
    assert metrics["calibrate.cameras"] == len(manifest["cameras"])
    assert metrics["calibrate.views_rejected"] == 0
    assert 0 < metrics["calibrate.reproj_rms_px"] < RMS_TOL_PX
    assert 0 < metrics["calibrate.focal_rel_err"] < FOCAL_REL_TOL
    assert 0 < metrics["calibrate.principal_point_err_px"] < PRINCIPAL_POINT_TOL_PX
    cams = read_intrinsics(work)
    assert metrics["calibrate.reproj_rms_px"] == pytest.approx(max(c["rms_px"] for c in cams.values()))
    assert metrics["calibrate.focal_rel_err"] == pytest.approx(
        max(c["ground_truth_errors"]["focal_rel_err"] for c in cams.values()))
    detections = json.loads((stage_dir(work) / "detections.json").read_text())
    assert len(detections["shots"]) == len(manifest["calibration"]) and all(s["used"] for s in detections["shots"])


def test_second_run_is_cached(tiny_run, tiny_capture, capsys):
    _, work = tiny_run
    assert run_cli(tiny_capture, work, "--json") == 0
    out = json.loads(capsys.readouterr().out)
    assert out["stages"]["calibrate"]["status"] == "cached"


# ---------------------------------------------------------------------------------------------
# Skip and pass-through


def test_skipped_with_the_reason_when_the_manifest_gives_every_intrinsics(tiny_capture, tmp_path, capsys):
    gt = json.loads((tiny_capture / "ground_truth" / "cameras.json").read_text())

    def give_intrinsics(m):
        for cam in m["cameras"]:
            g = gt[cam["id"]]
            cam["intrinsics"] = {"fx": g["fx"], "fy": g["fy"], "cx": g["cx"], "cy": g["cy"],
                                 "distortion": g["distortion"]}

    cap = subset_capture(tiny_capture, tmp_path / "cap", ["cam00", "cam01"], give_intrinsics)
    assert run_cli(cap, tmp_path / "work", "--json") == 0
    captured = capsys.readouterr()
    stage = json.loads(captured.out)["stages"]["calibrate"]
    assert stage["status"] == "skipped"
    assert stage["reason"] == "intrinsics are given in the manifest for every camera"
    assert "intrinsics are given in the manifest" in captured.err  # printed, not only recorded


def test_cameras_with_manifest_intrinsics_pass_through(tiny_capture, tmp_path):
    def give_cam00(m):
        m["cameras"][0]["intrinsics"] = {"fx": 400.0, "fy": 401.0, "cx": 159.5, "cy": 119.5,
                                         "distortion": [-0.1, 0.01, 0.0, 0.0]}

    cap = subset_capture(tiny_capture, tmp_path / "cap", ["cam00", "cam01"], give_cam00)
    assert run_cli(cap, tmp_path / "work") == 0
    cams = read_intrinsics(tmp_path / "work")
    assert cams["cam00"]["source"] == "manifest"
    assert (cams["cam00"]["fx"], cams["cam00"]["fy"]) == (400.0, 401.0)
    assert cams["cam00"]["distortion"] == [-0.1, 0.01, 0.0, 0.0, 0.0]
    assert cams["cam01"]["source"] == "calibrated"
    metrics = json.loads((tmp_path / "work" / "report" / "metrics.json").read_text())["metrics"]
    assert metrics["calibrate.cameras"] == 1


# ---------------------------------------------------------------------------------------------
# Shared-lens groups


def test_a_shared_lens_group_pools_its_board_photos(tiny_capture, tiny_run, tmp_path, capfd):
    """cam00's board photos split over two cameras of one group: with min_views above either
    half, neither half calibrates alone; pooled they give exactly cam00's own calibration."""
    files = [c["file"] for c in yaml.safe_load((tiny_capture / "capture.yaml").read_text())["calibration"]
             if c["camera"] == "cam00"]
    half = len(files) // 2
    min_views = f"calibrate.min_views={max(half, len(files) - half) + 1}"
    assert len(files) >= 4

    def split(m, group=True):
        cam = dict(m["cameras"][0], intrinsics_group="lensA") if group else m["cameras"][0]
        m["cameras"] = [cam, dict(cam, id="cam00b")]
        for cal in m["calibration"][half:]:
            cal["camera"] = "cam00b"

    cap = subset_capture(tiny_capture, tmp_path / "cap", ["cam00"], split)
    assert run_cli(cap, tmp_path / "pooled", "--set", min_views) == 0
    cams = read_intrinsics(tmp_path / "pooled")
    reference = read_intrinsics(tiny_run[1])["cam00"]
    assert set(cams) == {"cam00", "cam00b"}
    assert cams["cam00"]["views_used"] == files[:half] and cams["cam00b"]["views_used"] == files[half:]
    for cid in cams:
        assert cams[cid]["group"] == "lensA" and cams[cid]["source"] == "calibrated"
        for key in ("fx", "fy", "cx", "cy"):
            assert cams[cid][key] == pytest.approx(reference[key], rel=1e-6)
        assert cams[cid]["distortion"] == pytest.approx(reference["distortion"], rel=1e-5, abs=1e-9)

    # Without the group, each half alone has too few photos: refused, naming both cameras.
    cap2 = subset_capture(tiny_capture, tmp_path / "cap2", ["cam00"], lambda m: split(m, group=False))
    capfd.readouterr()
    assert run_cli(cap2, tmp_path / "alone", "--set", min_views) == 2
    line = error_line(capfd.readouterr().err)
    assert "cam00" in line and "cam00b" in line and "min_views = " in line


# ---------------------------------------------------------------------------------------------
# Rejections and refusals


def test_a_photo_without_the_board_is_rejected_and_the_camera_still_calibrates(tiny_capture, tmp_path):
    cap = subset_capture(tiny_capture, tmp_path / "cap", ["cam00"])
    blank = cap / "calibration" / "cam00" / "board_02.png"
    write_dark_png(blank, blank)
    assert run_cli(cap, tmp_path / "work") == 0
    cam = read_intrinsics(tmp_path / "work")["cam00"]
    assert cam["views_rejected"] == [{"file": "calibration/cam00/board_02.png",
                                      "reason": cam["views_rejected"][0]["reason"]}]
    assert "no board found" in cam["views_rejected"][0]["reason"]
    files = [c["file"] for c in yaml.safe_load((cap / "capture.yaml").read_text())["calibration"]]
    assert cam["views_used"] == [f for f in files if f != "calibration/cam00/board_02.png"]
    assert cam["rms_px"] < RMS_TOL_PX
    metrics = json.loads((tmp_path / "work" / "report" / "metrics.json").read_text())["metrics"]
    assert metrics["calibrate.views_rejected"] == 1


def test_a_camera_whose_photos_are_all_unusable_fails_naming_it(tiny_capture, tmp_path, capfd):
    cap = subset_capture(tiny_capture, tmp_path / "cap", ["cam00", "cam01"])
    for path in (cap / "calibration" / "cam01").iterdir():
        write_dark_png(path, path)
    assert run_cli(cap, tmp_path / "work") == 2
    line = error_line(capfd.readouterr().err)
    assert "camera cam01" in line and "cam00" not in line.split("(log:")[0]
    n = len(list((cap / "calibration" / "cam01").iterdir()))
    assert f"only 0 usable board photos of {n} " in line and "add board photos" in line
    assert "dictionary" not in line  # cam00's photos show the board: the spec is not to blame
    assert not (tmp_path / "work" / "stages" / "calibrate").exists() or not any(
        (tmp_path / "work" / "stages" / "calibrate").iterdir())


def test_a_truncated_png_fails_naming_the_file(tiny_capture, tmp_path, capfd):
    cap = subset_capture(tiny_capture, tmp_path / "cap", ["cam00"])
    path = cap / "calibration" / "cam00" / "board_03.png"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    assert run_cli(cap, tmp_path / "work") == 2
    line = error_line(capfd.readouterr().err)
    assert "calibration/cam00/board_03.png" in line and "truncated PNG" in line


def test_a_photo_of_the_wrong_size_fails_naming_it(tiny_capture, tmp_path, capfd):
    cap = subset_capture(tiny_capture, tmp_path / "cap", ["cam00"])
    path = cap / "calibration" / "cam00" / "board_01.png"
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert cv2.imwrite(str(path), cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2)))
    assert run_cli(cap, tmp_path / "work") == 2
    line = error_line(capfd.readouterr().err)
    assert "calibration/cam00/board_01.png" in line and "camera cam00 is" in line


@pytest.mark.parametrize("change, hint", [
    ({"squares_x": 6}, "squares_x"),
    # Turned: recognised from the photos, but refused as the board's stage poses use its frame.
    ({"squares_x": 5, "squares_y": 7}, "board: the photos show a 7x5 board"),
    ({"dictionary": "DICT_5X5_100"}, "dictionary"),
])
def test_a_wrong_board_spec_is_refused_with_a_hint(tiny_capture, tmp_path, capfd, change, hint):
    cap = subset_capture(tiny_capture, tmp_path / "cap", ["cam00"], lambda m: m["board"].update(change))
    assert run_cli(cap, tmp_path / "work") == 2
    line = error_line(capfd.readouterr().err)
    assert ("camera cam00" in line or "stage_poses" in line) and hint in line
    assert "nan" not in line.lower()


def test_a_camera_without_board_photos_or_intrinsics_is_refused(tiny_capture, tmp_path, capfd):
    def drop_cam01_photos(m):
        m["calibration"] = [c for c in m["calibration"] if c["camera"] != "cam01"]

    cap = subset_capture(tiny_capture, tmp_path / "cap", ["cam00", "cam01"], drop_cam01_photos)
    assert run_cli(cap, tmp_path / "work") == 2
    line = error_line(capfd.readouterr().err)
    assert "camera cam01" in line and "no board photos" in line


# ---------------------------------------------------------------------------------------------
# The calibration core on exact synthetic corners (fast, no images)

BOARD = make_board(Board(squares_x=7, squares_y=5, square_size=0.08, marker_size=0.056, dictionary="DICT_4X4_50"))
K_TRUE = np.array([[470.0, 0.0, 160.0], [0.0, 470.0, 120.0], [0.0, 0.0, 1.0]])
D_TRUE = np.array([-0.08, 0.02, 0.0005, -0.0003, 0.0])
SIZE = (320, 240)
TILTS = [(30, 0), (-30, 0), (0, 30), (0, -30), (20, 20), (-20, -20), (25, -15), (-15, 25)]


def synthetic_view(i: int, ax: float, ay: float, distance: float = 1.3, noise: float = 0.03, seed: int = 0,
                   ids: np.ndarray | None = None, shift=(0.0, 0.0)) -> View:
    rng = np.random.default_rng(seed + i)
    corners = BOARD.getChessboardCorners().astype(np.float64)
    R = cv2.Rodrigues(np.array([math.radians(ax), 0, 0]))[0] @ cv2.Rodrigues(np.array([0, math.radians(ay), 0]))[0]
    t = np.array([shift[0], shift[1], distance]) - R @ corners.mean(axis=0)
    uv, _ = cv2.projectPoints(corners, cv2.Rodrigues(R)[0], t, K_TRUE, D_TRUE)
    uv = uv.reshape(-1, 2) + rng.normal(0, noise, (len(corners), 2))
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= SIZE[0] - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= SIZE[1] - 1)
    keep = np.nonzero(inside)[0] if ids is None else np.asarray(ids)
    return View(index=i, file=f"board_{i:02d}.png", camera="c", ids=keep.astype(np.int32),
                image_points=uv[keep], object_points=corners[keep])


def prepared(views: list[View], cfg: CalibrateConfig) -> list[View]:
    for v in views:
        v.reason = check_geometry(v, BOARD, cfg)
    return views


def test_core_recovers_the_lens_and_rejects_an_outlier_photo():
    cfg = CalibrateConfig()
    views = prepared([synthetic_view(i, ax, ay) for i, (ax, ay) in enumerate(TILTS)], cfg)
    views[3].image_points = views[3].image_points + np.random.default_rng(9).normal(0, 2.0, views[3].image_points.shape)
    said = []
    result = calibrate_group(views, BOARD, SIZE, cfg, say=said.append)
    assert views[3].reason is not None and views[3].reason.startswith("outlier")
    assert any("board_03.png" in s for s in said)
    assert len(result["used"]) == 7 and result["rms_px"] < 0.06
    assert abs(result["K"][0, 0] - 470.0) / 470.0 < 0.003
    assert abs(result["K"][0, 2] - 160.0) < 1.5 and abs(result["K"][1, 2] - 120.0) < 1.5


def test_core_drops_a_single_bad_corner_not_its_photo():
    cfg = CalibrateConfig()
    views = prepared([synthetic_view(i, ax, ay) for i, (ax, ay) in enumerate(TILTS)], cfg)
    views[2].image_points[5] += (3.0, -2.0)  # glare on one corner
    result = calibrate_group(views, BOARD, SIZE, cfg, say=lambda s: None)
    assert views[2].reason is None and views[2].corners_dropped == 1
    assert len(result["used"]) == 8 and result["rms_px"] < 0.06


def test_degenerate_photos_are_rejected_with_reasons():
    cfg = CalibrateConfig()
    edge_on = synthetic_view(0, 86, 0)
    assert "edge-on" in check_geometry(edge_on, BOARD, cfg)
    one_row = synthetic_view(1, 20, 10, ids=np.arange(6))  # the first row of corners: a line
    assert "only 6 ChArUco corners" in check_geometry(one_row, BOARD, cfg)
    assert "line" in check_geometry(one_row, BOARD, CalibrateConfig(min_corners=6))
    few = synthetic_view(2, 20, 10, ids=np.array([0, 1, 6, 7, 12]))
    assert "only 5 ChArUco corners" in check_geometry(few, BOARD, cfg)
    assert check_geometry(synthetic_view(3, 45, 20), BOARD, cfg) is None


def test_a_single_view_is_refused():
    cfg = CalibrateConfig()
    views = prepared([synthetic_view(0, 30, 10)], cfg)
    with pytest.raises(GroupRefused, match="only 1 usable board photo of 1 .*min_views = 3"):
        calibrate_group(views, BOARD, SIZE, cfg, say=lambda s: None)


def test_frontal_photos_are_refused_not_fitted():
    """All photos facing the camera leave the focal length free: OpenCV returns fx ≈ 15000 with
    a tiny RMS; the stage must refuse instead."""
    cfg = CalibrateConfig()
    views = prepared([synthetic_view(i, 0, 0, distance=d, shift=(s, s))
                      for i, (d, s) in enumerate([(1.2, 0), (1.4, 0.05), (1.6, -0.05), (1.3, 0.02), (1.5, 0)])], cfg)
    with pytest.raises(GroupRefused, match="faces the camera"):
        calibrate_group(views, BOARD, SIZE, cfg, say=lambda s: None)


def test_corners_on_a_line_in_every_photo_are_refused():
    cfg = CalibrateConfig(min_corners=6)
    views = prepared([synthetic_view(i, ax, ay, ids=np.arange(6)) for i, (ax, ay) in enumerate(TILTS[:4])], cfg)
    assert all("line" in v.reason for v in views)
    with pytest.raises(GroupRefused, match="only 0 usable board photos of 4"):
        calibrate_group(views, BOARD, SIZE, cfg, say=lambda s: None)


def test_config_fields_are_documented_and_ranges_checked():
    from pipeline.config import field_docs, resolve_config
    from pipeline.errors import ConfigError
    import dataclasses

    docs = field_docs(CalibrateConfig)
    assert all(docs.get(f.name) for f in dataclasses.fields(CalibrateConfig))
    sections = registry().section_classes()
    assert resolve_config(sections, [])["calibrate"] == CalibrateConfig()
    with pytest.raises(ConfigError, match="calibrate.min_views"):
        resolve_config(sections, [("--set", {"calibrate": {"min_views": 1}})])
    with pytest.raises(ConfigError, match="calibrate.distortion_model"):
        resolve_config(sections, [("--set", {"calibrate": {"distortion_model": "fisheye"}})])
