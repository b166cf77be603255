"""The light-stage labels as tensors: the lights a set of patterns uses and their weights.

Rays through the pixels and casting against the mesh (hit depth for the samples, the smooth
normal as the shading frame's base, shadow rays to every light) live in `stages.raycast`,
shared with the normals stage."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class LightTable:
    ids: list
    pos: np.ndarray
    """(L, 3) position of point lights, direction towards distant ones."""
    is_point: np.ndarray
    intensity: np.ndarray

    @classmethod
    def from_capture(cls, capture, ids=None) -> "LightTable":
        lights = capture.lights
        ids = list(ids) if ids is not None else list(lights)
        pos = np.array([lights[i].position if lights[i].position is not None else lights[i].direction for i in ids],
                       np.float64).reshape(-1, 3)
        is_point = np.array([lights[i].position is not None for i in ids], bool)
        intensity = np.array([lights[i].intensity for i in ids], np.float64).reshape(-1, 3)
        return cls(ids, pos, is_point, intensity)

    def torch(self, device="cpu") -> dict:
        return {"pos": torch.tensor(self.pos, dtype=torch.float32, device=device),
                "is_point": torch.tensor(self.is_point, device=device),
                "intensity": torch.tensor(self.intensity, dtype=torch.float32, device=device)}


def pattern_matrix(capture, pattern_ids, light_ids) -> np.ndarray:
    """(P, L, 3) RGB weight of every light in every pattern."""
    col = {lid: k for k, lid in enumerate(light_ids)}
    W = np.zeros((len(pattern_ids), len(light_ids), 3), np.float32)
    for p, pid in enumerate(pattern_ids):
        for lid, w in capture.patterns[pid].weights.items():
            W[p, col[lid]] = w if isinstance(w, (tuple, list)) else (w, w, w)
    return W


def pattern_lights(capture, pattern_ids) -> list:
    """Ids of the lights any of the patterns switches on, in manifest order."""
    used = {lid for pid in pattern_ids for lid in capture.patterns[pid].weights}
    return [lid for lid in capture.lights if lid in used]
