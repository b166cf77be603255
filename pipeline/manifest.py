"""The capture manifest `capture.yaml`: schema, validation and the `Capture` view stages read.

Validation happens in three passes, each failing with one line that names the field:
1. YAML syntax (duplicate keys are errors, not silently dropped);
2. the schema (pydantic models below; `schema_version` is checked first so that a manifest
   from a newer pipeline gets a clear message rather than a cascade of field errors);
3. cross-references (ids exist and are unique) and files (every path stays inside the capture
   directory, links included, and exists).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path, PurePosixPath
from typing import Annotated, Any, Literal, Union, get_args

import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    NonNegativeFloat,
    PositiveFloat,
    PositiveInt,
    StringConstraints,
    ValidationError,
    model_validator,
)

from .errors import ManifestError

MANIFEST_NAME = "capture.yaml"
SCHEMA_VERSION = 1
SUPPORTED_SCHEMA_VERSIONS = (1,)
WORK_DIR_NAME = ".pipeline"

# ArUco dictionaries OpenCV knows, by the names of its cv2.aruco.DICT_* constants.
ARUCO_DICTIONARIES = tuple(
    [f"DICT_{n}X{n}_{k}" for n in (4, 5, 6, 7) for k in (50, 100, 250, 1000)]
    + ["DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_16h5", "DICT_APRILTAG_25h9", "DICT_APRILTAG_36h10",
       "DICT_APRILTAG_36h11", "DICT_ARUCO_MIP_36h12"]
)


def _check_relative_path(value: str) -> str:
    """Lexical path rules; whether the path really stays inside the capture is checked on disk."""
    if not value:
        raise ValueError("path is empty")
    if "\\" in value:
        raise ValueError(f"path {value!r} uses backslashes; write it with '/'")
    path = PurePosixPath(value)
    if path.is_absolute() or (len(value) > 1 and value[1] == ":"):
        raise ValueError(f"path {value!r} is absolute; give it relative to the capture directory")
    if ".." in path.parts:
        raise ValueError(f"path {value!r} contains '..'; every file must lie inside the capture directory")
    if path.parts and path.parts[0] == WORK_DIR_NAME:
        raise ValueError(f"path {value!r} points into the pipeline's work directory")
    return path.as_posix()


Id = Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.:-]*$", max_length=64)]
RelPath = Annotated[str, AfterValidator(_check_relative_path)]
Vec3 = tuple[float, float, float]
RGB = tuple[NonNegativeFloat, NonNegativeFloat, NonNegativeFloat]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Intrinsics(_Model):
    """Pinhole intrinsics in pixels with OpenCV's distortion convention."""

    fx: PositiveFloat
    fy: PositiveFloat
    cx: float
    cy: float
    distortion: tuple[float, ...] = Field(
        default=(), description="OpenCV order k1 k2 p1 p2 [k3 [k4 k5 k6]]; empty for none")

    @model_validator(mode="after")
    def _distortion_length(self) -> "Intrinsics":
        if len(self.distortion) not in (0, 4, 5, 8):
            raise ValueError(
                f"distortion has {len(self.distortion)} coefficients; give 0, 4, 5 or 8 "
                "(OpenCV order k1 k2 p1 p2 [k3 [k4 k5 k6]])")
        return self


class Extrinsics(_Model):
    """World-to-camera pose, OpenCV axes (x right, y down, z forward): X_cam = R · X_world + t."""

    R: tuple[Vec3, Vec3, Vec3] | None = None
    quaternion: tuple[float, float, float, float] | None = Field(
        default=None, description="w x y z; normalised on load")
    t: Vec3

    @model_validator(mode="after")
    def _one_rotation(self) -> "Extrinsics":
        if (self.R is None) == (self.quaternion is None):
            raise ValueError("give exactly one of 'R' (3x3 rotation) and 'quaternion' (w x y z)")
        if self.quaternion is not None:
            norm = math.hypot(*self.quaternion)  # no overflow for huge components
            if norm < 1e-6:
                raise ValueError(f"quaternion has norm {norm:.3g}; a rotation quaternion needs norm 1")
        else:
            error = _orthonormality_error(self.R)
            if error > 1e-3:
                raise ValueError(
                    f"R is not a rotation (max |RᵀR − I| = {error:.3g}, det must be +1); "
                    "give an orthonormal matrix or a quaternion")
        return self

    def rotation_matrix(self) -> list[list[float]]:
        """R as nested lists (from the quaternion if that is what was given)."""
        if self.R is not None:
            return [list(row) for row in self.R]
        w, x, y, z = self.quaternion
        n = math.hypot(w, x, y, z)
        w, x, y, z = w / n, x / n, y / n, z / n
        return [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]


def _orthonormality_error(R) -> float:
    rtr = [[sum(R[k][i] * R[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    error = max(abs(rtr[i][j] - (1.0 if i == j else 0.0)) for i in range(3) for j in range(3))
    det = (R[0][0] * (R[1][1] * R[2][2] - R[1][2] * R[2][1])
           - R[0][1] * (R[1][0] * R[2][2] - R[1][2] * R[2][0])
           + R[0][2] * (R[1][0] * R[2][1] - R[1][1] * R[2][0]))
    return max(error, abs(det - 1.0))


class Camera(_Model):
    id: Id
    width: PositiveInt
    height: PositiveInt
    intrinsics_group: Id | None = Field(
        default=None, description="cameras in one group share a lens and so one set of intrinsics")
    intrinsics: Intrinsics | None = None
    extrinsics: Extrinsics | None = None
    mask: RelPath | None = Field(default=None, description="foreground mask image (white = garment)")


class Light(_Model):
    id: Id
    position: Vec3 | None = Field(default=None, description="point light position (length unit)")
    direction: Vec3 | None = Field(default=None, description="distant light: direction towards the light")
    intensity: RGB = Field(description="linear RGB radiant intensity")

    @model_validator(mode="after")
    def _position_or_direction(self) -> "Light":
        if (self.position is None) == (self.direction is None):
            raise ValueError("give exactly one of 'position' (point light) and 'direction' (distant light)")
        if self.direction is not None and math.sqrt(sum(c * c for c in self.direction)) < 1e-9:
            raise ValueError("direction is the zero vector; give the direction towards the light")
        return self


class BoardPose(Extrinsics):
    """Where the board sat in the stage frame for some calibration shots (a fixed mount or an
    indexed turntable): X_stage = R · X_board + t. Board frame: OpenCV's ChArUco object frame
    (origin at the outer corner of the first square, x along squares_x, y along squares_y, z
    into the board). Shots of a posed board tie the cameras to the stage frame (where the
    lights are) and give metric scale."""

    id: Id


class Board(_Model):
    """A ChArUco calibration board as printed."""

    type: Literal["charuco"] = "charuco"
    squares_x: Annotated[int, Field(ge=2)]
    squares_y: Annotated[int, Field(ge=2)]
    square_size: PositiveFloat
    marker_size: PositiveFloat
    dictionary: str
    legacy_pattern: bool = False
    stage_poses: tuple[BoardPose, ...] = Field(
        default=(), description="board poses in the stage frame, referenced by calibration[].board_pose")

    @model_validator(mode="after")
    def _sizes(self) -> "Board":
        if self.marker_size >= self.square_size:
            raise ValueError(
                f"marker_size {self.marker_size} must be smaller than square_size {self.square_size}")
        if self.dictionary not in ARUCO_DICTIONARIES:
            raise ValueError(
                f"unknown ArUco dictionary {self.dictionary!r}; use one of OpenCV's names, e.g. DICT_5X5_100")
        return self


Encoding = Literal["auto", "srgb", "linear"]
"""How pixel values map to light: 'auto' reads 8-bit files as sRGB, 16-bit and float files as
linear, and RAW/DNG files as the sensor's linear values."""


class CalibrationShot(_Model):
    file: RelPath
    camera: Id
    encoding: Encoding = "auto"
    board_pose: Id | None = Field(
        default=None, description="id of the board's stage pose (board.stage_poses) in this shot, if known")


class Material(_Model):
    id: Id
    name: str | None = None
    swatch: RelPath | None = Field(default=None, description="photo of the fabric swatch")


Weight = Union[NonNegativeFloat, RGB]


class Pattern(_Model):
    """A light pattern: the weight (scalar or RGB) of every light that is on."""

    id: Id
    weights: dict[Id, Weight] = Field(default_factory=dict)


class Shot(_Model):
    file: RelPath
    camera: Id
    pattern: Id
    time: NonNegativeFloat | None = Field(default=None, description="seconds, for dynamic sequences")
    encoding: Encoding = "auto"


class Split(_Model):
    test_cameras: tuple[Id, ...] = ()
    test_patterns: tuple[Id, ...] = ()


class Region(_Model):
    """An axis-aligned box around the garment in the stage frame (length unit)."""

    lo: Vec3
    hi: Vec3

    @model_validator(mode="after")
    def _ordered(self):
        if not all(a < b for a, b in zip(self.lo, self.hi)):
            raise ValueError(f"region.lo {list(self.lo)} must be below region.hi {list(self.hi)} on every axis")
        return self


class Manifest(_Model):
    schema_version: int
    name: str
    length_unit: Literal["m", "cm", "mm"] = "m"
    cameras: tuple[Camera, ...] = Field(min_length=1)
    lights: tuple[Light, ...] = ()
    patterns: tuple[Pattern, ...] = ()
    board: Board | None = None
    calibration: tuple[CalibrationShot, ...] = ()
    materials: tuple[Material, ...] = ()
    shots: tuple[Shot, ...] = Field(min_length=1)
    split: Split = Split()
    region: Region | None = Field(default=None, description="box around the garment in the stage frame; bounds "
                                  "mesh's depth search where there are no garment masks")
    ground_truth: RelPath | None = Field(default=None, description="folder of ground truth (synthetic captures)")


# ---------------------------------------------------------------------------------------------
# Loading


class _UniqueKeyLoader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
    """SafeLoader (libyaml's parser where PyYAML has it: ten times faster on a large manifest) that
    rejects duplicate mapping keys instead of keeping the last one."""


def _construct_unique_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False):
    seen = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r} (first at line {seen[key] + 1})", key_node.start_mark)
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_unique_mapping)


def load_yaml(path: Path, source: str) -> Any:
    """Parse a YAML file; syntax errors become one-line ManifestErrors naming line and column."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ManifestError(source, "", "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ManifestError(source, "", f"cannot read file ({exc})") from None
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ManifestError(source, where, f"invalid YAML: {problem}", "fix the syntax") from None


def format_location(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def _model_at(model: type[BaseModel], loc: tuple) -> type[BaseModel] | None:
    """The pydantic model class that holds the field at `loc`, to list its valid fields."""
    current: Any = model
    for part in loc:
        if isinstance(part, int):
            continue
        if not (isinstance(current, type) and issubclass(current, BaseModel)):
            return None
        info = current.model_fields.get(part)
        if info is None:
            return None
        current = _unwrap_model(info.annotation)
    return current if isinstance(current, type) and issubclass(current, BaseModel) else None


def _unwrap_model(annotation: Any) -> Any:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in get_args(annotation):
        found = _unwrap_model(arg)
        if found is not None:
            return found
    return None


def _pydantic_error_to_manifest_error(exc: ValidationError, source: str, model: type[BaseModel]) -> ManifestError:
    errors = exc.errors(include_url=False)
    err = errors[0]
    # Drop pydantic's union-member tags ('constrained-float', 'tuple[...]') from the location.
    loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and ("constrained-" in p or "[" in p)))
    kind = err["type"]
    union = len(loc) < len(err["loc"])
    more = f" (+{len(errors) - 1} more problems)" if len(errors) > 1 else ""
    if kind == "missing":
        return ManifestError(source, format_location(loc), "required field is missing" + more, "add it")
    if kind == "extra_forbidden":
        parent = _model_at(model, loc[:-1])
        valid = ", ".join(parent.model_fields) if parent else ""
        fix = f"remove it or fix the spelling (valid fields: {valid})" if valid else "remove it"
        return ManifestError(source, format_location(loc), "unknown field" + more, fix)
    message = err["msg"].removeprefix("Value error, ").replace("Tuple should", "should")
    if union:
        message = "expected a number >= 0 or an [r, g, b] triple of numbers >= 0"
        more = f" (+{len(errors) - 2} more problems)" if len(errors) > 2 else ""
    shown = err.get("input")
    if ("input" in err and kind not in ("model_type", "dict_type") and not isinstance(shown, (dict, list))
            and repr(shown) not in message):
        message += f" (got {shown!r})"
    return ManifestError(source, format_location(loc), message + more)


def _id_index(items, what: str, field_name: str, source: str) -> dict[str, int]:
    index: dict[str, int] = {}
    for i, item in enumerate(items):
        if item.id in index:
            raise ManifestError(source, f"{field_name}[{i}].id",
                                f"duplicate {what} id {item.id!r} (also {field_name}[{index[item.id]}])",
                                "give every id once")
        index[item.id] = i
    return index


def _unknown(source: str, field_name: str, what: str, value: str, known: dict, section: str) -> ManifestError:
    names = ", ".join(list(known)[:12]) + (", …" if len(known) > 12 else "")
    return ManifestError(source, field_name, f"unknown {what} {value!r}",
                         f"use one of the ids in '{section}' ({names or 'none defined'})")


def _check_references(m: Manifest, source: str) -> None:
    cameras = _id_index(m.cameras, "camera", "cameras", source)
    lights = _id_index(m.lights, "light", "lights", source)
    patterns = _id_index(m.patterns, "pattern", "patterns", source)
    _id_index(m.materials, "material", "materials", source)

    for i, pattern in enumerate(m.patterns):
        for light_id in pattern.weights:
            if light_id not in lights:
                raise _unknown(source, f"patterns[{i}].weights.{light_id}", "light", light_id, lights, "lights")
    files_seen: dict[str, str] = {}
    for i, shot in enumerate(m.shots):
        if shot.camera not in cameras:
            raise _unknown(source, f"shots[{i}].camera", "camera", shot.camera, cameras, "cameras")
        if shot.pattern not in patterns:
            raise _unknown(source, f"shots[{i}].pattern", "pattern", shot.pattern, patterns, "patterns")
        if shot.file in files_seen:
            raise ManifestError(source, f"shots[{i}].file",
                                f"file {shot.file!r} is listed twice (also {files_seen[shot.file]})",
                                "each shot needs its own image")
        files_seen[shot.file] = f"shots[{i}]"
    for i, cal in enumerate(m.calibration):
        if cal.camera not in cameras:
            raise _unknown(source, f"calibration[{i}].camera", "camera", cal.camera, cameras, "cameras")
    if m.calibration and m.board is None:
        raise ManifestError(source, "board", "calibration shots are listed but no board is described",
                            "add the ChArUco board spec under 'board'")
    board_poses = _id_index(m.board.stage_poses, "board pose", "board.stage_poses", source) if m.board else {}
    for i, cal in enumerate(m.calibration):
        if cal.board_pose is not None and cal.board_pose not in board_poses:
            raise _unknown(source, f"calibration[{i}].board_pose", "board pose", cal.board_pose, board_poses,
                           "board.stage_poses")
    for name, ids, index, section in (("test_cameras", m.split.test_cameras, cameras, "cameras"),
                                      ("test_patterns", m.split.test_patterns, patterns, "patterns")):
        for j, value in enumerate(ids):
            if value not in index:
                raise _unknown(source, f"split.{name}[{j}]", section[:-1], value, index, section)
    if m.split.test_cameras and set(m.split.test_cameras) >= set(cameras):
        raise ManifestError(source, "split.test_cameras", "every camera is a test camera",
                            "leave at least one camera for training")
    # Cameras sharing a lens must have one image size, or one set of intrinsics cannot fit them.
    group_size: dict[str, tuple[int, int, int]] = {}
    for i, cam in enumerate(m.cameras):
        if cam.intrinsics_group is None:
            continue
        size = (cam.width, cam.height)
        first = group_size.setdefault(cam.intrinsics_group, (*size, i))
        if first[:2] != size:
            raise ManifestError(
                source, f"cameras[{i}].intrinsics_group",
                f"camera {cam.id!r} is {size[0]}x{size[1]} but group {cam.intrinsics_group!r} "
                f"(cameras[{first[2]}]) is {first[0]}x{first[1]}",
                "cameras that share intrinsics must share the image size")


def _referenced_paths(m: Manifest) -> list[tuple[str, str, bool]]:
    """(field location, relative path, is a directory) for every path in the manifest."""
    out = []
    for i, cam in enumerate(m.cameras):
        if cam.mask:
            out.append((f"cameras[{i}].mask", cam.mask, False))
    for i, cal in enumerate(m.calibration):
        out.append((f"calibration[{i}].file", cal.file, False))
    for i, mat in enumerate(m.materials):
        if mat.swatch:
            out.append((f"materials[{i}].swatch", mat.swatch, False))
    for i, shot in enumerate(m.shots):
        out.append((f"shots[{i}].file", shot.file, False))
    if m.ground_truth:
        out.append(("ground_truth", m.ground_truth, True))
    return out


def _check_files(m: Manifest, root: Path, source: str) -> None:
    real_root = root.resolve()
    missing = []
    for where, rel, is_dir in _referenced_paths(m):
        target = (root / rel).resolve()
        if not target.is_relative_to(real_root):
            raise ManifestError(source, where, f"path {rel!r} leaves the capture directory through a link",
                                "copy the file into the capture directory")
        exists = target.is_dir() if is_dir else target.is_file()
        if not exists:
            missing.append((where, rel, is_dir))
    if missing:
        where, rel, is_dir = missing[0]
        what = "folder" if is_dir else "file"
        more = f" (+{len(missing) - 1} more missing)" if len(missing) > 1 else ""
        raise ManifestError(source, where, f"{what} {rel!r} not found in the capture directory{more}",
                            "check the path or remove the entry")


def load_manifest(capture_dir: Path | str) -> "Capture":
    """Read and fully validate `capture_dir/capture.yaml`; raises ManifestError on any problem."""
    root = Path(capture_dir)
    if not root.is_dir():
        raise ManifestError(str(root), "", "capture directory not found",
                            "give the folder that holds capture.yaml")
    path = root / MANIFEST_NAME
    source = str(path)
    if not path.is_file():
        raise ManifestError(source, "", "manifest not found",
                            "a capture directory needs a capture.yaml (see docs/capture-format.md)")
    data = load_yaml(path, source)
    if not isinstance(data, dict):
        raise ManifestError(source, "", f"the manifest must be a mapping, got {type(data).__name__}",
                            "start the file with 'schema_version: 1'")
    version = data.get("schema_version")
    if version is None:
        raise ManifestError(source, "schema_version", "required field is missing",
                            f"add 'schema_version: {SCHEMA_VERSION}'")
    if version not in SUPPORTED_SCHEMA_VERSIONS:
        raise ManifestError(source, "schema_version", f"unsupported version {version!r}",
                            f"this pipeline reads versions {', '.join(map(str, SUPPORTED_SCHEMA_VERSIONS))}")
    try:
        manifest = Manifest.model_validate(data)
    except ValidationError as exc:
        raise _pydantic_error_to_manifest_error(exc, source, Manifest) from None
    _check_references(manifest, source)
    _check_files(manifest, root, source)
    return Capture(root=root, manifest=manifest)


# ---------------------------------------------------------------------------------------------
# The view stages use


@dataclass(frozen=True)
class Capture:
    """A validated capture: its folder and manifest, with lookups stages need."""

    root: Path
    manifest: Manifest

    @property
    def manifest_path(self) -> Path:
        return self.root / MANIFEST_NAME

    def path(self, rel: str) -> Path:
        return self.root / rel

    @cached_property
    def cameras(self) -> dict[str, Camera]:
        return {c.id: c for c in self.manifest.cameras}

    @cached_property
    def lights(self) -> dict[str, Light]:
        return {light.id: light for light in self.manifest.lights}

    @cached_property
    def patterns(self) -> dict[str, Pattern]:
        return {p.id: p for p in self.manifest.patterns}

    def files(self) -> list[str]:
        """Every file the manifest names (not the ground-truth folder), sorted."""
        return sorted({rel for _, rel, is_dir in _referenced_paths(self.manifest) if not is_dir})

    def is_training_shot(self, shot: Shot) -> bool:
        split = self.manifest.split
        return shot.camera not in split.test_cameras and shot.pattern not in split.test_patterns

    def shots_for_camera(self, camera_id: str) -> list[Shot]:
        return [s for s in self.manifest.shots if s.camera == camera_id]

    @property
    def lighting_conditions(self) -> int:
        """Number of distinct light patterns actually shot."""
        return len({s.pattern for s in self.manifest.shots})
