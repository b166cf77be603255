"""Stress: geometry inputs (pipeline.manifest extrinsics, stages.geometry, sfm's normalised frame):
rotations far from orthonormal and quaternions of near-zero or huge norm are refused naming the
field or normalised exactly; a camera at the rig's centre or straight above it gives a finite frame."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import ManifestError, StageInputError
from pipeline.manifest import Extrinsics, load_manifest
from stages.frames import normalised_frame
from stages.geometry import closest_point_to_lines, rotation_angle_deg, umeyama
from tests.conftest import write_capture


def _load_with(tmp_path: Path, manifest: dict, extrinsics: dict):
    manifest["cameras"][0]["extrinsics"] = extrinsics
    return load_manifest(write_capture(tmp_path / "cap", manifest))


c, s = math.cos(0.3), math.sin(0.3)
ROT = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]


@pytest.mark.parametrize("R", [
    [[2, 0, 0], [0, 2, 0], [0, 0, 2]],  # scaled
    [[1, 0.5, 0], [0, 1, 0], [0, 0, 1]],  # sheared
    [[1, 0, 0], [0, 1, 0], [0, 0, -1]],  # a reflection (det −1)
    [[0, 0, 0], [0, 0, 0], [0, 0, 0]],  # rank 0
    [[1e200, 0, 0], [0, 1e200, 0], [0, 0, 1e200]],  # overflows RᵀR
    [[ROT[0][0] + 2e-3, ROT[0][1], 0], ROT[1], ROT[2]],  # 2e-3 off: above the 1e-3 tolerance
], ids=["scaled", "sheared", "reflection", "zero", "huge", "just-outside"])
def test_rotations_far_from_orthonormal_are_refused_naming_the_field(tmp_path, manifest, R):
    with pytest.raises(ManifestError) as info:
        _load_with(tmp_path, manifest, {"R": R, "t": [0, 0, 1]})
    text = str(info.value)
    assert "cameras[0].extrinsics" in text and "R is not a rotation" in text and "quaternion" in text
    assert "\n" not in text


def test_a_rotation_within_the_tolerance_is_accepted_as_given(tmp_path, manifest):
    R = [[ROT[0][0] + 5e-4, ROT[0][1], 0.0], ROT[1], ROT[2]]  # |RᵀR − I| ≈ 1e-3 · c
    capture = _load_with(tmp_path, manifest, {"R": R, "t": [0, 0, 1]})
    assert capture.cameras["cam0"].extrinsics.rotation_matrix() == [list(map(float, row)) for row in R]


@pytest.mark.parametrize("q", [[0, 0, 0, 0], [1e-7, 0, 0, 0], [4e-7, -4e-7, 4e-7, -4e-7], [1e-300, 0, 0, 1e-300]],
                         ids=["zero", "1e-7", "norm-8e-7", "subnormal"])
def test_quaternions_of_near_zero_norm_are_refused(tmp_path, manifest, q):
    with pytest.raises(ManifestError) as info:
        _load_with(tmp_path, manifest, {"quaternion": q, "t": [0, 0, 1]})
    assert "cameras[0].extrinsics" in str(info.value) and "quaternion has norm" in str(info.value)


@pytest.mark.parametrize("scale", [2e-6, 1e-3, 1.0, 1e10, 1e200, 1e300])
def test_quaternions_of_any_other_norm_give_the_same_rotation(scale):
    """90° about x from (1, 1, 0, 0)·scale: exact for every scale (1e200 used to overflow the norm
    and silently give the identity)."""
    R = np.array(Extrinsics(quaternion=(scale, scale, 0.0, 0.0), t=(0, 0, 0)).rotation_matrix())
    assert np.allclose(R, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    assert abs(np.linalg.det(R) - 1) < 1e-12


def test_given_extrinsics_reach_the_posed_cameras_orthonormal(tmp_path, manifest):
    """Both forms end as a proper rotation with the centre −Rᵀt."""
    capture = _load_with(tmp_path, manifest, {"quaternion": [3.0, 0.0, 3.0, 0.0], "t": [0.0, 0.0, 2.0]})
    R = np.array(capture.cameras["cam0"].extrinsics.rotation_matrix())
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and rotation_angle_deg(R) == pytest.approx(90.0)


# ---------------------------------------------------------------------------------------------
# Rig geometry: cameras at (or straight above) the scene centre


def _ring(n: int = 8, radius: float = 2.5, height: float = 0.0):
    """World-to-camera rotations and centres of cameras on a ring looking at the origin (z up)."""
    rotations, centres = [], []
    for k in range(n):
        a = 2 * math.pi * k / n
        centre = np.array([radius * math.cos(a), radius * math.sin(a), height])
        forward = -centre / np.linalg.norm(centre)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        rotations.append(np.stack([right, np.cross(forward, right), forward]))
        centres.append(centre)
    return np.array(centres), np.array(rotations)


def _overhead(height: float = 2.5, yaw: float = 0.4):
    """A camera straight above the origin looking down (image x along yaw)."""
    right = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    forward = np.array([0.0, 0.0, -1.0])
    return np.array([0.0, 0.0, height]), np.stack([right, np.cross(forward, right), forward])


def _check_frame(s, R, t, centres, rotations):
    assert np.isfinite(s) and np.isfinite(R).all() and np.isfinite(t).all()
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
    new = s * centres @ R.T + t
    assert np.mean(np.linalg.norm(new, axis=1)) == pytest.approx(1.0)
    ups = -(rotations[:, 1] @ R.T)
    assert np.mean(ups, axis=0)[2] > 0.5  # +z is the rig's up
    return new


def test_the_ring_frame_is_centred_upright_and_unit():
    centres, rotations = _ring()
    s, R, t = normalised_frame(centres, rotations)
    new = _check_frame(s, R, t, centres, rotations)
    assert np.allclose(new[0], [1.0, 0.0, 0.0], atol=1e-12)  # x towards the first camera
    assert np.allclose(new[:, 2], 0.0, atol=1e-12)


@pytest.mark.parametrize("where", ["overhead-first", "at-centre-first"])
def test_a_first_camera_on_the_vertical_through_the_centre_gives_a_finite_frame(where):
    """The old code took x from the first camera's horizontal offset: 0/0 = NaN for a camera at the
    centre (or straight above it under a vertical mean up). Now the farthest camera sets x then."""
    centres, rotations = _ring()
    if where == "overhead-first":
        c0, r0 = _overhead()
    else:  # at the scene centre, looking out along +x
        c0, r0 = np.zeros(3), rotations[4]
    centres, rotations = np.vstack([c0, centres]), np.vstack([r0[None], rotations])
    s, R, t = normalised_frame(centres, rotations)
    new = _check_frame(s, R, t, centres, rotations)
    # Some camera (the first when it is off the mean up's vertical, else the farthest) sets +x.
    assert np.any((new[:, 0] > 0.1) & (np.abs(new[:, 1]) < 1e-9))
    if where == "at-centre-first":  # ups unchanged: the frame is the ring's own
        assert np.allclose(new[0], 0.0, atol=1e-12)
        horizontal = np.linalg.norm(new[1:, :2], axis=1)
        assert np.allclose(horizontal, horizontal[0], rtol=1e-9) and np.allclose(new[1:, 2], 0.0, atol=1e-12)


def test_cameras_sharing_one_centre_are_refused():
    centres, rotations = _ring()
    with pytest.raises(StageInputError, match="share one centre"):
        normalised_frame(np.zeros_like(centres), rotations)


def test_closest_point_of_axes_through_one_centre_is_that_centre():
    centres, rotations = _ring()
    assert np.allclose(closest_point_to_lines(centres, rotations[:, 2]), 0.0, atol=1e-12)
    # Every axis from one point (pure rotation): the point itself.
    p = np.array([0.3, -0.2, 1.0])
    assert np.allclose(closest_point_to_lines(np.tile(p, (8, 1)), rotations[:, 2]), p, atol=1e-12)


def test_umeyama_refuses_fewer_than_three_points_and_recovers_a_similarity():
    centres, _ = _ring(6)
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(centres[:2], centres[:2])
    R = np.array(ROT)
    s, R_fit, t = umeyama(centres, 3.0 * centres @ R.T + [1.0, 2.0, 3.0])
    assert s == pytest.approx(3.0) and np.allclose(R_fit, R, atol=1e-12) and np.allclose(t, [1, 2, 3])
