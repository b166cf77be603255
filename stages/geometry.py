"""Small geometry helpers shared by the stages (a library module, not a stage)."""

from __future__ import annotations

import numpy as np


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = True):
    """Similarity (s, R, t) minimising Σ |s R source_i + t − target_i|² (Umeyama 1991)."""
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if len(source) < 3 or len(source) != len(target):
        raise ValueError("a similarity needs at least 3 corresponding points")
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    xs, xt = source - mu_s, target - mu_t
    cov = xt.T @ xs / len(source)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var_s = (xs ** 2).sum() / len(source)
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_t - s * R @ mu_s
    return s, R, t


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix, robust near 0 and 180 degrees."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def closest_point_to_lines(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Least-squares point nearest to a set of lines (e.g. the optical axes of a rig)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for o, d in zip(origins, directions):
        d = d / np.linalg.norm(d)
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ o
    return np.linalg.lstsq(A, b, rcond=None)[0]
