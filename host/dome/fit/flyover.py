"""Flyover video: the object relit along a scripted light trajectory (keyframes of azimuth/elevation, stepped in
0.1 degree increments of arc), with the crop window panned and zoomed between keyframes, each frame rendered at
the output size and encoded straight to H.264 MP4 (PyAV)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit, prange

from .geometry import light_from_azel
from .kernels import relight_kernel
from .relight import FittedMaps
from .strips import FitError


@dataclass
class Key:
    az: float
    el: float
    crop: tuple | None = None      # (x, y, w, h) in source pixels; None = the whole image


def parse_keys(text: str) -> list[Key]:
    """'AZ,EL[,X,Y,W,H];AZ,EL…' — at least two keyframes."""
    keys = []
    for part in text.split(";"):
        part = part.strip()
        if not part:
            continue
        try:
            v = [float(x) for x in part.split(",")]
        except ValueError:
            raise FitError(f"keyframe {part!r}: numbers AZ,EL or AZ,EL,X,Y,W,H") from None
        if len(v) not in (2, 6):
            raise FitError(f"keyframe {part!r}: AZ,EL or AZ,EL,X,Y,W,H")
        if not 0 < v[1] <= 90:
            raise FitError(f"keyframe {part!r}: elevation must be in (0, 90] degrees")
        keys.append(Key(v[0], v[1], tuple(v[2:]) if len(v) == 6 else None))
    if len(keys) < 2:
        raise FitError("a flyover needs at least two keyframes")
    return keys


def trajectory(keys: list[Key], shape: tuple[int, int], step_deg: float = 0.1, aspect: float = 16 / 9):
    """Per frame: (unit light direction, crop (x, y, w, h)). Azimuth and elevation are interpolated linearly
    between keyframes, with one frame per `step_deg` of arc on the sphere (at least one per segment)."""
    H, W = shape
    full = _fit_aspect((0.0, 0.0, float(W), float(H)), aspect, W, H)
    frames = []
    for a, b in zip(keys[:-1], keys[1:]):
        da, de = b.az - a.az, b.el - a.el
        arc = math.hypot(da * math.cos(math.radians((a.el + b.el) / 2)), de)
        n = max(1, int(round(arc / step_deg)))
        ca = _fit_aspect(a.crop, aspect, W, H) if a.crop else full
        cb = _fit_aspect(b.crop, aspect, W, H) if b.crop else full
        for i in range(n):
            t = i / n
            crop = tuple(ca[j] + t * (cb[j] - ca[j]) for j in range(4))
            frames.append((light_from_azel(a.az + t * da, a.el + t * de), crop))
    last = keys[-1]
    frames.append((light_from_azel(last.az, last.el), _fit_aspect(last.crop, aspect, W, H) if last.crop else full))
    return frames


def _fit_aspect(crop, aspect, W, H):
    """Grow the crop to the video's aspect ratio about its centre (letterboxing beyond the image is black)."""
    x, y, w, h = crop
    if w <= 0 or h <= 0:
        raise FitError(f"crop {crop}: width and height must be positive")
    if w / h < aspect:
        w2, h2 = h * aspect, h
    else:
        w2, h2 = w, w / aspect
    return (x + w / 2 - w2 / 2, y + h / 2 - h2 / 2, w2, h2)


@njit(parallel=True, cache=True)
def _resample(src, x0, y0, sx, sy, out):
    """Bilinear samples of src (H, W, C) at x0 + sx*j, y0 + sy*i for the out grid (h, w, C); zero outside."""
    H, W, C = src.shape
    h, w = out.shape[0], out.shape[1]
    for i in prange(h):
        y = y0 + sy * (i + 0.5) - 0.5
        for j in range(w):
            x = x0 + sx * (j + 0.5) - 0.5
            if x < 0 or y < 0 or x > W - 1 or y > H - 1:
                for c in range(C):
                    out[i, j, c] = 0.0
                continue
            ix, iy = min(int(x), W - 2), min(int(y), H - 2)
            fx, fy = x - ix, y - iy
            for c in range(C):
                out[i, j, c] = ((src[iy, ix, c] * (1 - fx) + src[iy, ix + 1, c] * fx) * (1 - fy)
                                + (src[iy + 1, ix, c] * (1 - fx) + src[iy + 1, ix + 1, c] * fx) * fy)


@njit(parallel=True, cache=True, fastmath=True)
def _to_srgb8(img, exposure, out):
    """Linear RGB (h, w, 3) times exposure -> 8-bit sRGB (IEC 61966-2-1)."""
    h, w = img.shape[0], img.shape[1]
    for i in prange(h):
        for j in range(w):
            for c in range(3):
                v = min(max(img[i, j, c] * exposure, 0.0), 1.0)
                e = v * 12.92 if v <= 0.0031308 else 1.055 * v ** (1 / 2.4) - 0.055
                out[i, j, c] = np.uint8(e * 255.0 + 0.5)


class FrameRenderer:
    """Frames of (height, width) from the maps: resample the maps to the crop, relight, tone map to 8-bit sRGB."""

    def __init__(self, maps: FittedMaps, width: int = 1920, height: int = 1080, exposure: float | None = None):
        self.maps = maps
        self.w, self.h = width, height
        # normal 3, albedo 3, axis 3, specular colour 3, lobe 4: one array so a crop is resampled in one pass.
        self.stack = np.ascontiguousarray(np.concatenate(
            [maps.normal, maps.albedo, maps.axis, maps.specular_colour, np.nan_to_num(maps.lobe)], axis=2))
        self.buf = np.zeros((height, width, 16), dtype=np.float32)
        self.img = np.zeros((height, width, 3), dtype=np.float32)
        self.rgb8 = np.zeros((height, width, 3), dtype=np.uint8)
        self._crop = None
        if exposure is None:
            a = maps.albedo[np.isfinite(maps.albedo).all(axis=2)]
            exposure = 0.5 / max(float(np.percentile(a.mean(axis=1), 99)) if a.size else 1.0, 1e-4)
        self.exposure = exposure
        self.wmono = np.array([0.2126, 0.7152, 0.0722])

    def render(self, light: np.ndarray, crop) -> np.ndarray:
        if crop != self._crop:
            x, y, cw, ch = crop
            _resample(self.stack, x, y, cw / self.w, ch / self.h, self.buf)
            self._crop = crop
            b = self.buf
            self.parts = [np.ascontiguousarray(b[..., i:i + 3]) for i in (0, 3, 6, 9)] + [
                np.ascontiguousarray(b[..., 12:16])]
        n, a, ax, sc, lobe = self.parts
        lights = np.ascontiguousarray(light[None, :], dtype=np.float64)
        relight_kernel(n, a, ax, sc, lobe, np.zeros(10), lights, np.ones((1, 3)), self.wmono, self.img)
        _to_srgb8(self.img, np.float32(self.exposure), self.rgb8)
        return self.rgb8


def write_flyover(maps: FittedMaps, keys: list[Key], out: Path, *, width=1920, height=1080, fps=30, step_deg=0.1,
                  crf=20, progress=None) -> dict:
    """Encode the flyover to `out` (.mp4, H.264). Returns frames, seconds and frames per second."""
    import time

    import av

    out = Path(out)
    frames = trajectory(keys, maps.shape, step_deg, width / height)
    renderer = FrameRenderer(maps, width, height)
    tmp = out.with_name(f".{out.name}.tmp.mp4")
    t0 = time.perf_counter()
    try:
        with av.open(str(tmp), "w") as container:
            stream = container.add_stream("libx264", rate=fps)
            stream.width, stream.height = width, height
            stream.pix_fmt = "yuv420p"
            stream.options = {"crf": str(crf), "preset": "veryfast"}
            for i, (light, crop) in enumerate(frames):
                frame = av.VideoFrame.from_ndarray(renderer.render(light, crop), format="rgb24")
                for packet in stream.encode(frame):
                    container.mux(packet)
                if progress:
                    progress(i + 1, len(frames))
            for packet in stream.encode():
                container.mux(packet)
        tmp.replace(out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    seconds = time.perf_counter() - t0
    return {"frames": len(frames), "seconds": round(seconds, 3), "fps": round(len(frames) / seconds, 2),
            "file": str(out)}
