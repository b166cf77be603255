"""Image decoding shared by the stages (a library module, not a stage).

Every shot becomes linear RGB float32 in [0, 1] in one working space (linear sRGB / Rec. 709
primaries): 8-bit files are decoded from sRGB, 16-bit and float files are taken as linear,
RAW/DNG files go through rawpy's raw mosaic with their black and white levels, as-shot white
balance, the camera's colour matrix, and OpenCV demosaicing (so nothing is auto-brightened).
Truncated files are caught (PNG without IEND, JPEG without EOI) rather than decoded as grey.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

RAW_SUFFIXES = {".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw"}
# OpenCV names Bayer codes by a different corner than the sensor pattern: RGGB needs BayerBG.
# Bilinear: on a RAW 16-camera tiny capture the edge-aware variant was worse (calibration focal
# error 0.0086 vs 0.0071; SfM registered 9 of 16 vs 16), both behind the PNG capture's 0.0017.
_BAYER_CODES = {"RGGB": "COLOR_BayerBG2RGB", "BGGR": "COLOR_BayerRG2RGB",
                "GRBG": "COLOR_BayerGB2RGB", "GBRG": "COLOR_BayerGR2RGB"}
_XYZ_TO_LINEAR_SRGB = np.array([[3.2404542, -1.5371385, -0.4985314],
                                [-0.9692660, 1.8760108, 0.0415560],
                                [0.0556434, -0.2040259, 1.0572252]])


class ImageDecodeError(Exception):
    """A file that cannot be decoded; the message says why."""


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def _check_complete(path: Path, data: bytes) -> None:
    suffix = path.suffix.lower()
    if suffix == ".png" and not data.rstrip(b"\x00")[-12:].startswith(b"\x00\x00\x00\x00IEND"):
        raise ImageDecodeError("truncated PNG (no IEND chunk at the end)")
    if suffix in (".jpg", ".jpeg") and not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise ImageDecodeError("truncated JPEG (no end-of-image marker)")


def decode_image(path: Path, encoding: str = "auto") -> np.ndarray:
    """Linear RGB float32 (H, W, 3) in [0, 1] from any supported file; ImageDecodeError if not."""
    if path.suffix.lower() in RAW_SUFFIXES:
        return _decode_raw(path)
    return _finish_float(_read_samples(path)[..., ::-1], encoding)


_SRGB_TO_LINEAR_U16 = np.round(srgb_to_linear(np.arange(256, dtype=np.float64) / 255.0) * 65535.0).astype(np.uint16)
_IDENTITY_U16 = np.round(np.arange(256, dtype=np.float64) / 255.0 * 65535.0).astype(np.uint16)


def decode_image_u16(path: Path, encoding: str = "auto") -> np.ndarray:
    """Linear RGB uint16 (H, W, 3), value / 65535 = linear, from any supported file.

    The same values as `decode_image` rounded to 16 bits, without its float32 detour for 8-bit
    files (a 256-entry table): ingest's fast path for large JPEGs."""
    if path.suffix.lower() in RAW_SUFFIXES:
        return _to_u16(_decode_raw(path))
    image = _read_samples(path)
    image = image[..., ::-1]
    if image.dtype == np.uint8:
        table = _IDENTITY_U16 if encoding == "linear" else _SRGB_TO_LINEAR_U16
        return np.ascontiguousarray(table[image])
    if image.dtype == np.uint16 and encoding != "srgb":
        return np.ascontiguousarray(image)
    return _to_u16(_finish_float(image, encoding))


def _to_u16(linear: np.ndarray) -> np.ndarray:
    out = np.clip(linear, 0.0, 1.0)
    out *= 65535.0
    out += 0.5
    return out.astype(np.uint16)


def _read_samples(path: Path) -> np.ndarray:
    """The file's samples as OpenCV decodes them (BGR, 8/16-bit or float), checked complete."""
    import cv2
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ImageDecodeError(f"cannot read ({exc.strerror or exc})") from None
    if not data:
        raise ImageDecodeError("empty file")
    _check_complete(path, data)
    # ANYDEPTH keeps 16-bit and float samples; COLOR applies the EXIF orientation (JPEG/TIFF).
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_COLOR)
    if image is None:
        raise ImageDecodeError("not a readable image (corrupt or unsupported format)")
    return image


def _finish_float(image: np.ndarray, encoding: str) -> np.ndarray:
    """Linear float32 of RGB samples of any depth (the tail of `decode_image`)."""
    if image.dtype == np.uint8:
        values = image.astype(np.float32) / 255.0
        return values if encoding == "linear" else srgb_to_linear(values)
    if image.dtype == np.uint16:
        values = image.astype(np.float32) / 65535.0
        return srgb_to_linear(values) if encoding == "srgb" else values
    values = image.astype(np.float32)
    if not np.isfinite(values).all():
        raise ImageDecodeError("contains NaN or infinite samples")
    return np.clip(values, 0.0, None) if encoding != "srgb" else srgb_to_linear(values)


def _decode_raw(path: Path) -> np.ndarray:
    import cv2
    import rawpy

    try:
        with rawpy.imread(str(path)) as raw:
            mosaic = raw.raw_image_visible.astype(np.float32)
            pattern = "".join(chr(raw.color_desc[i]) for i in raw.raw_pattern.reshape(-1))
            colors = raw.raw_colors_visible
            black = np.asarray(raw.black_level_per_channel, dtype=np.float32)
            white = float(raw.white_level)
            wb = np.asarray(raw.camera_whitebalance, dtype=np.float32)
            cam_xyz = np.asarray(raw.rgb_xyz_matrix, dtype=np.float64)[:3]
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        raise ImageDecodeError(f"not a readable RAW file ({type(exc).__name__}: {exc})") from None
    pattern = pattern.replace("G2", "G")
    if len(pattern) != 4 or pattern.replace("G", "", 2) not in ("RB", "BR"):
        raise ImageDecodeError(f"unsupported colour filter array {pattern!r} (Bayer RGGB/BGGR/GRBG/GBRG only)")
    # Per-pixel black level, then scale so white is 1; white balance normalised to green.
    linear = (mosaic - black[colors]) / np.maximum(white - black[colors], 1.0)
    if np.all(wb[:3] > 0):
        gains = wb / wb[1]
        gains[3] = gains[3] if gains[3] > 0 else gains[1]
        linear = linear * gains[colors]
    code = getattr(cv2, _BAYER_CODES[pattern])
    scaled = np.clip(linear, 0.0, 1.0) * 65535.0
    rgb = cv2.demosaicing(np.round(scaled).astype(np.uint16), code).astype(np.float32) / 65535.0
    if np.isfinite(cam_xyz).all() and abs(np.linalg.det(cam_xyz)) > 1e-9:
        # camera → XYZ → linear sRGB, normalised so that camera white stays white.
        to_srgb = _XYZ_TO_LINEAR_SRGB @ np.linalg.inv(cam_xyz)
        to_srgb = to_srgb / to_srgb.sum(axis=1, keepdims=True)
        rgb = cv2.transform(rgb, to_srgb.astype(np.float32))
    return np.clip(rgb, 0.0, 1.0)


def luminance(rgb: np.ndarray) -> np.ndarray:
    return (0.2126 * rgb[..., 0] + 0.7152 * rgb[..., 1] + 0.0722 * rgb[..., 2]).astype(np.float32)


def to_display_u8(linear: np.ndarray, percentile: float = 99.5) -> np.ndarray:
    """8-bit sRGB of a linear image, exposed so the given percentile maps to 90 % (for feature
    detectors, which expect perceptual images)."""
    scale = 0.9 / max(float(np.percentile(linear, percentile)), 1e-6)
    return np.round(linear_to_srgb(linear * scale) * 255.0).astype(np.uint8)
