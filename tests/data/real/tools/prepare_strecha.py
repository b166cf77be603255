"""Build tests/data/real/strecha_fountain/ from Strecha's fountain-P11 (the copy in
github.com/openMVG/SfM_quality_evaluation, Benchmarking_Camera_Calibration_2008/fountain-P11):
the 11 photos downsampled ×1/3 (3072×2048 → 1024×683, INTER_AREA, JPEG quality 92) and their
published cameras converted to ground_truth/cameras.json (OpenCV conventions, world-to-camera R, t,
pixel centres at integers, intrinsics scaled with the image).

    python tests/data/real/tools/prepare_strecha.py SRC/fountain-P11 tests/data/real/strecha_fountain
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np

FACTOR = 3


def read_camera(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]]:
    """K, camera-to-world R and the centre C of a Strecha `.camera` file (P = K [Rᵀ | −Rᵀ C])."""
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    K = np.array(rows[0:3], float)
    R_cw = np.array(rows[4:7], float)
    C = np.array(rows[7], float)
    w, h = (int(v) for v in rows[8])
    return K, R_cw, C, (w, h)


def main(src: Path, dst: Path) -> None:
    (dst / "images").mkdir(parents=True, exist_ok=True)
    (dst / "ground_truth").mkdir(exist_ok=True)
    cameras = {}
    for photo in sorted((src / "images").glob("*.jpg")):
        K, R_cw, C, (w, h) = read_camera(src / "gt_dense_cameras" / f"{photo.name}.camera")
        image = cv2.imread(str(photo), cv2.IMREAD_COLOR)
        assert image.shape[:2] == (h, w), photo
        size = (round(w / FACTOR), round(h / FACTOR))
        small = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        cam_id = f"fountain{photo.stem}"
        cv2.imwrite(str(dst / "images" / f"{cam_id}.jpg"), small, [cv2.IMWRITE_JPEG_QUALITY, 92])
        sx, sy = size[0] / w, size[1] / h
        R = R_cw.T
        cameras[cam_id] = {"id": cam_id, "width": size[0], "height": size[1],
                           "fx": K[0, 0] * sx, "fy": K[1, 1] * sy,
                           "cx": (K[0, 2] + 0.5) * sx - 0.5, "cy": (K[1, 2] + 0.5) * sy - 0.5,
                           "distortion": [0.0] * 5, "R": R.tolist(), "t": (-R @ C).tolist(), "center": C.tolist()}
    (dst / "ground_truth" / "cameras.json").write_text(json.dumps(cameras, indent=1))


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
