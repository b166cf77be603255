"""`pipeline init`: write `capture.yaml` for a folder of photos, with what it can read or import,
and say what it guessed, what to check and what it could not decide ("?" questions).

Nothing is written until every input has been read and the manifest validates in memory; then
files from outside the capture are hard-linked (or copied) in, and `capture.yaml` is written.
"""

from __future__ import annotations

import filecmp
import json
import math
import os
import re
import shutil
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from pydantic import ValidationError

from .fsutil import atomic_write_text
from .importers import (
    ID_PATTERN,
    LIGHT_AXES,
    CameraRecord,
    InitError,
    LightTable,
    one_line,
    parse_board,
    has_colmap_model,
    read_colmap,
    read_light_table,
    read_opencv_calibration,
    read_pattern_table,
    read_transforms,
)
from .manifest import MANIFEST_NAME, SCHEMA_VERSION, WORK_DIR_NAME, Manifest, load_manifest

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff"}
RAW_SUFFIXES = {".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw"}
RESERVED_DIRS = {"calibration", "ground_truth", "swatches", "masks", WORK_DIR_NAME}
CAMERA_TOKEN = re.compile(r"^(?P<cam>(?:cam(?:era)?|view|c)[-_]?\d+)(?:[-_. ]+(?P<rest>.+))?$", re.IGNORECASE)
ALL_TOKENS = {"all", "all_on", "allon", "full", "full_on", "fullon", "all_lights"}
OLAT_PREFIX = re.compile(r"^olat[-_]?(?P<ref>[A-Za-z0-9].*)$", re.IGNORECASE)
LIGHT_NUMBER = re.compile(r"^(?:l|light)[-_]?(?P<num>\d+)$", re.IGNORECASE)
NOT_SHOTS = {"mask": "a foreground mask (use --mask or --masks)",
             "normal_gt": "a ground-truth normal map (put it in a --ground-truth folder)",
             "normal": "a normal map (put it in a --ground-truth folder)",
             "depth": "a depth map", "albedo": "an albedo map"}
TOLERANCE = 1e-6


@dataclass
class InitOptions:
    """Everything `pipeline init` was asked to do (paths as given on the command line)."""

    images_dir: Path
    out: Path | None = None
    force: bool = False
    name: str | None = None
    length_unit: str | None = None
    colmap: Path | None = None
    transforms: Path | None = None
    opencv_calib: tuple[str, ...] = ()
    lights: Path | None = None
    light_intensities: Path | None = None
    light_axes: str | None = None
    patterns: Path | None = None
    board: str | None = None
    calibration: Path | None = None
    mask: Path | None = None
    masks: Path | None = None
    ground_truth: Path | None = None
    test_cameras: tuple[str, ...] = ()
    test_patterns: tuple[str, ...] = ()
    sensor_width: str | None = None


@dataclass
class InitResult:
    """The manifest written and what to tell the user about it."""

    capture_dir: Path
    manifest: dict
    summary: list[str] = field(default_factory=list)
    checks: list[str] = field(default_factory=list)
    questions: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        return self.summary + [f"check: {c}" for c in self.checks] + [f"? {q}" for q in self.questions]


@dataclass
class ImageFile:
    path: Path
    camera: str
    token: str | None
    width: int = 0
    height: int = 0
    rotated: bool = False
    pattern: str = ""


# ---------------------------------------------------------------------------------------------
# Small helpers


def natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def is_image(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES | RAW_SUFFIXES and not path.name.startswith(".")


def to_id(text: str) -> str:
    """`text` as a manifest id: characters outside [A-Za-z0-9_.:-] become '_'."""
    out = re.sub(r"[^A-Za-z0-9_.:-]", "_", text.strip())
    out = re.sub(r"^[^A-Za-z0-9]+", "", out)[:64]
    return out or "x"


def listing(ids, limit: int = 6) -> str:
    ids = list(ids)
    if len(ids) <= limit:
        return ", ".join(ids)
    return ", ".join(ids[: limit - 1]) + f", … {ids[-1]} ({len(ids)})"


def not_shot_reason(path: Path) -> str | None:
    stem = path.stem.lower()
    for key, reason in NOT_SHOTS.items():
        if stem == key or stem.endswith(("_" + key, "-" + key)):
            return reason
    return None


def image_size(path: Path) -> tuple[int, int, bool]:
    """(width, height, rotated) as the pipeline decodes the file (JPEG/TIFF EXIF orientation applied)."""
    suffix = path.suffix.lower()
    if suffix in RAW_SUFFIXES:
        import rawpy

        try:
            with rawpy.imread(str(path)) as raw:
                return int(raw.sizes.width), int(raw.sizes.height), False
        except (rawpy.LibRawError, OSError, ValueError) as exc:
            raise InitError(f"{path}: not a readable RAW file ({one_line(exc)})") from None
    try:
        from PIL import Image
    except ImportError:  # pillow is optional: decode the whole file with OpenCV instead
        import cv2

        image = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_COLOR)  # as ingest decodes it
        if image is None:
            raise InitError(f"{path}: not a readable image")
        return int(image.shape[1]), int(image.shape[0]), False
    try:
        with Image.open(path) as im:
            width, height = im.size
            orientation = im.getexif().get(0x0112, 1) if suffix in (".jpg", ".jpeg", ".tif", ".tiff") else 1
    except (OSError, SyntaxError, ValueError) as exc:
        raise InitError(f"{path}: not a readable image ({one_line(exc)})") from None
    if orientation in (5, 6, 7, 8):
        return int(height), int(width), True
    return int(width), int(height), False


def exif_focal_prior(path: Path, width: int, height: int, sensor_width_mm: float | None) -> str | None:
    """A one-line focal-length prior in pixels from EXIF (FocalLength with FocalLengthIn35mmFilm,
    the focal-plane resolution, or `sensor_width_mm`), or None when the file says nothing."""
    if path.suffix.lower() in RAW_SUFFIXES:
        return None
    try:
        from PIL import Image

        with Image.open(path) as im:
            exif = im.getexif()
            sub = exif.get_ifd(0x8769)
    except (ImportError, OSError, SyntaxError, ValueError):
        return None

    def real(tag):
        value = sub.get(tag, exif.get(tag))
        try:
            value = float(value)
        except (TypeError, ValueError, ZeroDivisionError):
            return None
        return value if math.isfinite(value) and value > 0 else None

    focal, focal35 = real(0x920A), real(0xA405)
    if focal is None and focal35 is None:
        return None
    parts, estimates = [], []
    if focal is not None:
        parts.append(f"FocalLength {focal:g} mm")
    if focal35 is not None:
        parts.append(f"35 mm equivalent {focal35:g} mm")
        estimates.append((focal35 * math.hypot(width, height) / math.hypot(36.0, 24.0), "from the 35 mm equivalent"))
    xres, unit = real(0xA20E), sub.get(0xA210, 2)
    unit_mm = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}.get(unit)
    if focal is not None and sensor_width_mm:
        estimates.append((focal * width / sensor_width_mm, f"from --sensor-width {sensor_width_mm:g} mm"))
    elif focal is not None and xres and unit_mm:
        sensor = width / xres * unit_mm
        estimates.append((focal * width / sensor, f"from the focal-plane resolution: sensor {sensor:.2f} mm wide"))
    if not estimates:
        return ", ".join(parts) + " (no 35 mm equivalent or sensor width: give --sensor-width MM for a prior in px)"
    return ", ".join(parts) + " → fx ≈ " + " or ".join(f"{e:.0f} px ({how})" for e, how in estimates)


# ---------------------------------------------------------------------------------------------
# Finding cameras and shots


@dataclass
class Scan:
    rule: str
    cameras: dict[str, list[ImageFile]]
    notes: list[str] = field(default_factory=list)
    questions: list[str] = field(default_factory=list)
    renamed: dict[str, str] = field(default_factory=dict)
    views: bool = False
    """One camera per photo of a flat folder (a multi-view set)."""


def _camera_id(name: str, scan: Scan) -> str:
    cam = name if ID_PATTERN.match(name) and len(name) <= 64 else to_id(name)
    if cam != name:
        scan.renamed[name] = cam
    return cam


def scan_folder(folder: Path, excluded: set[Path], option: str, known: list[str] | None = None,
                views: bool = False) -> Scan:
    """Cameras and their images in `folder`: one sub-folder per camera, else a leading camera token
    in the file names, else, for a flat folder, one camera (`cam0`, or the only camera of `known`)
    or, with `views`, one camera per photo (a multi-view set shot under one lighting)."""
    entries = sorted(folder.iterdir(), key=lambda p: natural_key(p.name))
    subdirs = [d for d in entries if d.is_dir() and not d.name.startswith(".") and d.name not in RESERVED_DIRS
               and d.resolve() not in excluded]
    top = [f for f in entries if is_image(f) and f.resolve() not in excluded]
    others = [f for f in entries if f.is_file() and not is_image(f) and not f.name.startswith(".")
              and f.resolve() not in excluded and f.name != MANIFEST_NAME]
    reserved = [d.name for d in entries if d.is_dir() and d.name in RESERVED_DIRS and d.name != WORK_DIR_NAME]
    camera_dirs = [(d, sorted((f for f in d.iterdir() if is_image(f) and f.resolve() not in excluded),
                              key=lambda p: natural_key(p.name))) for d in subdirs]
    camera_dirs = [(d, files) for d, files in camera_dirs if files]
    scan = Scan(rule="", cameras={})
    if reserved:
        scan.notes.append(f"not shots: the {', '.join(f'{r}/' for r in reserved)} sub-folder(s) of {folder}")
    if others:
        scan.notes.append(f"ignored {len(others)} non-image file(s) in {folder}: "
                          f"{listing([o.name for o in others], 4)}")
    left_out: list[tuple[Path, str]] = []

    def keep(path: Path) -> bool:
        reason = not_shot_reason(path)
        if reason:
            left_out.append((path, reason))
        return reason is None

    if camera_dirs:
        scan.rule = f"sub-folders ({option}/CAM/*: one folder per camera)"
        for d, files in camera_dirs:
            cam = _camera_id(d.name, scan)
            if cam in scan.cameras:
                raise InitError(f"{d}: camera id {cam!r} is used by two sub-folders; rename one")
            images = []
            for f in files:
                if not keep(f):
                    continue
                token = f.stem
                m = CAMERA_TOKEN.match(token)
                if m and m.group("cam").lower() == d.name.lower() and m.group("rest"):
                    token = m.group("rest")
                images.append(ImageFile(path=f, camera=cam, token=token))
            if images:
                scan.cameras[cam] = images
        if top:
            scan.questions.append(f"{len(top)} image(s) at the top of {folder} are in no camera sub-folder and were "
                                  f"left out ({listing([t.name for t in top], 3)}): move them into a camera's folder")
        used = {c for c, _ in camera_dirs}
        deeper = [d.name for d in subdirs if d not in used and any(is_image(p) for p in d.rglob("*"))]
        if deeper:
            scan.questions.append(f"sub-folder(s) {listing(deeper, 4)} of {folder} hold images only in deeper folders "
                                  "and were left out")
    elif top:
        top = [f for f in top if keep(f)]
        matches = [CAMERA_TOKEN.match(f.stem) for f in top]
        with_token = [f for f, m in zip(top, matches) if m]
        without = [f for f, m in zip(top, matches) if not m]
        if with_token and without:
            raise InitError(f"{folder}: {len(with_token)} image(s) start with a camera token "
                            f"(e.g. {with_token[0].name}) and {len(without)} do not (e.g. {without[0].name}); "
                            "put each camera's images in a sub-folder named after it")
        if with_token:
            scan.rule = f"file names ({option}/CAM_PATTERN.ext: a leading camera token such as cam03_ or C03-)"
            for f, m in zip(top, matches):
                cam = _camera_id(m.group("cam"), scan)
                scan.cameras.setdefault(cam, []).append(ImageFile(path=f, camera=cam, token=m.group("rest")))
        elif top and views:
            scan.rule = ("a flat folder of photos and no lights (a multi-view set: one camera per photo, "
                         "one lighting 'photo')")
            for f in top:
                cam = _camera_id(f.stem, scan)
                if cam in scan.cameras:
                    raise InitError(f"{folder}: two photos give camera id {cam!r} ({f.name}); rename one")
                scan.cameras[cam] = [ImageFile(path=f, camera=cam, token="photo")]
            scan.views = True
        elif top:
            cam = known[0] if known and len(known) == 1 else "cam0"
            if known and len(known) > 1:
                raise InitError(f"{option} {folder}: the file names carry no camera token and there are "
                                f"{len(known)} cameras; use one sub-folder per camera ({option}/CAM/*)")
            scan.rule = "a flat folder (no camera token in the file names: one camera)"
            scan.cameras[cam] = [ImageFile(path=f, camera=cam, token=f.stem) for f in top]
    for path, reason in left_out:
        scan.questions.append(f"{path.name} in {path.parent} looks like {reason} and is not a shot")
    return scan


# ---------------------------------------------------------------------------------------------
# Placing files inside the capture


class Placer:
    """Paths relative to the capture; files from outside it are hard-linked (or copied) in."""

    def __init__(self, capture: Path, force: bool):
        self.capture = capture
        self.real = capture.resolve()
        self.force = force
        self.todo: list[tuple[Path, Path]] = []
        self.linked = Counter()
        self.copied = Counter()
        self.kept = Counter()

    def inside(self, path: Path) -> bool:
        return path.resolve().is_relative_to(self.real)

    def rel(self, src: Path, folder: Path, dest: str) -> str:
        """The capture-relative path of `src` (a file under `folder`), placing it at DEST/REL_IN_FOLDER
        when `folder` lies outside the capture."""
        if self.inside(src):
            return src.resolve().relative_to(self.real).as_posix()
        rel = (Path(dest) / src.relative_to(folder)).as_posix()
        self.todo.append((src, self.capture / rel))
        return rel

    def check_conflicts(self) -> None:
        for src, dst in self.todo:
            if dst.exists() and not self.force and not _same_file(src, dst):
                raise InitError(f"{dst} exists and differs from {src}; remove it, choose another --out, or use --force")

    def run(self, group_of) -> None:
        for src, dst in self.todo:
            group = group_of(dst)
            if dst.exists():
                if _same_file(src, dst):
                    self.kept[group] += 1
                    continue
                dst.unlink()
            dst.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(src, dst)
                self.linked[group] += 1
            except OSError:
                shutil.copy2(src, dst)
                self.copied[group] += 1

    def describe(self, group: str) -> str:
        parts = []
        if self.linked[group]:
            parts.append(f"{self.linked[group]} hard-linked")
        if self.copied[group]:
            parts.append(f"{self.copied[group]} copied (hard links failed: another file system?)")
        if self.kept[group]:
            parts.append(f"{self.kept[group]} already there")
        return ", ".join(parts)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b) or filecmp.cmp(a, b, shallow=False)
    except OSError:
        return False


# ---------------------------------------------------------------------------------------------
# Matching imported records to cameras


def match_camera(name: str, cameras: dict) -> str | None:
    """The camera an image name refers to: its stem, a folder of its path, or its stem's leading camera token."""
    parts = [p for p in name.replace("\\", "/").split("/") if p not in ("", ".")]
    if not parts:
        return None
    stem = Path(parts[-1]).stem if Path(parts[-1]).suffix.lower() in IMAGE_SUFFIXES | RAW_SUFFIXES else parts[-1]
    candidates = [*parts[:1], stem, *parts[1:-1]] if len(parts) > 1 else [stem]
    token = CAMERA_TOKEN.match(stem)
    if token:
        candidates.append(token.group("cam"))
    for c in candidates:
        if c in cameras:
            return c
    return None


def _close(a, b) -> bool:
    a, b = list(a), list(b)
    n = max(len(a), len(b))
    a, b = a + [0.0] * (n - len(a)), b + [0.0] * (n - len(b))
    return all(abs(x - y) <= TOLERANCE * max(1.0, abs(x), abs(y)) for x, y in zip(a, b))


def _intrinsics_close(a: dict, b: dict) -> bool:
    return _close([a["fx"], a["fy"], a["cx"], a["cy"]], [b["fx"], b["fy"], b["cx"], b["cy"]]) and \
        _close(a["distortion"], b["distortion"])


def _pose_values(R, t) -> list[float]:
    return [v for row in R for v in row] + list(t)


# ---------------------------------------------------------------------------------------------
# The command


def init_capture(opts: InitOptions) -> InitResult:
    """Read IMAGES_DIR and the imports, write CAPTURE/capture.yaml, and return what to print."""
    return _Init(opts).run()


class _Init:
    """One `pipeline init`: each step reads one input and notes what to tell the user."""

    def __init__(self, opts: InitOptions):
        self.opts = opts
        self.images_dir = images_dir = Path(opts.images_dir)
        if not images_dir.is_dir():
            raise InitError(f"{images_dir}: {'not a folder' if images_dir.exists() else 'folder not found'}")
        self.capture = capture = Path(opts.out) if opts.out is not None else (
            images_dir.parent if images_dir.resolve().name == "images" else images_dir)
        self.manifest_path = capture / MANIFEST_NAME
        if self.manifest_path.exists() and not opts.force:
            raise InitError(f"{self.manifest_path} exists; use --force to overwrite it")
        if capture.exists() and not capture.is_dir():
            raise InitError(f"--out {capture}: not a folder")
        self.length_unit = opts.length_unit or "m"
        if self.length_unit not in ("m", "cm", "mm"):
            raise InitError(f"--length-unit {self.length_unit!r}: use m, cm or mm")
        if opts.light_axes is not None and opts.light_axes not in LIGHT_AXES:
            raise InitError(f"--light-axes {opts.light_axes!r}: use opencv (x right, y down, z forward) or opengl "
                            "(x right, y up, z towards the viewer)")
        self.sensor_width = None
        if opts.sensor_width is not None:
            try:
                self.sensor_width = float(opts.sensor_width)
            except ValueError:
                self.sensor_width = -1.0
            if not (math.isfinite(self.sensor_width) and self.sensor_width > 0):
                raise InitError(f"--sensor-width {opts.sensor_width!r}: give the sensor width in mm, e.g. 36")
        if opts.mask is not None and opts.masks is not None:
            raise InitError("--mask and --masks cannot be combined; use --masks DIR (DIR/CAM.png) for several cameras")
        if opts.light_intensities is not None and opts.lights is None:
            raise InitError("--light-intensities needs --lights (the light directions)")
        if opts.patterns is not None and opts.lights is None:
            raise InitError("--patterns needs --lights: pattern weights name light ids")
        if opts.calibration is not None and opts.board is None:
            raise InitError("--calibration needs --board (the ChArUco board's spec, "
                            "e.g. --board charuco:7x5:0.08:0.056:DICT_4X4_50)")
        self.board = parse_board(opts.board) if opts.board is not None else None
        for option, path, is_dir in (("--colmap", opts.colmap, True), ("--transforms", opts.transforms, False),
                                     ("--lights", opts.lights, False),
                                     ("--light-intensities", opts.light_intensities, False),
                                     ("--patterns", opts.patterns, False), ("--calibration", opts.calibration, True),
                                     ("--mask", opts.mask, False), ("--masks", opts.masks, True),
                                     ("--ground-truth", opts.ground_truth, True)):
            if path is not None and not (Path(path).is_dir() if is_dir else Path(path).is_file()):
                raise InitError(f"{option} {path}: {'folder' if is_dir else 'file'} not found")
        self.result = InitResult(capture_dir=capture, manifest={})
        self.summary, self.checks, self.questions = self.result.summary, self.result.checks, self.result.questions
        self.placer = Placer(capture, opts.force)
        self.lights: dict[str, dict] = {}
        self.table: LightTable | None = None
        self.patterns: dict[str, dict] = {}
        self.kinds: dict[str, str] = {}
        self.unresolved: Counter = Counter()
        self.intrinsics: dict[str, tuple[dict, str]] = {}
        self.extrinsics: dict[str, tuple[dict, str]] = {}
        self.imported: list[str] = []
        self.mask_of: dict[str, str] = {}
        self.calibration: list[dict] = []
        self.cal_dir: Path | None = None
        self.cal_cameras: Counter = Counter()
        self.ground_truth: str | None = None
        self.gt_text = ""
        self.gt_cameras: dict | None = None
        """ground_truth/cameras.json to write, converted from a reference COLMAP model."""
        self.group_line: dict[str, int] = {}

    def run(self) -> InitResult:
        self.find_cameras()
        self.read_lights()
        self.assign_patterns()
        self.import_cameras()
        self.read_masks()
        self.read_calibration()
        self.read_ground_truth()
        data = self.build_manifest()
        self.describe()
        self.write(data)
        self.result.manifest = data
        return self.result

    # -- cameras and shots

    def find_cameras(self) -> None:
        opts = self.opts
        excluded = {Path(p).resolve() for p in (opts.mask, opts.masks, opts.calibration, opts.ground_truth) if p}
        self.scan = scan_folder(self.images_dir, excluded, "IMAGES_DIR",
                                views=opts.lights is None and opts.patterns is None)
        if not self.scan.cameras:
            hint = (f"; its images/ sub-folder has some: pipeline init {self.images_dir / 'images'}"
                    if (self.images_dir / "images").is_dir() else "")
            raise InitError(f"{self.images_dir}: no images (PNG, JPEG, TIFF or RAW/DNG) in it or in its camera "
                            f"sub-folders{hint}")
        self.cameras = self.scan.cameras
        self.cam_ids = list(self.cameras)
        for cam, files in self.cameras.items():
            first = files[0]
            for f in files:
                f.width, f.height, f.rotated = image_size(f.path)
                if (f.width, f.height) != (first.width, first.height):
                    raise InitError(f"camera {cam}: {first.path} is {first.width}x{first.height} but {f.path} is "
                                    f"{f.width}x{f.height}; all images of one camera must share a size")
        self.size = {cam: (files[0].width, files[0].height) for cam, files in self.cameras.items()}
        rotated = [f.path.name for f in self.shots() if f.rotated]
        if rotated:
            self.checks.append(f"{len(rotated)} image(s) carry an EXIF rotation ({listing(rotated, 3)}): sizes are "
                               "as decoded (rotated); calibrate with images in the same orientation")

    def shots(self) -> list[ImageFile]:
        return [f for files in self.cameras.values() for f in files]

    # -- lights

    def read_lights(self) -> None:
        opts = self.opts
        if opts.lights is None:
            return
        most = max(len(v) for v in self.cameras.values())
        self.table = table = read_light_table(Path(opts.lights),
                                              Path(opts.light_intensities) if opts.light_intensities else None,
                                              opts.light_axes or "opencv", id_width=max(2, len(str(most))))
        self.lights = {light["id"]: light for light in table.lights}
        if not table.per_image:
            return
        rows = len(table.lights)
        self.order_note = "in natural file-name order"
        listed = self.images_dir / "filenames.txt"
        if len(self.cameras) == 1 and listed.is_file():
            cam = self.cam_ids[0]
            text = listed.read_text(encoding="utf-8", errors="replace")
            names = [Path(ln.strip()).name for ln in text.splitlines() if ln.strip()]
            by_name = {f.path.name: f for f in self.cameras[cam]}
            if names and sorted(names) == sorted(by_name):
                self.cameras[cam] = [by_name[n] for n in names]
                self.order_note = f"in the order of {listed.name}"
        for cam, files in self.cameras.items():
            if len(files) != rows:
                raise InitError(f"--lights {opts.lights}: {rows} rows but camera {cam} has {len(files)} images; "
                                "a whitespace light table needs one row per image")
        stems = [[f.path.stem for f in files] for files in self.cameras.values()]
        if any(s != stems[0] for s in stems[1:]):
            self.questions.append("the cameras' images do not have the same names in the same order; row k of "
                                  f"{Path(opts.lights).name} was given to each camera's k-th image: check they match")

    # -- patterns

    def assign_patterns(self) -> None:
        if self.table is not None and self.table.per_image:
            for files in self.cameras.values():
                for light, f in zip(self.table.lights, files):
                    f.pattern = f"olat_{light['id']}"
                    self.patterns[f.pattern] = {light["id"]: 1.0}
                    self.kinds[f.pattern] = "olat"
        else:
            for f in self.shots():
                f.pattern, kind, weights = _pattern_for(f.token, self.lights)
                if kind == "olat" and weights is None:
                    self.unresolved[f.pattern] += 1
                self.kinds.setdefault(f.pattern, kind)
                self.patterns.setdefault(f.pattern, weights or {})
        pairs = Counter((f.camera, f.pattern) for f in self.shots())
        repeated = [f"{c}/{p}" for (c, p), n in pairs.items() if n > 1]
        if repeated:
            self.questions.append(f"{len(repeated)} camera/pattern pair(s) have several shots "
                                  f"({listing(repeated, 3)}): is one a duplicate (the same shot as PNG and DNG, say)?")
        if self.opts.patterns is None:
            return
        source = Path(self.opts.patterns)
        for pid, weights in read_pattern_table(source).items():
            for light_id in weights:
                if light_id not in self.lights:
                    raise InitError(f"--patterns {source}: pattern {pid} names light {light_id!r}, which "
                                    f"--lights {Path(self.opts.lights).name} does not list")
            if pid not in self.patterns:
                self.checks.append(f"pattern {pid} from {source.name} has no shots; it is listed anyway")
            self.patterns[pid] = weights
            self.unresolved.pop(pid, None)
            if self.kinds.get(pid, "named") in ("named", "default"):
                self.kinds[pid] = "table"

    # -- imported intrinsics and poses

    def import_cameras(self) -> None:
        opts = self.opts
        if opts.colmap is not None:
            records, description = read_colmap(Path(opts.colmap))
            self.apply("COLMAP", self.by_camera(records, "--colmap", Path(opts.colmap)),
                       f"{description}; cx, cy − 0.5 px (COLMAP pixel centres)")
            unposed = [r.name for r in records if r.R is None]
            if unposed:
                self.checks.append(f"{len(unposed)} image(s) of the COLMAP model have no pose: {listing(unposed, 3)}")
        if opts.transforms is not None:
            records, description = read_transforms(Path(opts.transforms))
            self.apply("transforms.json", self.by_camera(records, "--transforms", Path(opts.transforms)),
                       f"{description}; OpenGL camera-to-world → OpenCV world-to-camera, cx, cy − 0.5 px "
                       "(nerfstudio pixel centres)")
            if "applied_transform" in description:
                self.checks.append("transforms.json has an applied_transform (nerfstudio's change of world axes); "
                                   "the poses stay in the frames' world: give lights in that frame")
        if opts.opencv_calib:
            self.import_opencv()
        sources = {source for _, source in self.extrinsics.values()}
        if len(sources) > 1:
            self.questions.append(f"poses come from {' and '.join(sorted(sources))}: are they in one world frame?")
        if self.table is not None and self.table.per_image:
            # A photometric-stereo light table gives directions in the camera's frame.
            lights_name = Path(opts.lights).name
            if len(self.cameras) == 1 and self.cam_ids[0] not in self.extrinsics:
                cam = self.cam_ids[0]
                identity = {"R": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "t": [0.0, 0.0, 0.0]}
                self.extrinsics[cam] = (identity, "the light table's frame")
                self.questions.append(f"the light directions of {lights_name} are taken in {cam}'s camera frame, so "
                                      f"{cam}'s pose is set to the identity; if they are in a stage frame, import "
                                      f"{cam}'s pose (--opencv-calib {cam}=FILE with R and T)")
            elif len(self.cameras) > 1:
                self.questions.append(f"in which frame are the directions of {lights_name}? they are used as world "
                                      "(stage) frame directions for every camera")

    def import_opencv(self) -> None:
        shared: list[Path] = []
        assigned: dict[str, list[CameraRecord]] = {}
        for item in self.opts.opencv_calib:
            cam, path = None, Path(item)
            if "=" in item and not path.is_file():
                cam, _, rest = item.partition("=")
                path = Path(rest)
                if cam not in self.cameras:
                    raise InitError(f"--opencv-calib {item}: camera {cam!r} has no images in {self.images_dir} "
                                    f"(cameras: {listing(self.cam_ids)})")
            elif path.stem in self.cameras:
                cam = path.stem
            record = read_opencv_calibration(path)
            if cam is not None:
                assigned.setdefault(cam, []).append(record)
                continue
            shared.append(path)
            if len(shared) > 1:
                raise InitError(f"--opencv-calib {item}: several files without a camera; write CAM=FILE for each")
            if record.R is not None and len(self.cameras) > 1:
                raise InitError(f"--opencv-calib {path}: holds a pose (R, T) but would apply to all "
                                f"{len(self.cameras)} cameras; assign it to one with CAM=FILE")
            for c in self.cam_ids:
                assigned.setdefault(c, []).append(record)
        self.apply("OpenCV files", assigned, f"{len(self.opts.opencv_calib)} OpenCV file(s)"
                   + (f"; {shared[0].name} applies to every camera" if shared else ""))
        if any(r.R is not None for recs in assigned.values() for r in recs):
            self.checks.append("R, T of the OpenCV files are read as world-to-camera (X_cam = R·X_world + T), "
                               "OpenCV axes")

    def by_camera(self, records: list[CameraRecord], option: str, source: Path) -> dict[str, list[CameraRecord]]:
        targets: dict[str, list[CameraRecord]] = {}
        for r in records:
            cam = match_camera(r.name, self.cameras)
            if cam is None:
                raise InitError(f"{option} {source}: image {r.name!r} matches no camera in {self.images_dir} "
                                f"(cameras: {listing(self.cam_ids)})")
            targets.setdefault(cam, []).append(r)
        return targets

    def apply(self, label: str, targets: dict[str, list[CameraRecord]], source: str) -> None:
        """Take intrinsics and poses from one source; later sources win, and disagreements become questions."""
        n_intr = n_pose = 0
        for cam, recs in targets.items():
            w, h = self.size[cam]
            for r in recs:
                if r.width is not None and r.height is not None and (r.width, r.height) != (w, h):
                    raise InitError(f"{label}: {r.name} is {r.width}x{r.height} but camera {cam}'s images are "
                                    f"{w}x{h}")
            first = recs[0]
            if any(not _intrinsics_close(first.intrinsics, r.intrinsics) for r in recs[1:]):
                self.questions.append(f"{cam}: {label} gives {len(recs)} images with different intrinsics; "
                                      f"used {first.name}'s")
            if cam in self.intrinsics and not _intrinsics_close(self.intrinsics[cam][0], first.intrinsics):
                old, old_source = self.intrinsics[cam]
                self.questions.append(f"{cam}: intrinsics from {old_source} and {label} differ (fx {old['fx']:.6g} "
                                      f"vs {first.intrinsics['fx']:.6g}); used {label}'s (later imports win)")
            self.intrinsics[cam] = (first.intrinsics, label)
            n_intr += 1
            posed = [r for r in recs if r.R is not None]
            if not posed:
                continue
            if any(not _close(_pose_values(posed[0].R, posed[0].t), _pose_values(r.R, r.t)) for r in posed[1:]):
                self.questions.append(f"{cam}: {label} gives {len(posed)} images with different poses; "
                                      f"used {posed[0].name}'s")
            pose = {"R": posed[0].R, "t": posed[0].t}
            if cam in self.extrinsics and not _close(_pose_values(**self.extrinsics[cam][0]), _pose_values(**pose)):
                self.questions.append(f"{cam}: poses from {self.extrinsics[cam][1]} and {label} differ; used "
                                      f"{label}'s (later imports win)")
            self.extrinsics[cam] = (pose, label)
            n_pose += 1
        models = Counter(recs[0].detail for recs in targets.values())
        model_text = ", ".join(f"{m} ×{n}" for m, n in models.items() if m)
        self.imported.append(f"{label}: intrinsics of {n_intr}, poses of {n_pose} camera(s)"
                             + (f" ({model_text})" if model_text else "") + f" from {source}")

    # -- masks, board photos, ground truth

    def read_masks(self) -> None:
        opts = self.opts
        if opts.mask is not None:
            if len(self.cameras) != 1:
                raise InitError(f"--mask {opts.mask}: there are {len(self.cameras)} cameras; use --masks DIR with "
                                "one DIR/CAM.png per camera")
            cam, mask_file = self.cam_ids[0], Path(opts.mask)
            _check_mask_size(mask_file, self.size[cam], cam)
            self.mask_of[cam] = self.placer.rel(mask_file, mask_file.parent, "masks")
        elif opts.masks is not None:
            folder = Path(opts.masks)
            files = {f.stem: f for f in sorted(folder.iterdir()) if is_image(f)}
            for cam in self.cam_ids:
                if cam in files:
                    _check_mask_size(files[cam], self.size[cam], cam)
                    self.mask_of[cam] = self.placer.rel(files[cam], folder, "masks")
            missing = [c for c in self.cam_ids if c not in self.mask_of]
            extra = [s for s in files if s not in self.cameras]
            if missing:
                self.checks.append(f"no mask in {folder} for {listing(missing)}: ingest estimates them on a dark stage")
            if extra:
                self.questions.append(f"mask(s) {listing(extra, 4)} in {folder} match no camera and were left out")
        elif not any("foreground mask" in q for q in self.scan.questions):
            self.checks.append("no masks given: ingest estimates them where the background is a dark stage")

    def read_calibration(self) -> None:
        cal_dir = Path(self.opts.calibration) if self.opts.calibration is not None else None
        if cal_dir is None:
            for candidate in (self.images_dir / "calibration", self.capture / "calibration"):
                if candidate.is_dir() and any(is_image(p) for p in candidate.rglob("*")):
                    if self.board is None:
                        self.questions.append(f"found board photos in {candidate} but no --board: they are not "
                                              "listed; rerun with --board charuco:SXxSY:SQUARE:MARKER:DICT to "
                                              "calibrate from them")
                    else:
                        cal_dir = candidate
                        self.checks.append(f"board photos: found {cal_dir} (no --calibration given) and listed them")
                    break
        if cal_dir is not None:
            self.cal_dir = cal_dir
            scan = scan_folder(cal_dir, set(), "--calibration", known=self.cam_ids)
            if not scan.cameras:
                raise InitError(f"--calibration {cal_dir}: no images in it or in its camera sub-folders")
            for cam, files in scan.cameras.items():
                if cam not in self.cameras:
                    self.questions.append(f"board photos of {cam} in {cal_dir} were left out: {cam} has no shots")
                    continue
                for f in files:
                    w, h, _ = image_size(f.path)
                    if (w, h) != self.size[cam]:
                        raise InitError(f"--calibration: {f.path} is {w}x{h} but camera {cam}'s shots are "
                                        f"{self.size[cam][0]}x{self.size[cam][1]}")
                    self.calibration.append({"file": self.placer.rel(f.path, cal_dir, "calibration"), "camera": cam})
                    self.cal_cameras[cam] += 1
        if self.board is not None and not self.calibration:
            self.checks.append("a --board is given but no board photos: give --calibration DIR")

    def read_ground_truth(self) -> None:
        if self.opts.ground_truth is None:
            return
        gt = Path(self.opts.ground_truth)
        if self.placer.inside(gt):
            self.ground_truth = gt.resolve().relative_to(self.placer.real).as_posix()
        else:
            self.ground_truth = "ground_truth"
            for f in sorted(gt.rglob("*")):
                if f.is_file() and not any(p.startswith(".") for p in f.relative_to(gt).parts):
                    self.placer.rel(f, gt, "ground_truth")
        found = [n for n in ("cameras.json", "reference.yaml", "mesh.ply", "scene.json") if (gt / n).is_file()]
        if "cameras.json" not in found and has_colmap_model(gt):
            self.gt_cameras = self.reference_cameras(gt)
            found.append(f"cameras.json from its COLMAP model ({len(self.gt_cameras)} cameras)")
        views = sorted(d.name for d in (gt / "views").iterdir() if d.is_dir()) if (gt / "views").is_dir() else []
        if not found and not views:
            self.questions.append(f"--ground-truth {gt} has none of views/CAM/, cameras.json, reference.yaml, "
                                  "mesh.ply: is it in the documented reference layout?")
        stray = [v for v in views if v not in self.cameras]
        if stray:
            self.questions.append(f"ground-truth views {listing(stray, 4)} match no camera")
        self.gt_text = ", ".join(found + ([f"views of {len(views)} camera(s)"] if views else []))

    def reference_cameras(self, gt: Path) -> dict:
        """The reference poses of a COLMAP model in the ground-truth folder, as cameras.json holds
        them (OpenCV conventions, world-to-camera R, t, and the centre)."""
        records, _ = read_colmap(gt)
        out = {}
        for record in records:
            cam = match_camera(record.name, self.cameras)
            if cam is None or record.R is None:
                continue
            R, t = np.array(record.R), np.array(record.t)
            out[cam] = {"id": cam, "width": record.width, "height": record.height, **record.intrinsics,
                        "R": R.tolist(), "t": t.tolist(), "center": (-R.T @ t).tolist()}
        if not out:
            raise InitError(f"--ground-truth {gt}: its COLMAP model has no posed image of a camera found in the "
                            f"images ({listing(self.cam_ids, 4)})")
        return out

    # -- the manifest

    def build_manifest(self) -> dict:
        self.test_cameras = _split_ids(self.opts.test_cameras, self.cameras, "--test-cameras", "camera")
        self.test_patterns = _split_ids(self.opts.test_patterns, self.patterns, "--test-patterns", "pattern")
        if self.test_cameras and set(self.test_cameras) >= set(self.cam_ids):
            raise InitError("--test-cameras: every camera would be a test camera; leave at least one for training")
        self.name = self.opts.name or self.capture.resolve().name or "capture"
        cameras = []
        for cam in self.cam_ids:
            w, h = self.size[cam]
            entry: dict = {"id": cam, "width": w, "height": h}
            if cam in self.intrinsics:
                entry["intrinsics"] = self.intrinsics[cam][0]
            if cam in self.extrinsics:
                entry["extrinsics"] = self.extrinsics[cam][0]
            if cam in self.mask_of:
                entry["mask"] = self.mask_of[cam]
            if self.scan.views and cam not in self.intrinsics and len(set(self.size.values())) == 1:
                entry["intrinsics_group"] = "lens"  # one camera moved around: one lens to estimate
            cameras.append(entry)
        data: dict = {"schema_version": SCHEMA_VERSION, "name": self.name, "length_unit": self.length_unit,
                      "cameras": cameras}
        if self.lights:
            data["lights"] = list(self.lights.values())
        data["patterns"] = [{"id": pid, "weights": w} for pid, w in self.patterns.items()]
        if self.board is not None:
            data["board"] = self.board
        if self.calibration:
            data["calibration"] = self.calibration
        data["shots"] = [{"file": self.placer.rel(f.path, self.images_dir, "images"), "camera": f.camera,
                          "pattern": f.pattern} for f in self.shots()]
        split = {k: v for k, v in (("test_cameras", self.test_cameras), ("test_patterns", self.test_patterns)) if v}
        if split:
            data["split"] = split
        if self.ground_truth:
            data["ground_truth"] = self.ground_truth
        try:
            Manifest.model_validate(data)
        except ValidationError as exc:
            err = exc.errors(include_url=False)[0]
            raise InitError(f"the manifest init would write is invalid at {'.'.join(map(str, err['loc']))}: "
                            f"{err['msg']}") from None
        return data

    # -- what to tell the user

    def describe(self) -> None:
        """The summary, checks and questions (before anything is written)."""
        opts, summary, checks, questions = self.opts, self.summary, self.checks, self.questions
        shots = self.shots()
        summary.append(f"wrote {self.manifest_path} (name {self.name!r}, length unit {self.length_unit})")
        self.in_place = self.placer.inside(self.images_dir)
        summary.append(f"images: in place ({self.images_dir} is inside the capture)" if self.in_place else "")
        summary.append(f"cameras: {len(self.cameras)} from {self.scan.rule}: {listing(self.cam_ids)}")
        if self.scan.renamed:
            renamed = ", ".join(f"{a!r} → {b}" for a, b in self.scan.renamed.items())
            summary.append(f"camera ids made valid: {renamed}")
        sizes = Counter(self.size.values())
        summary.append("sizes: " + "; ".join(f"{w}x{h} ({n} camera{'s' if n > 1 else ''})"
                                             for (w, h), n in sizes.items()))
        formats = Counter(f.path.suffix.lower().lstrip(".") for f in shots)
        summary.append(f"shots: {len(shots)} ({', '.join(f'{k} {v}' for k, v in formats.items())})")
        table = self.table
        if table is not None:
            axes = opts.light_axes or "opencv"
            kinds = ", ".join(f"{n} {k}" for k, n in table.kinds.items())
            summary.append(f"lights: {len(self.lights)} ({kinds}) from {table.source}, {axes} axes"
                           + (" → OpenCV (x, −y, −z)" if axes == "opengl" else "")
                           + (f", intensities from {opts.light_intensities}" if opts.light_intensities else ""))
            if table.per_image:
                first = self.cameras[self.cam_ids[0]]
                summary.append(f"light table rows matched to images {self.order_note}: row 1 → {first[0].path.name}, "
                               f"row {len(first)} → {first[-1].path.name}")
            else:
                checks.append(f"lights of {Path(opts.lights).name} are read in the world (stage) frame, {axes} axes, "
                              f"{self.length_unit}")
            if not table.intensity_given:
                checks.append("light intensities not given: every light is [1, 1, 1]")
            if table.per_image and opts.light_axes is None:
                questions.append(f"which axes does {Path(opts.lights).name} use? read as opencv (x right, y down, "
                                 "z forward); photometric-stereo sets such as DiLiGenT use opengl (x right, y up, "
                                 "z towards the viewer): rerun with --light-axes opengl, or --light-axes opencv to "
                                 "confirm")
        else:
            summary.append("lights: none (no --lights)")
            checks.append("no lights: nerf and render are skipped (they need the light-stage labels); give --lights")
        kind_count = Counter(self.kinds.get(p, "named") for p in self.patterns)
        labels = {"olat": "OLAT", "all": "all lights", "table": "from --patterns", "named": "named",
                  "default": "unnamed"}
        summary.append(f"patterns: {len(self.patterns)} ("
                       + ", ".join(f"{kind_count[k]} {label}" for k, label in labels.items() if kind_count[k]) + ")")
        summary.extend(f"imported {line}" for line in self.imported)
        if self.board is not None:
            b = self.board
            self.group_line["calibration"] = len(summary)
            summary.append(f"board: charuco {b['squares_x']}x{b['squares_y']}, square {b['square_size']:g}, marker "
                           f"{b['marker_size']:g} {self.length_unit}, {b['dictionary']}; {len(self.calibration)} "
                           f"board photo(s) of {len(self.cal_cameras)} camera(s)"
                           + (f" from {self.cal_dir}" if self.cal_dir else ""))
        if self.mask_of:
            self.group_line["masks"] = len(summary)
            shown = ", ".join(f"{c} {m}" for c, m in list(self.mask_of.items())[:3])
            more = ", …" if len(self.mask_of) > 3 else ""
            summary.append(f"masks: {len(self.mask_of)} camera(s): {shown}{more}")
        if self.ground_truth:
            self.group_line["ground_truth"] = len(summary)
            summary.append(f"ground truth: {self.ground_truth}/ ({self.gt_text or 'empty'})")
        if self.test_cameras or self.test_patterns:
            summary.append(f"split: test cameras {listing(self.test_cameras) or 'none'}; test patterns "
                           f"{listing(self.test_patterns) or 'none'}")
        else:
            checks.append("no test split: every shot trains and evaluation has no held-out views "
                          "(--test-cameras, --test-patterns)")
        summary.extend(self.scan.notes)
        self.describe_exif()
        questions.extend(self.scan.questions)
        if opts.length_unit is None:
            checks.append("length unit m (light positions, board sizes, poses): --length-unit cm|mm if not")
        self.describe_cameras()
        self.describe_patterns()

    def describe_exif(self) -> None:
        priors = []
        for cam in self.cam_ids:
            if cam in self.intrinsics:
                continue
            for f in self.cameras[cam][:20]:  # the first image that has EXIF
                prior = exif_focal_prior(f.path, *self.size[cam], self.sensor_width)
                if prior:
                    priors.append(f"{cam}: {prior}")
                    break
        self.summary.extend(f"exif: {p} (a prior for calibration; not written)" for p in priors[:4])
        if len(priors) > 4:
            self.summary.append(f"exif: … and {len(priors) - 4} more camera(s)")

    def describe_cameras(self) -> None:
        no_intr = [c for c in self.cam_ids if c not in self.intrinsics]
        no_pose = [c for c in self.cam_ids if c not in self.extrinsics]
        by_board = [c for c in no_intr if self.cal_cameras[c]]
        rest = [c for c in no_intr if not self.cal_cameras[c]]
        if by_board:
            self.checks.append(f"calibrate estimates the intrinsics of {listing(by_board)} from the board photos")
        if rest and len(self.cameras) == 1:
            self.questions.append(f"{rest[0]} has no intrinsics and one camera cannot self-calibrate: sfm guesses "
                                  "a focal length (enough for distant lights); for point lights give them "
                                  "(--opencv-calib FILE, or --board with --calibration DIR)")
        elif rest:
            self.checks.append(f"calibration needed: no intrinsics and no board photos for {listing(rest)}; sfm "
                               "self-calibrates them (for a calibrated rig give --board and --calibration, or "
                               "import --colmap/--transforms/--opencv-calib)")
        if no_pose and len(no_pose) < len(self.cam_ids):
            self.checks.append(f"no pose for {listing(no_pose)}: sfm registers them in the frame of the given poses")
        elif no_pose and len(self.cam_ids) > 1:
            self.checks.append("no camera poses given: sfm estimates them (a normalised frame unless board photos "
                               "at known stage poses tie it to the stage where the lights are)")

    def describe_patterns(self) -> None:
        kinds, lights = self.kinds, self.lights
        alls = [p for p, k in kinds.items() if k == "all"]
        if alls and lights:
            self.checks.append(f"pattern(s) {listing(alls, 3)} set to every light ({len(lights)}) at weight 1")
        if self.unresolved and lights:
            self.questions.append(f"OLAT pattern(s) {listing(self.unresolved, 4)} name no light of "
                                  f"{Path(self.opts.lights).name}; left without weights")
        elif self.unresolved:
            self.questions.append(f"{len(self.unresolved)} OLAT pattern(s) ({listing(self.unresolved, 4)}) have no "
                                  "light yet: give --lights FILE (light positions or directions)")
        elif alls and not lights:
            self.questions.append(f"pattern(s) {listing(alls, 3)} mean every light, but there are none yet: give "
                                  "--lights FILE")
        shots_of = Counter(f.pattern for f in self.shots())
        empty = [p for p, k in kinds.items() if k == "named" and not self.patterns.get(p)]
        if empty:
            self.questions.append(f"pattern(s) {listing(empty, 5)} ({sum(shots_of[p] for p in empty)} shots): which "
                                  "lights at what weights? give --patterns FILE (pattern,light,weight or "
                                  "pattern,light,r,g,b)")
        if kinds.get("default") == "default" and not self.patterns.get("default"):
            self.questions.append(f"{shots_of['default']} file name(s) carry no light pattern, so those shots have "
                                  "pattern 'default': which lights are on? give --patterns FILE with "
                                  "default,LIGHT,WEIGHT rows")

    # -- writing

    def write(self, data: dict) -> None:
        """Place the files from outside the capture, write capture.yaml and load it back."""
        placer, capture = self.placer, self.capture
        placer.check_conflicts()
        capture.mkdir(parents=True, exist_ok=True)
        previous = self.manifest_path.read_bytes() if self.manifest_path.exists() else None
        placer.run(lambda dst: dst.relative_to(capture).parts[0])
        if not self.in_place:
            self.summary[1] = (f"images: {len(self.shots())} file(s) from {self.images_dir} into "
                               f"{capture / 'images'} (sub-folders kept): {placer.describe('images')}")
        for group, index in self.group_line.items():
            text = placer.describe(group)
            if text:
                self.summary[index] += f"; {text} ({capture / group})"
        if self.gt_cameras is not None:
            target = capture / self.ground_truth / "cameras.json"
            if not target.exists():
                atomic_write_text(target, json.dumps(self.gt_cameras, indent=1) + "\n")
        atomic_write_text(self.manifest_path, yaml.safe_dump(data, sort_keys=False, allow_unicode=True, width=120))
        try:
            load_manifest(capture)
        except Exception:
            if previous is None:
                self.manifest_path.unlink(missing_ok=True)
            else:
                self.manifest_path.write_bytes(previous)
            raise


def _pattern_for(token: str | None, lights: dict) -> tuple[str, str, dict | None]:
    """(pattern id, kind, weights or None) for a file name's pattern token."""
    if token is None or not token.strip():
        return "default", "default", None
    text = token.strip()
    if re.sub(r"[\s-]+", "_", text.lower()) in ALL_TOKENS:
        return to_id(text), "all", ({light_id: 1.0 for light_id in lights} if lights else None)
    ref = None
    m = OLAT_PREFIX.match(text)
    if m:
        ref = m.group("ref")
    elif LIGHT_NUMBER.match(text):
        ref = text
    elif text.isdigit() and lights:
        ref = text
        if _light_by_number(int(text), lights) is None:
            return to_id(text), "named", None
    if ref is None:
        return to_id(text), "named", None
    light = ref if ref in lights else None
    if light is None:
        num = LIGHT_NUMBER.match(ref) or (re.fullmatch(r"(?P<num>\d+)", ref))
        if num:
            light = _light_by_number(int(num.group("num")), lights)
    if light is None:
        return to_id(f"olat_{ref}"), "olat", None
    return to_id(f"olat_{light}"), "olat", {light: 1.0}


def _light_by_number(n: int, lights: dict) -> str | None:
    """The one light whose id is a number, or L/light and a number, equal to `n`."""
    found = []
    for light_id in lights:
        m = LIGHT_NUMBER.match(light_id) or re.fullmatch(r"(?P<num>\d+)", light_id)
        if m and int(m.group("num")) == n:
            found.append(light_id)
    return found[0] if len(found) == 1 else None


def _check_mask_size(path: Path, size: tuple[int, int], cam: str) -> None:
    w, h, _ = image_size(path)
    if (w, h) != size:
        raise InitError(f"mask {path} is {w}x{h} but camera {cam}'s images are {size[0]}x{size[1]}")


def _split_ids(values: tuple[str, ...], known: dict, option: str, what: str) -> list[str]:
    out = []
    for value in values:
        for item in (v.strip() for v in value.split(",")):
            if not item:
                continue
            if item not in known:
                raise InitError(f"{option}: unknown {what} {item!r} (known: {listing(known, 8)})")
            if item not in out:
                out.append(item)
    return out
