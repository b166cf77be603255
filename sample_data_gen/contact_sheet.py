"""A contact sheet of a capture: cameras × lights, plus ground-truth normals, masks, materials.

    python -m sample_data_gen.contact_sheet CAPTURE OUT.png [--cameras 4] [--scale 1.0]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import yaml

from .sensor import srgb_encode


def _read_linear(path: Path) -> np.ndarray:
    if path.suffix.lower() == ".dng":
        import rawpy

        with rawpy.imread(str(path)) as raw:
            rgb = raw.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, user_wb=[1, 1, 1, 1],
                                  output_color=rawpy.ColorSpace.raw, user_flip=0)
        return rgb.astype(np.float64) / 65535.0
    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None:
        raise OSError(f"cannot read {path}")
    data = data[..., ::-1].astype(np.float64)
    if data.max() > 255:
        return data / 65535.0
    return np.where(data / 255.0 <= 0.04045, data / 255.0 / 12.92, ((data / 255.0 + 0.055) / 1.055) ** 2.4)


def _tile(image_linear: np.ndarray, label: str, gain: float) -> np.ndarray:
    tile = (srgb_encode(image_linear * gain) * 255).astype(np.uint8)[..., ::-1].copy()
    cv2.putText(tile, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def make_contact_sheet(capture: Path, out: Path, cameras: int = 4, scale: float = 1.0) -> Path:
    manifest = yaml.safe_load((capture / "capture.yaml").read_text())
    shots = {(s["camera"], s["pattern"]): s["file"] for s in manifest["shots"]}
    camera_ids = [c["id"] for c in manifest["cameras"]]
    chosen = [camera_ids[int(i)] for i in np.linspace(0, len(camera_ids) - 1, min(cameras, len(camera_ids)))]
    lights = [p["id"] for p in manifest["patterns"] if p["id"].startswith("olat_")]
    olats = [lights[int(i)] for i in np.linspace(0, len(lights) - 1, min(3, len(lights)))]
    colour = [p["id"] for p in manifest["patterns"] if p["id"].startswith("colour_")][:1]
    columns = ["all_on", *olats, *colour]
    gt = capture / (manifest.get("ground_truth") or "ground_truth")
    rows = []
    for cam in chosen:
        tiles = []
        for pattern in columns:
            image = _read_linear(capture / shots[(cam, pattern)])
            gain = 1.0 if pattern in ("all_on", *colour) else len(lights) * 0.5
            tiles.append(_tile(image, f"{cam} {pattern}", gain))
        view = gt / "views" / cam
        if view.is_dir():
            normal = np.load(view / "normal.npy")
            mask = cv2.imread(str(view / "mask.png"), cv2.IMREAD_GRAYSCALE)
            material = cv2.imread(str(view / "material.png"), cv2.IMREAD_GRAYSCALE)
            n_tile = ((normal * 0.5 + 0.5) * 255 * (mask[..., None] > 0)).astype(np.uint8)[..., ::-1].copy()
            cv2.putText(n_tile, "GT normals", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
            m_tile = cv2.cvtColor(mask, cv2.COLOR_GRAY2BGR)
            cv2.putText(m_tile, "GT mask", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 255), 1, cv2.LINE_AA)
            palette = np.array([[0, 0, 0], [60, 180, 75], [200, 130, 0], [48, 130, 245], [180, 30, 145],
                                [75, 25, 230], [240, 240, 70]], dtype=np.uint8)
            mat_tile = palette[np.minimum(material, len(palette) - 1)].copy()
            cv2.putText(mat_tile, "GT materials", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                        cv2.LINE_AA)
            tiles += [n_tile, m_tile, mat_tile]
        rows.append(np.hstack(tiles))
    sheet = np.vstack(rows)
    if scale != 1.0:
        sheet = cv2.resize(sheet, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), sheet, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    info = gt / "scene.json"
    if info.is_file():
        regions = json.loads(info.read_text()).get("regions", {})
        print("regions:", ", ".join(f"{k}={v}" for k, v in regions.items()))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("capture", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--cameras", type=int, default=4, help="rows: this many cameras, spread over the rig")
    parser.add_argument("--scale", type=float, default=1.0, help="resize the sheet (e.g. 0.6 for the README)")
    args = parser.parse_args(argv)
    print(make_contact_sheet(args.capture, args.out, args.cameras, args.scale))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
