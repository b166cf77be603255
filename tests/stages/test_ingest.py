"""Stage ingest: decoding of every format, labels, masks, and clear failures on bad files."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.cli import main
from pipeline.registry import Registry
from sample_data_gen.sensor import write_dng
from stages.imaging import ImageDecodeError, decode_image, srgb_to_linear
from stages.ingest import Ingest

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def run_ingest(capture: Path, work: Path, capsys, expect: int = 0) -> dict:
    code = main(["run", str(capture), "--work", str(work), "--json"], registry=Registry.of([Ingest()], CONFIGS))
    out, err = capsys.readouterr()
    assert code == expect, err
    return json.loads(out)["stages"] if expect == 0 else {"err": err}


def test_ingest_on_tiny(tiny_capture, tmp_path, capsys):
    stages = run_ingest(tiny_capture, tmp_path / "work", capsys)
    folder = Path(stages["ingest"]["dir"])
    index = json.loads((folder / "index.json").read_text())
    manifest = yaml.safe_load((tiny_capture / "capture.yaml").read_text())
    assert set(index["cameras"]) == {c["id"] for c in manifest["cameras"]}
    for cam_id, entry in index["cameras"].items():
        shots = [s for s in manifest["shots"] if s["camera"] == cam_id]
        array = np.load(folder / entry["array"], mmap_mode="r")
        assert array.shape == (len(shots), 360, 480, 3) and array.dtype == np.uint16
        assert [r["pattern"] for r in entry["shots"]] == [s["pattern"] for s in shots]
        assert [r["time"] for r in entry["shots"]] == [s.get("time") for s in shots]
        best = entry["shots"][entry["best_shot"]]
        assert best["pattern"] not in manifest["split"]["test_patterns"]
    # 16-bit linear PNG in, the same 16-bit values out (no precision lost).
    cam = "cam03"
    entry = index["cameras"][cam]
    row = next(r for r in entry["shots"] if r["pattern"] == "olat_L02")
    png = cv2.imread(str(tiny_capture / row["file"]), cv2.IMREAD_UNCHANGED)[..., ::-1]
    assert np.array_equal(np.load(folder / entry["array"], mmap_mode="r")[row["index"]], png)
    metrics = json.loads((tmp_path / "work" / "report" / "metrics.json").read_text())["metrics"]
    # Measured 0.99 on tiny seed 0: the rest is the half-covered pixels of the silhouette.
    assert metrics["ingest.mask_iou_min"] > 0.97
    assert metrics["ingest.shots"] == len(manifest["shots"])


def test_raw_capture_ingests_like_the_png_capture(tiny_capture, tiny_raw_capture, tmp_path, capsys):
    png = Path(run_ingest(tiny_capture, tmp_path / "png", capsys)["ingest"]["dir"])
    raw = Path(run_ingest(tiny_raw_capture, tmp_path / "raw", capsys)["ingest"]["dir"])
    a = np.load(png / "shots" / "cam01.npy", mmap_mode="r")[:, 4:-4, 4:-4].astype(np.float64) / 65535
    b = np.load(raw / "shots" / "cam01.npy", mmap_mode="r")[:, 4:-4, 4:-4].astype(np.float64) / 65535
    # Demosaicing interpolates two of three colours per pixel: small on average, larger at edges.
    assert np.abs(a - b).mean() < 0.004
    assert abs(a.mean() - b.mean()) < 0.001  # no brightness change: black/white levels respected


def test_decoders(tmp_path):
    rng = np.random.default_rng(0)
    srgb8 = rng.integers(0, 256, (8, 10, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), srgb8[..., ::-1])
    assert np.allclose(decode_image(tmp_path / "a.png"), srgb_to_linear(srgb8 / 255.0), atol=1e-6)
    assert np.allclose(decode_image(tmp_path / "a.png", "linear"), srgb8 / 255.0, atol=1e-6)
    lin16 = rng.integers(0, 65536, (8, 10, 3), dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "b.tif"), lin16[..., ::-1])
    assert np.allclose(decode_image(tmp_path / "b.tif"), lin16 / 65535.0, atol=1e-7)
    f32 = rng.random((8, 10, 3)).astype(np.float32) * 2
    cv2.imwrite(str(tmp_path / "c.tif"), f32[..., ::-1])
    assert np.allclose(decode_image(tmp_path / "c.tif"), f32, atol=1e-7)
    smooth = np.clip(cv2.GaussianBlur(rng.random((40, 60, 3)), (0, 0), 4), 0, 1)
    write_dng(tmp_path / "d.dng", smooth)
    assert np.abs(decode_image(tmp_path / "d.dng")[3:-3, 3:-3] - smooth[3:-3, 3:-3]).max() < 0.01


def test_jpeg_exif_orientation_is_honoured(tmp_path):
    from PIL import Image

    pixels = np.zeros((20, 40, 3), np.uint8)
    pixels[:, :20] = 255  # left half white
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90° clockwise to display"
    Image.fromarray(pixels).save(tmp_path / "rot.jpg", exif=exif.tobytes(), quality=95)
    image = decode_image(tmp_path / "rot.jpg")
    assert image.shape[:2] == (40, 20)  # displayed upright: portrait
    assert image[:15].mean() > 0.8 and image[25:].mean() < 0.2  # the white half is now on top


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty"])
def test_a_broken_file_is_named_and_nothing_else_is_lost(tiny_capture, tmp_path, capsys, damage):
    capture = tmp_path / "capture"
    shutil.copytree(tiny_capture, capture, ignore=shutil.ignore_patterns(".pipeline"))
    first = run_ingest(capture, tmp_path / "work", capsys)
    victim = capture / "images" / "cam02" / "olat_L01.png"
    data = victim.read_bytes()
    victim.write_bytes({"truncate": data[: len(data) // 2], "garbage": b"\x89PNG not really" * 50,
                        "empty": b""}[damage])
    err = run_ingest(capture, tmp_path / "work", capsys, expect=2)["err"]
    last = err.strip().splitlines()[-1]
    assert "images/cam02/olat_L01.png" in last and last.startswith("error: stage ingest: ")
    assert Path(first["ingest"]["dir"]).is_dir(), "the earlier result must survive"


def test_a_shot_of_the_wrong_size_is_refused(tiny_capture, tmp_path, capsys):
    capture = tmp_path / "capture"
    shutil.copytree(tiny_capture, capture, ignore=shutil.ignore_patterns(".pipeline"))
    cv2.imwrite(str(capture / "images" / "cam00" / "all_on.png"), np.zeros((100, 200, 3), np.uint16))
    err = run_ingest(capture, tmp_path / "work", capsys, expect=2)["err"]
    assert "images/cam00/all_on.png is 200x100, but camera cam00 is 480x360" in err


def test_manifest_masks_are_used(tiny_capture, tmp_path, capsys):
    capture = tmp_path / "capture"
    shutil.copytree(tiny_capture, capture, ignore=shutil.ignore_patterns(".pipeline"))
    manifest = yaml.safe_load((capture / "capture.yaml").read_text())
    box = np.zeros((360, 480), np.uint8)
    box[100:200, 150:300] = 255
    cv2.imwrite(str(capture / "mask_cam00.png"), box)
    manifest["cameras"][0]["mask"] = "mask_cam00.png"
    (capture / "capture.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    folder = Path(run_ingest(capture, tmp_path / "work", capsys)["ingest"]["dir"])
    index = json.loads((folder / "index.json").read_text())
    assert index["cameras"]["cam00"]["mask_source"] == "manifest"
    assert np.array_equal(cv2.imread(str(folder / "masks" / "cam00.png"), 0), box)
    assert index["cameras"]["cam01"]["mask_source"].startswith("estimated")


def test_decode_errors_say_why(tmp_path):
    (tmp_path / "x.png").write_bytes(b"")
    with pytest.raises(ImageDecodeError, match="empty file"):
        decode_image(tmp_path / "x.png")
    (tmp_path / "y.dng").write_bytes(b"not a raw file at all" * 10)
    with pytest.raises(ImageDecodeError, match="not a readable RAW file"):
        decode_image(tmp_path / "y.dng")


def test_background_level_and_spread_are_measured_on_the_border():
    """Hand-made brightest-shot images, 100x100, border band 4 px: a dark stage with a garment
    reaching the bottom edge, and the same garment on a grey backdrop."""
    from stages.backgrounds import classify_background
    from stages.ingest import IngestConfig

    cfg = IngestConfig()
    dark = np.zeros((100, 100), np.float32)
    dark[30:100, 30:70] = 0.8  # the garment, touching the bottom border
    out = classify_background(dark, cfg)
    # Band: 1536 pixels, 4 x 40 = 160 of them garment (10.4 %): median 0, 90th percentile 0.8.
    assert out == {"kind": "dark", "level": 0.0, "spread": 1.0}
    grey = dark.copy()
    grey[dark == 0] = 0.2
    out = classify_background(grey, cfg)
    assert out["kind"] == "lit" and out["level"] == pytest.approx(0.25) and out["spread"] == pytest.approx(0.75)
    assert classify_background(grey, IngestConfig(background="dark"))["kind"] == "dark"
    assert classify_background(np.zeros((10, 10), np.float32), cfg)["kind"] == "dark"


def test_estimated_masks_fill_small_holes_and_keep_large_ones():
    from stages.backgrounds import estimate_mask
    from stages.ingest import IngestConfig

    lum = np.zeros((200, 200), np.float32)
    lum[20:180, 20:180] = 1.0
    lum[50:53, 50:53] = 0.0     # 9 pixels < 0.001 x 40000 = 40: filled
    lum[100:110, 100:110] = 0.0  # 100 pixels: a real gap, kept
    mask = estimate_mask(lum, IngestConfig())
    assert mask[51, 51] and not mask[105, 105]
    assert mask.sum() == 160 * 160 - 100
