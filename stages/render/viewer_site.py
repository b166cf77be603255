"""The browser viewer as a static site: the page's own files (stages/render/viewer/), the exported
garment (`garment.glb`) and `viewer.json`, which tells the page what the glTF file cannot: the
capture's cameras with their exact intrinsics, the lighting timeline, the material regions
and swaps, and where the garment is.

The page works from any static web server; `pipeline view` serves it on 127.0.0.1. A built site
is cached under the `site_key` of what it was built from; `write_site` builds one in place or
beside its folder and then moves it there."""

from __future__ import annotations

import hashlib
import json
import shutil
from importlib import resources
from pathlib import Path

import numpy as np

from .export import Asset, write_glb

PAGE_FILES = ("index.html", "viewer.js", "viewer.css", "vendor/three.bundle.min.js", "vendor/three.LICENSE.txt")
Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""The stage's z-up frame into the page's y-up world: (x, y, z) → (x, z, −y)."""


def page_dir() -> Path:
    return Path(str(resources.files("stages.render") / "viewer"))


def camera_entry(cam: dict) -> dict:
    """A capture camera for the page: intrinsics and its three.js world matrix (column-major)."""
    R = np.asarray(cam["R"], np.float64)
    centre = -R.T @ np.asarray(cam["t"], np.float64)
    m = np.eye(4)
    m[:3, :3] = Y_UP @ R.T @ np.diag([1.0, -1.0, -1.0])
    m[:3, 3] = Y_UP @ centre
    return {"id": cam["id"], "width": int(cam["width"]), "height": int(cam["height"]),
            "fx": float(cam["fx"]), "fy": float(cam["fy"]), "cx": float(cam["cx"]), "cy": float(cam["cy"]),
            "matrixWorld": [float(v) for v in m.T.reshape(-1)]}


def timeline_entry(timeline) -> dict | None:
    """A `Timeline`'s tracks, filled in (positions in the stage frame, where the light nodes are)."""
    if timeline is None:
        return None
    return {"name": timeline.source, "duration": float(timeline.duration), "fps": float(timeline.fps),
            "tracks": [{"light": tr.light_id, "point": bool(tr.is_point), "interpolation": tr.interpolation,
                        "times": [float(v) for v in tr.times], "intensity": [float(v) for v in tr.intensity],
                        "colour": np.asarray(tr.colour, float).round(6).tolist(),
                        "position": np.asarray(tr.position, float).round(6).tolist()} for tr in timeline.tracks]}


def build_site(folder: Path, asset: Asset, title: str, timeline=None) -> dict:
    """Write the page, `garment.glb` and `viewer.json` into `folder` (created; a file of the same
    name is replaced). Returns the config written."""
    folder = Path(folder)
    (folder / "vendor").mkdir(parents=True, exist_ok=True)
    src = page_dir()
    for name in PAGE_FILES:
        shutil.copyfile(src / name, folder / name)
    written = write_glb(folder / "garment.glb", asset)
    pts = asset.mesh.positions @ Y_UP.T
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = (lo + hi) / 2.0
    radius = float(max(np.linalg.norm(hi - lo) / 2.0, 1e-6))
    # The spot starts between the first camera and the garment, up and to the side, where its
    # handle is in view; its intensity gives the garment the irradiance the first point light gives.
    if asset.cameras:
        R = np.asarray(asset.cameras[0]["R"], float)
        towards = Y_UP @ (-R.T @ np.asarray(asset.cameras[0]["t"], float)) - centre
        towards /= max(np.linalg.norm(towards), 1e-12)
    else:
        towards = np.array([0.0, 0.0, 1.0])
    side = np.cross([0.0, 1.0, 0.0], towards)
    side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-9 else np.array([1.0, 0.0, 0.0])
    spot = centre + radius * (1.2 * towards + 0.2 * np.array([0.0, 1.0, 0.0]) + 0.3 * side)
    point = [l for l in asset.lights if l["type"] == "point"]
    ref = np.linalg.norm(Y_UP @ np.asarray(point[0]["position"], float) - centre) if point else np.linalg.norm(spot - centre)
    spot_scale = float((np.linalg.norm(spot - centre) / max(ref, 1e-9)) ** 2)
    n_regions = len(asset.regions)
    config = {"title": title, "asset": "garment.glb",
              "centre": [float(v) for v in centre], "radius": radius,
              "lights": [{"id": str(l["id"]), "type": l["type"]} for l in asset.lights],
              "cameras": [camera_entry(c) for c in asset.cameras],
              "timeline": timeline_entry(timeline),
              "regions": [{"name": str(name), "primitive": k} for k, (name, _) in enumerate(asset.regions)],
              "variants": [{"name": str(name), "material": n_regions + k} for k, (name, _) in enumerate(asset.variants)],
              "spot": {"position": [float(v) for v in spot], "intensity_scale": spot_scale},
              "export": {k: v for k, v in asset.meta.items() if k != "seconds"}, "bytes": written["bytes"]}
    (folder / "viewer.json").write_text(json.dumps(config, indent=1))
    return config


def site_key(size: int, variants: bool, upstream: dict, lighting: Path | None) -> str:
    """16 hex digits of a hash of what a site is built from: the texture size, the variants
    option, the upstream output folders (the available ones, by stage name), the lighting
    timeline file's bytes and the page's own files."""
    h = hashlib.sha256()
    parts = {"format": 1, "size": size, "variants": bool(variants),
             "upstream": {k: str(v.dir) for k, v in sorted(upstream.items()) if v.available},
             "lighting": hashlib.sha256(Path(lighting).read_bytes()).hexdigest() if lighting else None}
    h.update(json.dumps(parts, sort_keys=True).encode())
    page = page_dir()
    for name in PAGE_FILES:
        h.update((page / name).read_bytes())
    return h.hexdigest()[:16]


def copy_site(built: Path, target: Path) -> None:
    """The files of the built site `built` into `target` (created; files of the same name
    replaced, others left), each written to a temporary name and renamed."""
    for src in sorted(built.rglob("*")):
        if src.is_file():
            dst = target / src.relative_to(built)
            dst.parent.mkdir(parents=True, exist_ok=True)
            tmp = dst.with_name(dst.name + ".tmp")
            shutil.copyfile(src, tmp)
            tmp.replace(dst)


def write_site(folder: Path, asset: Asset, title: str, timeline=None, staged: bool = False) -> None:
    """`build_site` into `folder`; with `staged`, built in `FOLDER.tmp` and moved into place
    once complete (a previous `folder` is replaced)."""
    target = folder if not staged else folder.with_name(folder.name + ".tmp")
    if staged:
        shutil.rmtree(target, ignore_errors=True)
    build_site(target, asset, title, timeline)
    if staged:
        shutil.rmtree(folder, ignore_errors=True)
        target.rename(folder)


def site_megabytes(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6
