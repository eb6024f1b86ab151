"""Lamp intensity and colour from a flat matte white target captured under every lamp: per-lamp relative (R, G, B)
output, split into an intensity and white-balance factors, and optionally a spatial grid of each lamp's beam
falloff over the target.

A matte (Lambertian) target of albedo a at point p, lit by lamp k at X_k with output g_k, images as
    I_k(p) = a * g_k * b_k(p) * cos(incidence) / d^2        (d = |X_k - p|, b_k: the beam's falloff, b_k(0) = 1)
so the ratio I_k / (cos / d^2) is a * g_k * b_k(p). Near the middle of the target b_k is 1, so the ratio there
gives a * g_k; a (and the camera's white balance) are common to every lamp and divide out when every channel is
scaled to the median lamp. The grid is the ratio over the whole target divided by its middle value.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..colour import REC709_LUMA
from ..optics import pixel_rays

LUMA = np.array(REC709_LUMA)


class IntensityError(ValueError):
    pass


@dataclass
class LampOutput:
    lamp: int
    ok: bool
    gain: list | None = None          # relative (R, G, B) output; the median lamp is (1, 1, 1)
    intensity: float | None = None    # the luminance of gain
    colour: list | None = None        # white-balance factors: gain / intensity
    grid: list | None = None          # (rows, cols) beam falloff over the target, 1 in the middle; None if off
    message: str = ""


def geometry_factor(camera: dict, shape: tuple, lamp_mm: np.ndarray, target_height_mm: float = 0.0,
                    step: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """cos(incidence) / d^2 (mm^-2) on the target plane z = target_height_mm for every step-th pixel, and the
    (rows, cols, 2) x, y of those points in mm."""
    h, w = shape
    rows, cols = np.mgrid[step / 2 - 0.5:h:step, step / 2 - 0.5:w:step]
    rays = pixel_rays(camera, cols.ravel(), rows.ravel()).reshape(rows.shape + (3,))
    o = np.asarray(camera["position_mm"], dtype=float)
    t = (target_height_mm - o[2]) / rays[..., 2]
    p = o + t[..., None] * rays
    to = np.asarray(lamp_mm, dtype=float) - p
    d = np.linalg.norm(to, axis=-1)
    return np.clip(to[..., 2] / d, 0, None) / d ** 2, p[..., :2]


def _binned(img: np.ndarray, step: int) -> np.ndarray:
    h, w = (img.shape[0] // step) * step, (img.shape[1] // step) * step
    return img[:h, :w].reshape(h // step, step, w // step, step, -1).mean(axis=(1, 3))


def measure_outputs(images: dict, positions_mm: dict, camera: dict, *, target_height_mm: float = 0.0,
                    middle_mm: float = 40.0, grid: tuple | None = None, saturation: float = 0.98,
                    step: int = 4, dark_fraction: float = 0.1) -> list[LampOutput]:
    """Per-lamp output from the white-target images.

    images: {lamp: (H, W, 3) linear image}; positions_mm: {lamp: (3,)} from the lamp calibration; camera: the stack
    camera model. middle_mm: radius of the disc about the target's centre where the beam counts as flat. grid:
    (rows, cols) for the falloff grid, or None. A lamp lighting the target's middle less than dark_fraction of the
    typical lamp did not fire. Pixels at or above `saturation` in any channel are left out."""
    raw, out = {}, []
    for lamp, img in images.items():
        if lamp not in positions_mm:
            out.append(LampOutput(lamp, False, message=f"lamp {lamp}: no calibrated position for it"))
            continue
        img = np.asarray(img, dtype=np.float64)
        if img.shape[0] < step or img.shape[1] < step:
            raise IntensityError(f"white-target image for lamp {lamp} is too small ({img.shape[1]}x{img.shape[0]})")
        geo, xy = geometry_factor(camera, img.shape[:2], positions_mm[lamp], target_height_mm, step)
        binned = _binned(img, step)
        geo, xy = geo[:binned.shape[0], :binned.shape[1]], xy[:binned.shape[0], :binned.shape[1]]
        sat = _binned((img >= saturation).any(axis=2, keepdims=True).astype(float), step)[..., 0] > 0
        ratio = binned / np.where(geo > 0, geo, np.nan)[..., None]
        middle = (np.hypot(xy[..., 0], xy[..., 1]) <= middle_mm) & ~sat & (geo > 0)
        if middle.sum() < 4:
            out.append(LampOutput(lamp, False, message=f"lamp {lamp}: the middle of the target is saturated or "
                                  "out of view — lower the exposure, or check the target is centred"))
            continue
        mid = np.median(ratio[middle], axis=0)
        level = float(binned[middle].mean())
        cells = None
        if grid:
            rows, cols = grid
            lum = (ratio @ LUMA) / float(mid @ LUMA)
            ri = np.minimum((np.arange(lum.shape[0]) * rows) // lum.shape[0], rows - 1)
            ci = np.minimum((np.arange(lum.shape[1]) * cols) // lum.shape[1], cols - 1)
            cells = np.full((rows, cols), np.nan)
            for r in range(rows):
                for c in range(cols):
                    m = ~sat[ri == r][:, ci == c] & (geo[ri == r][:, ci == c] > 0)
                    v = lum[ri == r][:, ci == c][m]
                    if v.size:
                        cells[r, c] = float(np.median(v))
        raw[lamp] = (mid, cells, level)
    if not raw:
        raise IntensityError("no lamp lit the white target: check the target, the exposure and the lamps")
    typical = np.median([lv for *_, lv in raw.values()])
    for lamp, (_, _, level) in list(raw.items()):
        if level < dark_fraction * typical:
            out.append(LampOutput(lamp, False, message=f"lamp {lamp}: the white target is dark ({level:.4f}, the "
                                  f"other lamps {typical:.4f}) — did the lamp fire?"))
            del raw[lamp]
    ref = np.median(np.array([m for m, *_ in raw.values()]), axis=0)
    for lamp, (mid, cells, _) in raw.items():
        gain = mid / ref
        inten = float(gain @ LUMA)
        out.append(LampOutput(lamp, True, gain=np.round(gain, 6).tolist(), intensity=round(inten, 6),
                              colour=np.round(gain / inten, 6).tolist(),
                              grid=None if cells is None else np.round(cells, 5).tolist()))
    return sorted(out, key=lambda r: r.lamp)
