"""Real multi-view photos of the corpus with published poses: the Middlebury temple (16 photos,
tests/data/real/middlebury_temple) and Strecha's fountain-P11 (11 photos downsampled to
1024×683, tests/data/real/strecha_fountain), imported with `pipeline init` and posed by sfm
with its defaults; compared with COLMAP's defaults (pycolmap) on the same photos, run here.
Registration and accuracy only: speed is measured by `pipeline bench` on the full-size photos."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.manifest import load_manifest
from pipeline.registry import default_registry
from stages.geometry import rotation_angle_deg, umeyama
from tests.stages.conftest import stage_dir

REAL = Path(__file__).resolve().parents[1] / "data" / "real"
DATA = REAL / "middlebury_temple"
FOUNTAIN = REAL / "strecha_fountain"


def _reference(data: Path = DATA) -> dict:
    return json.loads((data / "ground_truth" / "cameras.json").read_text())


def _rotation_errors(poses: dict[str, tuple[np.ndarray, np.ndarray]], ref: dict) -> np.ndarray:
    """Per camera, the angle (deg) between its rotation and the reference's after the similarity
    that best maps its camera centres onto the reference's (Umeyama)."""
    ids = sorted(poses)
    est = np.array([-poses[k][0].T @ poses[k][1] for k in ids])
    _, R_align, _ = umeyama(est, np.array([ref[k]["center"] for k in ids]))  # est frame → reference
    return np.array([rotation_angle_deg(np.array(ref[k]["R"]).T @ poses[k][0] @ R_align.T) for k in ids])


def _run_ours(root: Path, data: Path) -> tuple[Path, Path]:
    capture = root / "cap"
    assert main(["init", str(data / "images"), "--out", str(capture), "--ground-truth", str(data / "ground_truth")],
                registry=default_registry()) == 0
    work = root / "work"
    assert main(["run", str(capture), "--work", str(work), "--only", "ingest,sfm"], registry=default_registry()) == 0
    return capture, work


def _run_colmap_defaults(root: Path, data: Path) -> tuple[dict, int]:
    """COLMAP's defaults on the same photos: one SIMPLE_RADIAL camera, exhaustive matching,
    incremental mapping, the largest model."""
    import pycolmap

    db = root / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    pycolmap.extract_features(db, data / "images", camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    models = pycolmap.incremental_mapping(db, data / "images", root / "sparse")
    model = max(models.values(), key=lambda m: m.num_reg_images())
    poses = {}
    for image_id in model.reg_image_ids():
        image = model.images[image_id]
        pose = image.cam_from_world()
        poses[image.name.rsplit(".", 1)[0]] = (np.array(pose.rotation.matrix()), np.array(pose.translation))
    return poses, model.num_points3D()


@pytest.fixture(scope="module")
def ours(tmp_path_factory):
    return _run_ours(tmp_path_factory.mktemp("temple"), DATA)


@pytest.fixture(scope="module")
def colmap_defaults(tmp_path_factory):
    return _run_colmap_defaults(tmp_path_factory.mktemp("temple_colmap"), DATA)


def test_init_makes_one_camera_per_photo_sharing_a_lens(ours):
    capture, _ = ours
    m = load_manifest(capture).manifest
    assert len(m.cameras) == 16 and {c.intrinsics_group for c in m.cameras} == {"lens"}
    assert {s.pattern for s in m.shots} == {"photo"}


def test_every_real_photo_registers_at_least_as_accurately_as_colmap_defaults(ours, colmap_defaults):
    """Measured: COLMAP defaults register 13 of 16 (1231 points, median 0.86°, max 1.30°); the stage
    all 16 (2359 points, median 0.46°, max 1.20°), the shared lens's principal point refined."""
    _, work = ours
    cameras = json.loads((stage_dir(work, "sfm") / "cameras.json").read_text())["cameras"]
    assert all(c["registered"] for c in cameras.values()) and len(cameras) == 16
    poses = {k: (np.array(c["R"]), np.array(c["t"])) for k, c in cameras.items()}
    ref = _reference()
    mine = _rotation_errors(poses, ref)
    base_poses, base_points = colmap_defaults
    base = _rotation_errors(base_poses, ref)
    assert np.median(mine) <= np.median(base), (np.median(mine), np.median(base))
    common = sorted(base_poses)
    on_common = _rotation_errors({k: poses[k] for k in common}, ref)
    assert on_common.max() <= base.max(), (on_common.max(), base.max())
    metrics = json.loads((stage_dir(work, "sfm") / "_record.json").read_text())["metrics"]
    assert metrics["sfm.points3d"] >= 0.8 * base_points
    assert metrics["sfm.rot_err_deg_median"] == pytest.approx(np.median(mine), abs=1e-6)
    # One lens for the 16 photos, close to the reference's focal length (fx 1520.4, fy 1525.9).
    focal = {round(c["fx"], 6) for c in cameras.values()}
    assert len(focal) == 1 and abs(focal.pop() - 1523) / 1523 < 0.05


def test_ingest_sees_the_temples_dark_background(ours):
    _, work = ours
    index = json.loads((stage_dir(work, "ingest") / "index.json").read_text())
    kinds = {e["background"]["kind"] for e in index["cameras"].values()}
    assert kinds == {"dark"}
    assert all(e["mask_source"].startswith("estimated") for e in index["cameras"].values())


def test_fountain_registers_every_photo_more_accurately_than_colmap_defaults(tmp_path_factory):
    """Strecha fountain-P11 at 1024×683 (a lit scene: full-frame masks). Measured: COLMAP defaults
    11 of 11, median 0.49°, max 0.53°; the stage 11 of 11, median 0.086°, max 0.12°."""
    _, work = _run_ours(tmp_path_factory.mktemp("fountain"), FOUNTAIN)
    ref = _reference(FOUNTAIN)
    cameras = json.loads((stage_dir(work, "sfm") / "cameras.json").read_text())["cameras"]
    assert len(cameras) == 11 and all(c["registered"] for c in cameras.values())
    mine = _rotation_errors({k: (np.array(c["R"]), np.array(c["t"])) for k, c in cameras.items()}, ref)
    base_poses, _ = _run_colmap_defaults(tmp_path_factory.mktemp("fountain_colmap"), FOUNTAIN)
    base = _rotation_errors(base_poses, ref)
    assert len(base_poses) <= len(cameras)
    assert np.median(mine) <= np.median(base) and mine.max() <= base.max(), (mine, base)
    index = json.loads((stage_dir(work, "ingest") / "index.json").read_text())
    assert {e["background"]["kind"] for e in index["cameras"].values()} == {"lit"}
