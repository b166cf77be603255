"""Stress: calibration (stages.calibrate) on rendered board photos that cannot calibrate a lens: a
board nearly edge-on, a board whose corners all lie on one line, a single photo. Each photo is
rejected by name with the reason, and the stage refuses the camera (exit 2, one line) instead of
fitting nonsense. Photos are rendered with sample_data_gen's board renderer (OpenCV's own board)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.cli import main
from pipeline.manifest import Board
from pipeline.registry import Registry
from sample_data_gen.board import BoardSpec, BoardTexture, render_board
from sample_data_gen.rig import Camera
from stages.calibrate import Calibrate, CalibrateConfig
from stages.charuco import View, detect_view, make_board, make_detector
from stages.imaging import luminance

PRESETS = Path(__file__).resolve().parents[2] / "configs"
W, H, F = 960, 720, 900.0
CAM = Camera("cam00", W, H, np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]]), np.zeros(5),
             np.eye(3), np.zeros(3))


ONE_ROW = BoardSpec(squares_x=12, squares_y=2, square_size=0.04, marker_size=0.028)


def _render(spec: BoardSpec, tilt_deg: float, axis: int, distance: float = 0.6, seed: int = 0) -> np.ndarray:
    rv = np.zeros(3)
    rv[axis] = math.radians(tilt_deg)
    R = cv2.Rodrigues(rv)[0]
    w, h = spec.size
    t = np.array([0.0, 0.0, distance]) - R @ np.array([w / 2, h / 2, 0.0])
    return render_board(CAM, BoardTexture(spec), R, t, 3, np.random.default_rng(seed)).astype(np.float32)


def _detect(spec: BoardSpec, image: np.ndarray) -> View:
    board = make_board(Board(**{k: v for k, v in spec.to_manifest().items() if k != "type"}))
    view = View(index=0, file="board.png", camera="cam00")
    detect_view(view, luminance(image), board, make_detector(board, CalibrateConfig()), CalibrateConfig())
    return view


@pytest.mark.parametrize("tilt, axis", [(76, 0), (80, 1), (83, 0)])
def test_a_nearly_edge_on_board_is_rejected_as_edge_on(tilt, axis):
    """OpenCV finds the markers of a board seen 75-84 deg from head-on but no ChArUco corner: the
    reason must say edge-on (it used to blame the board spec in capture.yaml)."""
    view = _detect(BoardSpec(), _render(BoardSpec(), tilt, axis))
    assert view.markers > 0 and len(view.ids) == 0
    assert "nearly edge-on" in view.reason and "squares_x" not in view.reason
    estimated = float(view.reason.split("about ")[1].split(" deg")[0])
    assert abs(estimated - tilt) <= 4.0  # measured within 3 deg


def test_a_moderately_tilted_board_is_used():
    view = _detect(BoardSpec(), _render(BoardSpec(), 45, 1))
    assert view.reason is None and len(view.ids) == 24


@pytest.mark.parametrize("tilt", [0, 40])
def test_a_board_with_one_row_of_corners_is_rejected_as_collinear(tilt):
    """A 12x2 board has its 11 inner corners on one line: enough corners, but no 2-D constraint."""
    view = _detect(ONE_ROW, _render(ONE_ROW, tilt, 1))
    assert len(view.ids) == 11
    assert view.reason == "the corners lie on one line of the board (degenerate)"


# ---------------------------------------------------------------------------------------------
# Through the stage: the camera is refused with one line naming it and the reasons


def _capture(root: Path, spec: BoardSpec, poses: list[tuple[float, int]]) -> Path:
    root.mkdir(parents=True)
    calibration = []
    for i, (tilt, axis) in enumerate(poses):
        rel = f"calibration/cam00/board_{i:02d}.png"
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        linear = _render(spec, tilt, axis, seed=i)
        assert cv2.imwrite(str(root / rel), np.round(np.clip(linear, 0, 1) * 65535).astype(np.uint16))
        calibration.append({"file": rel, "camera": "cam00"})
    (root / "images").mkdir()
    assert cv2.imwrite(str(root / "images" / "shot.png"), np.zeros((H, W, 3), np.uint16))
    manifest = {"schema_version": 1, "name": "stress", "cameras": [{"id": "cam00", "width": W, "height": H}],
                "lights": [{"id": "L0", "position": [0.0, 0.0, 2.0], "intensity": [1.0, 1.0, 1.0]}],
                "patterns": [{"id": "p", "weights": {"L0": 1.0}}], "board": spec.to_manifest(),
                "calibration": calibration, "shots": [{"file": "images/shot.png", "camera": "cam00", "pattern": "p"}]}
    (root / "capture.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    return root


def _run(capture: Path, work: Path, capfd) -> tuple[int, str]:
    capfd.readouterr()
    code = main(["run", str(capture), "--work", str(work)], registry=Registry.of([Calibrate()], presets_dir=PRESETS))
    lines = [line for line in capfd.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, lines
    return code, lines[0]


def test_a_camera_whose_photos_are_all_edge_on_is_refused(tmp_path, capfd):
    cap = _capture(tmp_path / "cap", BoardSpec(), [(78, 0), (80, 1), (82, 0), (79, 1)])
    code, line = _run(cap, tmp_path / "work", capfd)
    assert code == 2
    assert "cannot calibrate camera cam00: only 0 usable board photos of 4" in line
    assert "board edge-on x4" in line and "squares_x" not in line and "dictionary" not in line


def test_a_camera_whose_board_has_collinear_corners_is_refused(tmp_path, capfd):
    cap = _capture(tmp_path / "cap", ONE_ROW, [(0, 0), (30, 1), (30, 0)])
    code, line = _run(cap, tmp_path / "work", capfd)
    assert code == 2
    assert "only 0 usable board photos of 3" in line and "corners on a line x3" in line


def test_a_single_good_photo_is_refused_not_fitted(tmp_path, capfd):
    """One view fixes neither the focal length nor the distortion: min_views = 3 refuses it, and with
    min_views lowered to 2 one photo is still refused."""
    cap = _capture(tmp_path / "cap", BoardSpec(), [(35, 1)])
    code, line = _run(cap, tmp_path / "work", capfd)
    assert code == 2
    assert "only 1 usable board photo of 1 (min_views = 3; none rejected)" in line
    assert not list((tmp_path / "work").glob("stages/calibrate/*/intrinsics.json"))
    capfd.readouterr()
    code = main(["run", str(cap), "--work", str(tmp_path / "work2"), "--set", "calibrate.min_views=2"],
                registry=Registry.of([Calibrate()], presets_dir=PRESETS))
    err = capfd.readouterr().err
    assert code == 2 and "only 1 usable board photo of 1 (min_views = 2" in err
