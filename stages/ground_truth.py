"""Which ground-truth files of a synthetic capture a stage reads (they enter its cache key)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from pipeline.manifest import Capture


def ground_truth_files(capture: Capture, names: Iterable[str] = (), view_names: Iterable[str] = (),
                       cameras: Iterable[str] | None = None) -> list[str]:
    """Capture-relative paths of the ground-truth files that exist: `names` in the ground-truth
    folder and `view_names` under `views/CAM/` for each of `cameras` (default: all); empty when
    the capture has no ground truth."""
    folder = capture.manifest.ground_truth
    if not folder:
        return []
    rels = [f"{folder}/{name}" for name in names]
    view_names = list(view_names)
    for cam in (cameras if cameras is not None else [c.id for c in capture.manifest.cameras]):
        rels += [f"{folder}/views/{cam}/{name}" for name in view_names]
    return [rel for rel in rels if capture.path(rel).is_file()]


def align_to_ground_truth(cameras: dict, gt_cameras: dict, ids: Iterable[str] | None = None, min_cameras: int = 3):
    """The Sim3 (s, R, t), X_gt ≈ s·R·X + t, that maps the reconstructed camera centres onto the
    true ones, over `ids` (default: every registered camera) that the ground truth also has.
    Returns ((s, R, t) or None when fewer than `min_cameras` are shared, the ids used)."""
    from .geometry import umeyama

    if ids is None:
        ids = [k for k, c in cameras.items() if c.get("registered", True)]
    common = [k for k in ids if k in gt_cameras]
    if len(common) < min_cameras:
        return None, common
    return umeyama(np.array([cameras[k]["center"] for k in common]),
                   np.array([gt_cameras[k]["center"] for k in common])), common
