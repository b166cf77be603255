"""Shared fixtures: a small but complete capture directory written from a manifest dict."""

from __future__ import annotations

import copy
import signal
from pathlib import Path

import pytest
import yaml


def interruptible_child() -> None:
    """`preexec_fn` for a child the test stops with SIGINT: restores SIGINT's default. A test
    session started in the background by a non-interactive shell ignores SIGINT, a child inherits
    that, and Python then installs no KeyboardInterrupt handler, so Ctrl-C never reaches it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def base_manifest() -> dict:
    cameras = [{"id": f"cam{i}", "width": 64, "height": 48, "intrinsics_group": "lens"} for i in range(3)]
    lights = [{"id": f"L{i}", "position": [1.0 * i, 2.0, 1.5], "intensity": [1.0, 1.0, 1.0]} for i in range(2)]
    patterns = [{"id": "olat_L0", "weights": {"L0": 1.0}}, {"id": "olat_L1", "weights": {"L1": 1.0}},
                {"id": "warm", "weights": {"L0": [1.0, 0.6, 0.3], "L1": 0.5}}]
    shots = [{"file": f"images/cam{c}_{p['id']}.png", "camera": f"cam{c}", "pattern": p["id"]}
             for c in range(3) for p in patterns]
    return {
        "schema_version": 1,
        "name": "toy-garment",
        "cameras": cameras,
        "lights": lights,
        "patterns": patterns,
        "board": {"squares_x": 7, "squares_y": 5, "square_size": 0.04, "marker_size": 0.03,
                  "dictionary": "DICT_5X5_100"},
        "calibration": [{"file": f"calibration/cam{c}_board.png", "camera": f"cam{c}"} for c in range(3)],
        "materials": [{"id": "cotton", "swatch": "swatches/cotton.png"}],
        "shots": shots,
        "split": {"test_cameras": ["cam2"], "test_patterns": ["warm"]},
    }


def write_capture(root: Path, manifest: dict, create_files: bool = True) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    if create_files:
        paths = [s["file"] for s in manifest.get("shots", []) if isinstance(s, dict) and "file" in s]
        paths += [c["file"] for c in manifest.get("calibration", []) if isinstance(c, dict) and "file" in c]
        paths += [m["swatch"] for m in manifest.get("materials", []) if isinstance(m, dict) and m.get("swatch")]
        for i, rel in enumerate(paths):
            if not isinstance(rel, str) or rel.startswith("/") or ".." in rel:
                continue
            target = root / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(bytes((i * 7 + k) % 251 for k in range(200)))
    (root / "capture.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    return root


@pytest.fixture
def manifest() -> dict:
    return copy.deepcopy(base_manifest())


@pytest.fixture
def capture_dir(tmp_path: Path) -> Path:
    return write_capture(tmp_path / "capture", base_manifest())


@pytest.fixture(scope="session")
def tiny_capture(tmp_path_factory) -> Path:
    """One tiny synthetic capture (seed 0, 16-bit linear PNG) shared by read-only tests.
    Tests must not write into it (run the pipeline with --work elsewhere)."""
    from sample_data_gen import generate

    return generate(tmp_path_factory.mktemp("gen") / "tiny", size="tiny", seed=0, progress=False)


@pytest.fixture(scope="session")
def tiny_raw_capture(tmp_path_factory) -> Path:
    """The same capture as `tiny_capture` (seed 0) written as Bayer DNG files."""
    from sample_data_gen import generate

    return generate(tmp_path_factory.mktemp("gen_raw") / "tiny_raw", size="tiny", seed=0, raw=True, progress=False)
