"""Stage sfm: poses of the tiny rig with pycolmap, exports, the RAW path and degenerate rigs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.cli import main
from pipeline.registry import default_registry

SFM_STAGES = "ingest,calibrate,sfm"


def run_to_sfm(capture: Path, work: Path, capsys, *args: str, expect: int = 0) -> tuple[dict, dict, str]:
    code = main(["run", str(capture), "--work", str(work), "--json", "--only", SFM_STAGES, *args],
                registry=default_registry())
    out, err = capsys.readouterr()
    assert code == expect, err
    stages = json.loads(out)["stages"] if out.strip() else {}
    metrics_path = work / "report" / "metrics.json"
    metrics = json.loads(metrics_path.read_text())["metrics"] if metrics_path.exists() else {}
    return stages, metrics, err


@pytest.fixture(scope="module")
def tiny_sfm(tiny_capture, tiny_work):
    """The shared tiny work dir after sfm (cached when the chain fixture ran first)."""
    code = main(["run", str(tiny_capture), "--work", str(tiny_work), "--json", "--only", SFM_STAGES],
                registry=default_registry())
    assert code == 0
    return tiny_work


def test_tiny_rig_registers_with_small_pose_error(tiny_sfm):
    metrics = json.loads((tiny_sfm / "report" / "metrics.json").read_text())["metrics"]
    assert metrics["sfm.registered"] == metrics["sfm.images"] == 16
    # tiny is 480x360 with about 700 SIFT features per view; with the turntable board as control
    # points, measured on seed 0: 0.12° median and 0.23° worst camera, centres 0.29 % of the
    # diagonal (without the board: 0.82° and 2.9°). The worst camera depends on the mapper's
    # floating-point path: on an AMD EPYC machine seeds 0 and 2 gave 0.19° median and 1.43° worst
    # (cam05, of the initial pair, 52 mm off), seed 1 0.11° and 0.30°. A failed registration is off
    # by many degrees. `small` is the set held to the 0.1° target (0.031° median, 0.075° worst on
    # that machine).
    assert metrics["sfm.rot_err_deg_median"] < 0.4
    assert metrics["sfm.rot_err_deg_max"] < 2.0
    assert metrics["sfm.center_err_rel_median"] < 0.01


def test_outputs_are_consistent_colmap_ours_and_nerfstudio(tiny_sfm):
    import pycolmap

    folder = next((tiny_sfm / "stages" / "sfm").iterdir())
    model = pycolmap.Reconstruction(str(folder / "sparse" / "0"))
    cameras = json.loads((folder / "cameras.json").read_text())["cameras"]
    transforms = json.loads((folder / "transforms.json").read_text())
    assert model.num_reg_images() == len(transforms["frames"]) == sum(c["registered"] for c in cameras.values())
    for frame in transforms["frames"]:
        cam_id = Path(frame["file_path"]).stem
        c = cameras[cam_id]
        c2w = np.array(frame["transform_matrix"])
        c2w[:3, 1:3] *= -1  # back to OpenCV axes
        assert np.allclose(np.linalg.inv(c2w)[:3, :3], c["R"], atol=1e-9)
        assert np.allclose(np.linalg.inv(c2w)[:3, 3], c["t"], atol=1e-9)
        image = model.find_image_with_name(f"{cam_id}.png")
        assert np.allclose(image.cam_from_world().rotation.matrix(), c["R"], atol=1e-9)
        assert (folder / frame["file_path"]).is_file()


def test_posed_board_puts_the_model_in_the_metric_stage_frame(tiny_sfm, tiny_capture):
    folder = next((tiny_sfm / "stages" / "sfm").iterdir())
    record = json.loads((folder / "cameras.json").read_text())
    assert record["frame"]["kind"] == "stage" and record["frame"]["metric"]
    # The synthetic world frame is the stage frame: centres match without any alignment. Measured
    # on seed 0: 4 mm median (the garment's bbox diagonal is ~1.3 m), scale error 1e-4.
    gt = json.loads((tiny_capture / "ground_truth" / "cameras.json").read_text())
    errors = [np.linalg.norm(np.subtract(c["center"], gt[k]["center"])) for k, c in record["cameras"].items()]
    assert np.median(errors) < 0.015
    metrics = json.loads((tiny_sfm / "report" / "metrics.json").read_text())["metrics"]
    assert metrics["sfm.stage_scale_err"] < 0.002
    assert record["frame"]["control_reproj_px_after"] < 0.3


def test_without_the_board_frame_the_model_is_normalised(tiny_capture, tmp_path, capsys):
    run_to_sfm(tiny_capture, tmp_path / "work", capsys, "--set", "sfm.use_board_frame=false")
    folder = next((tmp_path / "work" / "stages" / "sfm").iterdir())
    record = json.loads((folder / "cameras.json").read_text())
    assert record["frame"]["kind"] == "normalised" and not record["frame"]["metric"]
    # The normalised frame: +z is the rig's up, cameras about one unit from the centre.
    cameras = record["cameras"]
    centres = np.array([c["center"] for c in cameras.values() if c["registered"]])
    assert abs(np.mean(np.linalg.norm(centres, axis=1)) - 1.0) < 1e-6
    ups = np.array([-np.array(c["R"])[1] for c in cameras.values() if c["registered"]])
    assert np.mean(ups, axis=0)[2] > 0.9


def test_raw_capture_gives_the_same_poses(tiny_raw_capture, tiny_sfm, tmp_path, capsys):
    _, metrics, _ = run_to_sfm(tiny_raw_capture, tmp_path / "work", capsys)
    png = json.loads((tiny_sfm / "report" / "metrics.json").read_text())["metrics"]
    assert metrics["sfm.registered"] == png["sfm.registered"]
    # Demosaicing costs accuracy (measured on seed 0: focal error 0.0070 vs 0.0018, rotation error
    # 0.59° vs 0.12° median, 1.7° vs 0.23° worst). Both models are in the stage frame, so the poses
    # compare directly: the same centres within 3 cm (measured 1.6 cm median; rig radius 2.45 m).
    assert metrics["sfm.rot_err_deg_median"] < 1.0
    assert metrics["calibrate.focal_rel_err"] < 0.01
    raw = json.loads(next((tmp_path / "work" / "stages" / "sfm").glob("*/cameras.json")).read_text())["cameras"]
    ref = json.loads(next((tiny_sfm / "stages" / "sfm").glob("*/cameras.json")).read_text())["cameras"]
    gaps = [np.linalg.norm(np.subtract(raw[k]["center"], ref[k]["center"])) for k in ref if ref[k]["registered"]]
    assert np.median(gaps) < 0.03


def test_poses_do_not_depend_on_the_thread_count_and_retrieval_registers_the_rig(tiny_capture, tiny_sfm,
                                                                              tmp_path, capsys):
    """Extraction and matching run on every core (`num_threads` -1, the default): each image's
    features and each pair's seeded verification are computed alone, so one thread gives the same
    poses. Retrieval matching (each image with its 10 most similar: 92 of the 120 pairs) registers the
    whole ring too (measured: 16 of 16, 0.098° median; 6 neighbours leave 7 cameras out)."""
    ref = json.loads(next((tiny_sfm / "stages" / "sfm").glob("*/cameras.json")).read_text())["cameras"]
    work = tmp_path / "work"
    shutil.copytree(tiny_sfm, work, ignore=shutil.ignore_patterns(".lock"))  # ingest and calibrate stay cached
    run_to_sfm(tiny_capture, work, capsys, "--force", "sfm", "--set", "sfm.num_threads=1")
    one = json.loads(next((work / "stages" / "sfm").glob("*/cameras.json")).read_text())["cameras"]
    assert one == ref
    stages, metrics, _ = run_to_sfm(tiny_capture, work, capsys, "--set", "sfm.matching=retrieval",
                                    "--set", "sfm.retrieval_neighbours=10")
    log = Path(stages["sfm"]["log"]).read_text()
    assert "(retrieval: " in log and "of the 120 pairs, 10 neighbours each" in log
    assert metrics["sfm.registered"] == 16 and metrics["sfm.rot_err_deg_median"] < 0.4


def _sub_capture(source: Path, target: Path, cameras: list[str]) -> Path:
    """A copy of `source` keeping only some cameras (their shots, board shots and ground truth)."""
    shutil.copytree(source, target, ignore=shutil.ignore_patterns(".pipeline"))
    manifest = yaml.safe_load((target / "capture.yaml").read_text())
    manifest["cameras"] = [c for c in manifest["cameras"] if c["id"] in cameras]
    manifest["shots"] = [s for s in manifest["shots"] if s["camera"] in cameras]
    manifest["calibration"] = [c for c in manifest["calibration"] if c["camera"] in cameras]
    manifest["split"]["test_cameras"] = []
    (target / "capture.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    return target


def test_two_cameras_facing_each_other_fail_clearly(tiny_capture, tmp_path, capsys):
    capture = _sub_capture(tiny_capture, tmp_path / "pair", ["cam00", "cam08"])  # 180° apart
    stages, metrics, err = run_to_sfm(capture, tmp_path / "work", capsys, expect=2)
    assert "error: stage sfm: COLMAP registered no model" in err.strip().splitlines()[-1]
    assert "add cameras or give extrinsics" in err


def test_given_extrinsics_still_run_sfm_for_its_artifacts(tiny_capture, tmp_path, capsys):
    """Known poses do not skip sfm: it still provides cameras.json, transforms.json and a model
    triangulated at those poses (tests/stages/test_rigs.py runs it)."""
    capture = tmp_path / "posed"
    shutil.copytree(tiny_capture, capture, ignore=shutil.ignore_patterns(".pipeline"))
    manifest = yaml.safe_load((capture / "capture.yaml").read_text())
    gt = json.loads((capture / "ground_truth" / "cameras.json").read_text())
    for cam in manifest["cameras"]:
        cam["extrinsics"] = {"R": gt[cam["id"]]["R"], "t": gt[cam["id"]]["t"]}
    (capture / "capture.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    assert main(["run", str(capture), "--work", str(tmp_path / "w"), "--dry-run", "--only", SFM_STAGES],
                registry=default_registry()) == 0
    out = capsys.readouterr().out
    assert "sfm          would run  never run" in out


def _lose_matches(pycolmap, database: Path, name: str) -> int:
    """Store every pair of image `name` with no match and an empty two-view geometry, as
    COLMAP's multi-threaded matcher once left a rig camera; how many pairs it had matches in."""
    db = pycolmap.Database.open(str(database))
    ids = {im.name: im.image_id for im in db.read_all_images()}
    had = 0
    for other, j in ids.items():
        if other == name or not db.exists_matches(ids[name], j):
            continue
        had += len(db.read_matches(ids[name], j)) > 0
        db.delete_matches(ids[name], j)
        db.write_matches(ids[name], j, np.zeros((0, 2), np.uint32))
        if db.exists_two_view_geometry(ids[name], j):
            db.delete_two_view_geometry(ids[name], j)
        db.write_two_view_geometry(ids[name], j, pycolmap.TwoViewGeometry())
    db.close()
    return had


def test_an_image_left_without_matches_is_matched_again(tiny_sfm, tmp_path):
    """An image whose every pair holds no match is found and its pairs matched again; an intact
    database is left as it is."""
    import pycolmap

    from stages import reconstruction

    source = next((tiny_sfm / "stages" / "sfm").glob("*/colmap/database.db"))
    database = tmp_path / "database.db"
    shutil.copy(source, database)
    matching, verification = pycolmap.FeatureMatchingOptions(), pycolmap.TwoViewGeometryOptions()
    said = []
    assert reconstruction.unmatched_images(pycolmap, database) == {}
    assert reconstruction.rematch_unmatched(pycolmap, database, matching, verification, said.append) == {}
    assert said == [] and not (tmp_path / "rematch_pairs.txt").exists()

    db = pycolmap.Database.open(str(database))
    before = {pycolmap.pair_id_to_image_pair(p): len(m) for p, m in zip(*db.read_all_matches())}
    n_images = db.num_images()
    cam05_id = db.read_image_with_name("cam05.png").image_id
    db.close()
    had = _lose_matches(pycolmap, database, "cam05.png")
    assert had >= 2
    lost = reconstruction.unmatched_images(pycolmap, database)
    assert list(lost) == ["cam05.png"] and len(lost["cam05.png"]) == n_images - 1
    counts = reconstruction.rematch_unmatched(pycolmap, database, matching, verification, said.append)
    assert "no match in any pair (cam05); matching their" in said[0]
    assert counts["cam05.png"] >= 30
    db = pycolmap.Database.open(str(database))
    after = {pycolmap.pair_id_to_image_pair(p): len(m) for p, m in zip(*db.read_all_matches())}
    verified = db.num_verified_image_pairs()
    db.close()
    cam05 = {k for k in set(before) | set(after) if cam05_id in k}
    assert sum(after.get(k, 0) > 0 for k in cam05) == had
    assert {k: v for k, v in after.items() if k not in cam05} == {k: v for k, v in before.items() if k not in cam05}
    assert verified > 0 and reconstruction.unmatched_images(pycolmap, database) == {}
