"""The capture manifest: a valid one loads; every malformed one gives exit 2 and one line."""

from __future__ import annotations

import math
import os
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.errors import ManifestError
from pipeline.manifest import load_manifest
from tests.conftest import write_capture
from tests.pipeline.toy_stages import toy_registry


def test_valid_manifest_loads(capture_dir: Path):
    capture = load_manifest(capture_dir)
    assert list(capture.cameras) == ["cam0", "cam1", "cam2"]
    assert capture.patterns["warm"].weights["L0"] == (1.0, 0.6, 0.3)
    assert capture.patterns["warm"].weights["L1"] == 0.5
    assert capture.lighting_conditions == 3
    train = [s for s in capture.manifest.shots if capture.is_training_shot(s)]
    # 2 training cameras x 2 training patterns
    assert len(train) == 4 and all(s.camera != "cam2" and s.pattern != "warm" for s in train)
    assert "swatches/cotton.png" in capture.files() and "calibration/cam0_board.png" in capture.files()


def test_quaternion_extrinsics_become_a_rotation(tmp_path: Path, manifest: dict):
    half = math.sqrt(0.5)
    manifest["cameras"][0]["extrinsics"] = {"quaternion": [2 * half, 0, 0, 2 * half], "t": [0, 0, 1]}
    capture = load_manifest(write_capture(tmp_path / "c", manifest))
    R = capture.cameras["cam0"].extrinsics.rotation_matrix()  # 90° about z, from a quaternion of norm 2
    expected = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    assert all(abs(R[i][j] - expected[i][j]) < 1e-12 for i in range(3) for j in range(3))


def test_board_stage_poses_load(tmp_path: Path, manifest: dict):
    manifest["board"]["stage_poses"] = [{"id": "turntable_0", "quaternion": [1, 0, 0, 0], "t": [0, 0, 0.5]}]
    manifest["calibration"][1]["board_pose"] = "turntable_0"
    capture = load_manifest(write_capture(tmp_path / "c", manifest))
    pose = capture.manifest.board.stage_poses[0]
    assert pose.rotation_matrix() == [[1, 0, 0], [0, 1, 0], [0, 0, 1]] and pose.t == (0, 0, 0.5)
    assert [c.board_pose for c in capture.manifest.calibration] == [None, "turntable_0", None]


def _set(path: str, value):
    def mutate(m: dict, root: Path):
        target = m
        parts = path.split(".")
        for part in parts[:-1]:
            target = target[int(part)] if part.isdigit() else target[part]
        last = parts[-1]
        if value is DELETE:
            del target[int(last) if last.isdigit() else last]
        elif last.isdigit():
            target[int(last)] = value
        else:
            target[last] = value
    return mutate


DELETE = object()


def _escape_by_link(m: dict, root: Path):
    outside = root.parent / "outside.png"
    outside.write_bytes(b"not in the capture")
    link = root / "images" / "cam0_olat_L0.png"
    link.unlink()
    os.symlink(outside, link)


def _remove_file(m: dict, root: Path):
    (root / "images" / "cam1_warm.png").unlink()


def _yaml_text(text: str):
    def mutate(m: dict, root: Path):
        (root / "capture.yaml").write_text(text)
    mutate.rewrites = True
    return mutate


def _duplicate_key(m: dict, root: Path):
    text = (root / "capture.yaml").read_text()
    (root / "capture.yaml").write_text(text.replace("name: toy-garment", "name: toy-garment\nname: again"))


_duplicate_key.rewrites = True


MALFORMED = {
    "missing shots": (_set("shots", DELETE), ["shots", "required field is missing"]),
    "wrong type": (_set("cameras.0.width", "wide"), ["cameras[0].width", "integer", "'wide'"]),
    "unknown camera": (_set("shots.4.camera", "cam9"), ["shots[4].camera", "unknown camera 'cam9'", "cam0"]),
    "unknown light": (_set("patterns.0.weights", {"L7": 1.0}), ["patterns[0].weights.L7", "unknown light 'L7'"]),
    "unknown pattern": (_set("shots.0.pattern", "disco"), ["shots[0].pattern", "unknown pattern 'disco'"]),
    "duplicate camera": (_set("cameras.1.id", "cam0"), ["cameras[1].id", "duplicate camera id 'cam0'"]),
    "duplicate light": (_set("lights.1.id", "L0"), ["lights[1].id", "duplicate light id 'L0'"]),
    "dotdot path": (_set("shots.0.file", "../elsewhere.png"), ["shots[0].file", "contains '..'"]),
    "absolute path": (_set("shots.0.file", "/etc/passwd"), ["shots[0].file", "is absolute"]),
    "link escapes": (_escape_by_link, ["shots[0].file", "leaves the capture directory through a link"]),
    "missing file": (_remove_file, ["shots[5].file", "'images/cam1_warm.png' not found"]),
    "empty shot list": (_set("shots", []), ["shots", "at least 1"]),
    "NaN intensity": (_set("lights.0.intensity", [float("nan"), 1.0, 1.0]), ["lights[0].intensity", "finite"]),
    "negative intensity": (_set("lights.1.intensity", [1.0, -0.5, 1.0]), ["lights[1].intensity[1]", "greater than or equal to 0"]),
    "negative weight": (_set("patterns.0.weights", {"L0": -1.0}), ["patterns[0].weights.L0"]),
    "unknown field": (_set("cameras.0.focal", 900), ["cameras[0].focal", "unknown field", "intrinsics_group"]),
    "newer schema": (_set("schema_version", 9), ["schema_version", "unsupported version 9"]),
    "both position and direction": (_set("lights.0.direction", [0, 0, 1]), ["lights[0]", "exactly one of 'position'"]),
    "not a rotation": (_set("cameras.0.extrinsics", {"R": [[1, 0, 0], [0, 2, 0], [0, 0, 1]], "t": [0, 0, 0]}),
                       ["cameras[0].extrinsics", "not a rotation"]),
    "zero quaternion": (_set("cameras.0.extrinsics", {"quaternion": [0, 0, 0, 1e-9], "t": [0, 0, 0]}),
                        ["cameras[0].extrinsics", "norm"]),
    "unknown test camera": (_set("split.test_cameras", ["cam7"]), ["split.test_cameras[0]", "unknown camera 'cam7'"]),
    "all cameras test": (_set("split.test_cameras", ["cam0", "cam1", "cam2"]), ["split.test_cameras", "at least one camera"]),
    "duplicate shot file": (_set("shots.1.file", "images/cam0_olat_L0.png"), ["shots[1].file", "listed twice"]),
    "group size mismatch": (_set("cameras.2.width", 32), ["cameras[2].intrinsics_group", "share the image size"]),
    "bad board": (_set("board.dictionary", "DICT_9X9_1"), ["board", "unknown ArUco dictionary"]),
    "negative time": (_set("shots.0.time", -1.0), ["shots[0].time", "greater than or equal to 0"]),
    "unknown board pose": (_set("calibration.0.board_pose", "turntable_9"),
                           ["calibration[0].board_pose", "unknown board pose 'turntable_9'", "board.stage_poses"]),
    "board pose not a rotation": (_set("board.stage_poses", [{"id": "p0", "R": [[1, 0, 0], [0, 1, 0], [0, 0, 3]],
                                                              "t": [0, 0, 0]}]),
                                  ["board.stage_poses[0]", "not a rotation"]),
    "duplicate board pose": (_set("board.stage_poses", [{"id": "p0", "quaternion": [1, 0, 0, 0], "t": [0, 0, 0]},
                                                        {"id": "p0", "quaternion": [1, 0, 0, 0], "t": [0, 0, 1]}]),
                             ["board.stage_poses[1].id", "duplicate board pose id 'p0'"]),
    "yaml syntax": (_yaml_text("schema_version: 1\ncameras: [\n"), ["capture.yaml", "line", "invalid YAML"]),
    "not a mapping": (_yaml_text("- just\n- a list\n"), ["capture.yaml", "must be a mapping"]),
    "duplicate yaml key": (_duplicate_key, ["duplicate key 'name'"]),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_manifest_is_one_line_and_exit_2(case: str, tmp_path: Path, manifest: dict, capsys):
    mutate, expected = MALFORMED[case]
    root = tmp_path / "capture"
    if getattr(mutate, "rewrites", False) or mutate in (_escape_by_link, _remove_file):
        write_capture(root, manifest)
        mutate(manifest, root)
    else:
        mutate(manifest, root)
        write_capture(root, manifest)
    code = main(["run", str(root)], registry=toy_registry())
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert "\n" not in err, f"not one line:\n{err}"
    assert err.startswith("error: ") and "Traceback" not in err
    for fragment in expected:
        assert fragment in err, f"{fragment!r} not in {err!r}"
    assert not (root / ".pipeline" / "stages").exists(), "nothing may run on a bad manifest"


def test_missing_manifest(tmp_path: Path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["status", str(tmp_path / "empty")], registry=toy_registry()) == 2
    err = capsys.readouterr().err
    assert "capture.yaml" in err and "manifest not found" in err


def test_manifest_error_names_file_and_field(tmp_path: Path, manifest: dict):
    manifest["cameras"][0]["height"] = 0
    root = write_capture(tmp_path / "c", manifest)
    with pytest.raises(ManifestError) as info:
        load_manifest(root)
    assert info.value.field == "cameras[0].height"
    assert info.value.source.endswith("capture.yaml")


def test_the_documented_example_manifest_is_valid(tmp_path: Path):
    import yaml

    readme = (Path(__file__).resolve().parents[2] / "docs" / "capture-format.md").read_text()
    block = readme.split("# Capture format", 1)[1].split("```yaml\n", 1)[1].split("```", 1)[0]
    data = yaml.safe_load(block)
    root = tmp_path / "readme_capture"
    (root / "ground_truth").mkdir(parents=True)
    write_capture(root, data)
    (root / "masks").mkdir()
    (root / "masks" / "cam00.png").write_bytes(b"mask")
    (root / "capture.yaml").write_text(block)
    capture = load_manifest(root)
    assert capture.patterns["warm_key"].weights["L00"] == (1.0, 0.7, 0.4)
    assert capture.cameras["cam00"].extrinsics.rotation_matrix()[0] == [1.0, 0.0, 0.0]
