"""Files of a generated capture: ChArUco shots, DNG decoding, determinism, the CLI."""

from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np
import rawpy

from pipeline.cli import main
from sample_data_gen import build_scene, generate
from sample_data_gen.board import BoardTexture, board_corners_in_image, render_board
from sample_data_gen.capture import _shot_rng
from sample_data_gen.sensor import DNG_BLACK, DNG_WHITE, bayer_mosaic, write_dng


def test_charuco_shots_are_detected_where_the_ground_truth_projects_them():
    scene = build_scene("tiny", seed=0)
    board = scene.board.opencv_board()
    detector = cv2.aruco.CharucoDetector(board)
    texture = BoardTexture(scene.board)
    errors, detected = [], []
    for ci, cam in enumerate(scene.cameras):
        for k, (R_bc, t_bc) in enumerate(scene.board_poses[cam.id]):
            clean = render_board(cam, texture, R_bc, t_bc, scene.spec.board_supersample, _shot_rng(0, 2, ci, k))
            image = np.round(np.clip(clean[..., 0] * 0.9, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)
            corners, ids, _, _ = detector.detectBoard(image)
            assert ids is not None and len(ids) >= 6, f"{cam.id} board {k}: {0 if ids is None else len(ids)} corners"
            truth = board_corners_in_image(cam, scene.board, R_bc, t_bc)[ids.ravel()]
            errors.append(np.linalg.norm(corners.reshape(-1, 2) - truth, axis=1))
            detected.append(len(ids))
    errors = np.concatenate(errors)
    assert errors.max() < 0.5, f"worst corner {errors.max():.3f} px"
    assert np.median(errors) < 0.15


def test_dng_stores_the_mosaic_exactly_and_decodes_to_linear(tmp_path):
    rng = np.random.default_rng(0)
    linear = np.clip(rng.random((48, 64, 3)) * 1.1, 0, 1)  # includes saturated pixels
    path = tmp_path / "shot.dng"
    write_dng(path, linear)
    with rawpy.imread(str(path)) as raw:
        assert raw.raw_pattern.tolist() == [[0, 1], [3, 2]] and raw.color_desc == b"RGBG"
        assert raw.white_level == DNG_WHITE and list(raw.black_level_per_channel) == [DNG_BLACK] * 4
        mosaic = raw.raw_image_visible.astype(np.float64)
    decoded = (mosaic - DNG_BLACK) / (DNG_WHITE - DNG_BLACK)
    assert np.abs(decoded - bayer_mosaic(linear)).max() <= 0.5 / (DNG_WHITE - DNG_BLACK) + 1e-12


def _digests(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_byte_identical_files_and_raw_matches_png(tiny_capture, tiny_raw_capture, tmp_path):
    again = generate(tmp_path / "again", size="tiny", seed=0, progress=False)
    assert _digests(again) == _digests(tiny_capture)
    raw = tiny_raw_capture
    shots = json.loads(json.dumps(__import__("yaml").safe_load((raw / "capture.yaml").read_text())["shots"]))
    assert all(s["file"].endswith(".dng") for s in shots)
    for rel in ("images/cam00/all_on", "images/cam03/olat_L02", "calibration/cam01/board_02"):
        png = cv2.imread(str(tiny_capture / f"{rel}.png"), cv2.IMREAD_UNCHANGED)[..., ::-1] / 65535.0
        with rawpy.imread(str(raw / f"{rel}.dng")) as r:
            mosaic = (r.raw_image_visible.astype(np.float64) - DNG_BLACK) / (DNG_WHITE - DNG_BLACK)
        # Both quantise the same noisy linear image: 16-bit PNG and 14-bit raw steps.
        bound = 0.5 / 65535 + 0.5 / (DNG_WHITE - DNG_BLACK) + 1e-12
        assert np.abs(mosaic - bayer_mosaic(png)).max() <= bound, rel


def test_sample_cli_refuses_to_overwrite(tmp_path, capsys):
    target = tmp_path / "existing"
    target.mkdir()
    (target / "keep.txt").write_text("precious")
    assert main(["sample", str(target)]) == 2
    err = capsys.readouterr().err.strip()
    assert "already exists and is not empty" in err and "\n" not in err
    assert (target / "keep.txt").read_text() == "precious"
    assert main(["sample", str(tmp_path / "x"), "--size", "huge"]) == 2
