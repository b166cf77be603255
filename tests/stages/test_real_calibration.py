"""Real board photos: the `charuco_opencv` set of the corpus (four photos of a printed ChArUco board,
tests/data/real/charuco_opencv), calibrated by the stage with its defaults and compared with plain
OpenCV on the same photos and with the authors' published calibration."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.cli import main
from pipeline.registry import default_registry
from tests.stages.conftest import stage_dir

DATA = Path(__file__).resolve().parents[1] / "data" / "real" / "charuco_opencv"
PHOTOS = sorted((DATA / "images").glob("img_*.jpg"))
BOARD = "charuco:5x7:0.04:0.02:DICT_6X6_250"


def _capture(root: Path, board: str = BOARD) -> Path:
    (root / "images" / "cam0").mkdir(parents=True)
    (root / "calibration" / "cam0").mkdir(parents=True)
    for photo in PHOTOS:
        shutil.copy(photo, root / "calibration" / "cam0" / photo.name)
    shutil.copy(PHOTOS[1], root / "images" / "cam0" / "photo.jpg")
    code = main(["init", str(root / "images"), "--board", board, "--calibration", str(root / "calibration")],
                registry=default_registry())
    assert code == 0
    return root


def _intrinsics(work: Path) -> dict:
    return json.loads((stage_dir(work, "calibrate") / "intrinsics.json").read_text())["cameras"]["cam0"]


@pytest.fixture(scope="module")
def opencv_fit():
    """Plain OpenCV on the same photos: CharucoDetector defaults, calibrateCameraExtended flags 0."""
    board = cv2.aruco.CharucoBoard((5, 7), 0.04, 0.02, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250))
    detector = cv2.aruco.CharucoDetector(board)
    obj, img = [], []
    for photo in PHOTOS:
        corners, ids, _, _ = detector.detectBoard(cv2.imread(str(photo), cv2.IMREAD_GRAYSCALE))
        o, i = board.matchImagePoints(corners, ids)
        obj.append(o)
        img.append(i)
    rms, K, D, _, _, sd, _, _ = cv2.calibrateCameraExtended(obj, img, (640, 480), None, None)
    return {"rms": rms, "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
            "sd": dict(zip(("fx", "fy", "cx", "cy"), sd.reshape(-1)[:4]))}


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    root = _capture(tmp_path_factory.mktemp("charuco") / "cap")
    work = root.parent / "work"
    assert main(["run", str(root), "--work", str(work), "--only", "calibrate"], registry=default_registry()) == 0
    return _intrinsics(work)


def test_real_board_calibrates_with_defaults_within_opencvs_spread(calibrated, opencv_fit):
    """Four photos pin fx down to about 3 % (OpenCV's own standard deviation): the stage's result
    must lie within 1.5 of OpenCV's standard deviations of OpenCV's fit and of the authors'
    reference, with an RMS at most 1.2 x OpenCV's. Measured: fx 471.7 / 457.3 (OpenCV) / 452.5
    (reference), cy 262.9 / 275.6 / 277.8, RMS 0.183 / 0.188 px."""
    ref = yaml.safe_load((DATA / "reference.yaml").read_text())
    cam = calibrated
    for key in ("fx", "fy", "cx", "cy"):
        spread = 1.5 * opencv_fit["sd"][key]
        assert abs(cam[key] - opencv_fit[key]) <= spread, (key, cam[key], opencv_fit[key], spread)
        assert abs(cam[key] - ref[key]) <= spread, (key, cam[key], ref[key], spread)
    assert cam["rms_px"] <= 1.2 * opencv_fit["rms"]
    # The weak set is calibrated, not refused, and says so with its uncertainty.
    assert cam["warning"] and "uncertain" in cam["warning"]
    assert 0.02 < cam["std_dev"]["fx"] / cam["fx"] < 0.05
    # The model comes from the data: the two simpler models fold back inside the image here.
    assert cam["distortion_model"] == "k1k2p1p2k3"
    assert set(cam["held_out_rms_px"]) == {"k1k2p1p2k3", "k1k2 (folds back)", "k1k2p1p2 (folds back)"}


def test_a_board_written_turned_is_recognised_from_the_photos(tmp_path, capfd, calibrated):
    root = _capture(tmp_path / "cap", board="charuco:7x5:0.04:0.02:DICT_6X6_250")
    work = tmp_path / "work"
    assert main(["run", str(root), "--work", str(work), "--only", "calibrate"], registry=default_registry()) == 0
    err = capfd.readouterr().err
    assert "no photo shows the board described in capture.yaml (a 7x5 board" in err
    assert "they show a 5x7 board" in err
    assert _intrinsics(work)["fx"] == pytest.approx(calibrated["fx"], rel=1e-9)


def test_real_board_photos_are_a_lit_background(tmp_path, capfd):
    """Ingest on real photos of a board on a desk: a lit background, so no garment mask is invented."""
    root = _capture(tmp_path / "cap")
    work = tmp_path / "work"
    assert main(["run", str(root), "--work", str(work), "--only", "ingest"], registry=default_registry()) == 0
    assert "a lit background" in capfd.readouterr().err
    entry = json.loads((stage_dir(work, "ingest") / "index.json").read_text())["cameras"]["cam0"]
    assert entry["background"]["kind"] == "lit" and entry["background"]["level"] > 0.2
    assert entry["mask_source"].startswith("full frame")
    mask = cv2.imread(str(stage_dir(work, "ingest") / entry["mask"]), cv2.IMREAD_GRAYSCALE)
    assert (mask == 255).all()
    assert np.load(stage_dir(work, "ingest") / entry["array"], mmap_mode="r").shape == (1, 480, 640, 3)
