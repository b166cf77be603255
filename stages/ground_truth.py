"""Which ground-truth files of a synthetic capture a stage reads (they enter its cache key)."""

from __future__ import annotations

from collections.abc import Iterable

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
