"""The camera sensor: exposure, shot and read noise, and the file encodings of a real capture.

Linear radiance × exposure is the expected fraction of the full well; photon (shot) noise is
Poisson in electrons, read noise Gaussian, then the value clips at saturation. Encodings:
16-bit linear PNG, 8-bit sRGB PNG, or a Bayer (RGGB) DNG with black and white levels.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

DNG_BLACK = 512
DNG_WHITE = 16383
"""14-bit sensor in a 16-bit container."""


@dataclass(frozen=True)
class SensorModel:
    full_well: float = 18000.0
    """Electrons at saturation."""
    read_noise: float = 2.5
    """Read noise (electrons, rms)."""

    def to_json(self) -> dict:
        return {"full_well_e": self.full_well, "read_noise_e": self.read_noise}

    def capture(self, exposed: np.ndarray, rng: np.random.Generator, noise: bool = True) -> np.ndarray:
        """Noisy linear image in [0, 1] (1 = saturation) from the exposed linear image."""
        if not noise:
            return np.clip(exposed, 0.0, 1.0)
        electrons = np.clip(exposed, 0.0, 4.0) * self.full_well
        # Shot and read noise together: their normal limit (variance N + read²) where more than
        # 50 e- arrive, exact Poisson plus Gaussian read noise where fewer do; pixels that receive
        # no light at all get read noise only (Poisson(0) is 0).
        noisy = electrons + np.sqrt(electrons + self.read_noise ** 2) * rng.standard_normal(exposed.shape)
        low = (electrons > 0) & (electrons < 50.0)
        if low.any():
            noisy[low] = rng.poisson(electrons[low]) + rng.normal(0.0, self.read_noise, int(low.sum()))
        return np.clip(noisy / self.full_well, 0.0, 1.0)


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    x = np.clip(encoded, 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def write_png16_linear(path: Path, linear_rgb: np.ndarray) -> None:
    data = np.round(np.clip(linear_rgb, 0.0, 1.0) * 65535.0).astype(np.uint16)
    _imwrite(path, data[..., ::-1])


def write_png8_srgb(path: Path, linear_rgb: np.ndarray) -> None:
    data = np.round(srgb_encode(linear_rgb) * 255.0).astype(np.uint8)
    _imwrite(path, data[..., ::-1])


def write_png_gray8(path: Path, values: np.ndarray) -> None:
    _imwrite(path, values.astype(np.uint8))


def _imwrite(path: Path, data: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), data, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"could not write {path}")


def bayer_mosaic(linear_rgb: np.ndarray) -> np.ndarray:
    """RGGB mosaic of a linear image in [0, 1]: one colour sample per pixel."""
    h, w, _ = linear_rgb.shape
    mosaic = np.empty((h, w))
    mosaic[0::2, 0::2] = linear_rgb[0::2, 0::2, 0]
    mosaic[0::2, 1::2] = linear_rgb[0::2, 1::2, 1]
    mosaic[1::2, 0::2] = linear_rgb[1::2, 0::2, 1]
    mosaic[1::2, 1::2] = linear_rgb[1::2, 1::2, 2]
    return mosaic


def mosaic_to_dn(mosaic: np.ndarray) -> np.ndarray:
    return np.round(DNG_BLACK + np.clip(mosaic, 0.0, 1.0) * (DNG_WHITE - DNG_BLACK)).astype(np.uint16)


def write_dng(path: Path, linear_rgb: np.ndarray) -> None:
    """A Bayer DNG that rawpy/LibRaw decode: RGGB, black 512, white 16383, identity colour."""
    from pidng.core import RAW2DNG, DNGTags, Tag
    from pidng.defs import (CFAPattern, CalibrationIlluminant, DNGVersion, Orientation,
                            PhotometricInterpretation, PreviewColorSpace)

    h, w, _ = linear_rgb.shape
    if h % 2 or w % 2:
        raise ValueError("a Bayer DNG needs even image sizes")
    tags = DNGTags()
    tags.set(Tag.ImageWidth, w)
    tags.set(Tag.ImageLength, h)
    tags.set(Tag.TileWidth, w)
    tags.set(Tag.TileLength, h)
    tags.set(Tag.Orientation, Orientation.Horizontal)
    tags.set(Tag.PhotometricInterpretation, PhotometricInterpretation.Color_Filter_Array)
    tags.set(Tag.SamplesPerPixel, 1)
    tags.set(Tag.BitsPerSample, 16)
    tags.set(Tag.CFARepeatPatternDim, [2, 2])
    tags.set(Tag.CFAPattern, CFAPattern.RGGB)
    tags.set(Tag.BlackLevel, DNG_BLACK)
    tags.set(Tag.WhiteLevel, DNG_WHITE)
    tags.set(Tag.ColorMatrix1, [[1, 1], [0, 1], [0, 1], [0, 1], [1, 1], [0, 1], [0, 1], [0, 1], [1, 1]])
    tags.set(Tag.CalibrationIlluminant1, CalibrationIlluminant.D65)
    tags.set(Tag.AsShotNeutral, [[1, 1], [1, 1], [1, 1]])
    tags.set(Tag.BaselineExposure, [[0, 100]])
    tags.set(Tag.Make, "garment-pipeline")
    tags.set(Tag.Model, "synthetic light stage")
    tags.set(Tag.DNGVersion, DNGVersion.V1_4)
    tags.set(Tag.DNGBackwardVersion, DNGVersion.V1_2)
    tags.set(Tag.PreviewColorSpace, PreviewColorSpace.sRGB)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = RAW2DNG()
    writer.options(tags, path="", compress=False)
    writer.convert(mosaic_to_dn(bayer_mosaic(linear_rgb)), filename=str(path.with_suffix("")))
