"""Flyover video: the object relit along a scripted light trajectory (keyframes of azimuth/elevation, stepped in
0.1 degree increments of arc), with the crop window panned and zoomed between keyframes, each frame rendered at
the output size and encoded straight to H.264 MP4 (PyAV)."""
from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit, prange

from ..atomic import replacing
from ..colour import REC709_LUMA
from .geometry import light_from_azel
from .kernels.layout import VIS_BITS, VIS_PER_BYTE, VIS_TOP
from .kernels.linalg import acos_deg
from .kernels.relighting import excess_colour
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


# The light-independent part of a pixel, packed in one float32 record of 16 (64 bytes: one cache line), so a
# bilinear tap of every quantity is four records read and one loop over 16 contiguous values that the compiler
# vectorises. (With the visibility's set-up once per frame, _level, frames came 1.6 times as fast as from the six
# maps tapped channel by channel.)
R_NORMAL, R_ALBEDO, R_EXCESS, R_PA, R_IPS, R_FA, R_FS1, R_AXIS, R_LEN = 0, 3, 6, 9, 10, 11, 12, 13, 16


# (no fastmath here: it lets the compiler assume no NaN and fold away the isfinite checks that zero an unfitted
# pixel's NaNs)
@njit(parallel=True, cache=True, nogil=True)
def _pack_records(normal, albedo, spec_colour, lobe, axis, wmono, rec):
    """rec (H, W, R_LEN) <- per pixel: normal, albedo, Eq. 3's excess colour (S A_m / S_m), pa, 1/ps (0 where
    the pixel has no lobe), fa, fs - 1, the lobe's axis; 0 for what is not a number (a pixel not fitted)."""
    H, W = normal.shape[0], normal.shape[1]
    for r in prange(H):
        o = rec[r]
        for c in range(W):
            for j in range(3):
                o[c, R_NORMAL + j] = normal[r, c, j]
                o[c, R_ALBEDO + j] = albedo[r, c, j]
                o[c, R_AXIS + j] = axis[r, c, j]
            s0, s1, s2 = excess_colour(albedo[r, c, 0], albedo[r, c, 1], albedo[r, c, 2], spec_colour[r, c, 0],
                                        spec_colour[r, c, 1], spec_colour[r, c, 2], wmono)
            o[c, R_EXCESS], o[c, R_EXCESS + 1], o[c, R_EXCESS + 2] = s0, s1, s2
            pa, ps, fa, fs = lobe[r, c, 0], lobe[r, c, 1], lobe[r, c, 2], lobe[r, c, 3]
            lobed = ps > 0.0 and math.isfinite(pa) and math.isfinite(ps) and math.isfinite(fa) and math.isfinite(fs)
            o[c, R_PA] = pa if lobed else 0.0
            o[c, R_IPS] = 1.0 / ps if lobed else 0.0
            o[c, R_FA] = fa if lobed else 0.0
            o[c, R_FS1] = fs - 1.0 if lobed else 0.0
            for j in range(R_LEN):
                if not math.isfinite(o[c, j]):
                    o[c, j] = 0.0


@njit(parallel=True, cache=True, nogil=True)
def _ambient_and_bound(ambient, clean, bound):
    """clean (H, W, 3) <- the ambient map with 0 for what is not a number; bound (H, W) <- the largest channel of
    clean over each pixel's 2x2 taps (the pixel, the one right, below, below right; fewer at the edges)."""
    H, W = ambient.shape[0], ambient.shape[1]
    for r in prange(H):
        for c in range(W):
            for ch in range(3):
                v = ambient[r, c, ch]
                clean[r, c, ch] = v if math.isfinite(v) else 0.0
    for r in prange(H):
        for c in range(W):
            b = -np.inf
            for rr in range(r, min(r + 2, H)):
                for cc in range(c, min(c + 2, W)):
                    b = max(b, clean[rr, cc, 0], clean[rr, cc, 1], clean[rr, cc, 2])
            bound[r, c] = b


@njit(cache=True, inline="always")
def _tap(src, iy, ix, fy, fx, ch):
    return ((src[iy, ix, ch] * (1 - fx) + src[iy, ix + 1, ch] * fx) * (1 - fy)
            + (src[iy + 1, ix, ch] * (1 - fx) + src[iy + 1, ix + 1, ch] * fx) * fy)


@njit(cache=True, inline="always")
def _level(vis, iy, ix, sel, wt):
    """The light's visibility at a pixel: its four nearest lamps' levels, at byte sel[0, i] and bit sel[1, i] of
    the pixel's packed levels, weighted wt[i] (FrameRenderer.render: relight_kernel's weights over VIS_TOP).
    Four lamps written out, their bytes and bits worked out once per frame rather than at every tap."""
    px = vis[iy, ix]
    return (((px[sel[0, 0]] >> sel[1, 0]) & VIS_TOP) * wt[0] + ((px[sel[0, 1]] >> sel[1, 1]) & VIS_TOP) * wt[1]
            + ((px[sel[0, 2]] >> sel[1, 2]) & VIS_TOP) * wt[2] + ((px[sel[0, 3]] >> sel[1, 3]) & VIS_TOP) * wt[3])


@njit(cache=True, inline="always")
def _tap_visibility(vis, iy, ix, w00, w01, w10, w11, sel, wt):
    """The light's visibility (_level) interpolated bilinearly (w: the four taps' weights)."""
    return (w00 * _level(vis, iy, ix, sel, wt) + w01 * _level(vis, iy, ix + 1, sel, wt)
            + w10 * _level(vis, iy + 1, ix, sel, wt) + w11 * _level(vis, iy + 1, ix + 1, sel, wt))


@njit(cache=True, inline="always", fastmath=True)
def _render_row(rec, vis, vsel, vwt, nearest_vis, ambient, ambient_bound, x0, sx, y, light, exposure, table, p,
                orow):
    """One output row orow (w, 3) of _render_crop at source row y; p: a scratch record (R_LEN float32)."""
    H, W = rec.shape[0], rec.shape[1]
    lx, ly, lz = light[0], light[1], light[2]
    top = table.shape[0] - 1
    shadows = vis.shape[0] > 0
    floor = ambient.shape[0] > 0
    for j in range(orow.shape[0]):
        x = x0 + sx * (j + 0.5) - 0.5
        orow[j, 0] = orow[j, 1] = orow[j, 2] = 0
        if x < 0 or y < 0 or x > W - 1 or y > H - 1:
            continue
        ix, iy = min(int(x), W - 2), min(int(y), H - 2)
        # (float32 throughout, so the 16-wide loop converts nothing)
        fx, fy = np.float32(x - ix), np.float32(y - iy)
        gx, gy = np.float32(1.0) - fx, np.float32(1.0) - fy
        w00, w01, w10, w11 = gx * gy, fx * gy, gx * fy, fx * fy
        for k in range(R_LEN):
            p[k] = (w00 * rec[iy, ix, k] + w01 * rec[iy, ix + 1, k] + w10 * rec[iy + 1, ix, k]
                    + w11 * rec[iy + 1, ix + 1, k])
        bound = ambient_bound[iy, ix] * exposure if floor else 0.0
        ln = lx * p[R_NORMAL] + ly * p[R_NORMAL + 1] + lz * p[R_NORMAL + 2]
        v0 = v1 = v2 = 0.0     # (a surface facing away from the light gets no direct light)
        if ln > 0.0:
            f1 = 0.0
            if p[R_IPS] > 0.0:
                d = lx * p[R_AXIS] + ly * p[R_AXIS + 1] + lz * p[R_AXIS + 2]
                wd = acos_deg(d)
                t = wd * p[R_IPS]
                f1 = p[R_PA] / (1.0 + t * t) + p[R_FA] * wd + p[R_FS1]
            e = ln * exposure
            if shadows:
                if nearest_vis:
                    e *= _level(vis, iy + (fy >= 0.5), ix + (fx >= 0.5), vsel, vwt)
                else:
                    e *= _tap_visibility(vis, iy, ix, w00, w01, w10, w11, vsel, vwt)
            v0 = e * (p[R_ALBEDO] + f1 * p[R_EXCESS])
            v1 = e * (p[R_ALBEDO + 1] + f1 * p[R_EXCESS + 1])
            v2 = e * (p[R_ALBEDO + 2] + f1 * p[R_EXCESS + 2])
        if floor and min(v0, v1, v2) < bound:      # (without a floor the ambient array is empty: not tapped)
            v0 = max(v0, _tap(ambient, iy, ix, fy, fx, 0) * exposure)
            v1 = max(v1, _tap(ambient, iy, ix, fy, fx, 1) * exposure)
            v2 = max(v2, _tap(ambient, iy, ix, fy, fx, 2) * exposure)
        v0, v1, v2 = min(max(v0, 0.0), 1.0), min(max(v1, 0.0), 1.0), min(max(v2, 0.0), 1.0)
        orow[j, 0] = table[int(v0 * top + 0.5)]
        orow[j, 1] = table[int(v1 * top + 0.5)]
        orow[j, 2] = table[int(v2 * top + 0.5)]


@njit(parallel=True, cache=True, nogil=True, fastmath=True)
def _render_crop(rec, vis, vsel, vwt, nearest_vis, ambient, ambient_bound, x0, y0, sx, sy, light, exposure, table,
                 out):
    """One frame in one pass: for every output pixel, the records rec (_pack_records) sampled bilinearly at
    x0 + sx*j, y0 + sy*i (black outside the image), relit by the far light (Eq. 3, as relight_kernel, times the
    visibility of the light's nearest fitted lamps, vsel and vwt as _level takes them, when vis is not empty, and at
    least the ambient level, when ambient is not empty) and tone mapped to 8-bit sRGB through `table`.
    ambient_bound (H, W): the largest ambient channel over each pixel's 2x2 taps (FrameRenderer), so the ambient
    is interpolated only where it can be above the light (one read instead of twelve elsewhere). nearest_vis: the
    visibility of the source pixel nearest the sample instead of the four around it (FrameRenderer.render: where
    the frame is not magnified)."""
    for i in prange(out.shape[0]):
        p = np.empty(R_LEN, dtype=np.float32)
        _render_row(rec, vis, vsel, vwt, nearest_vis, ambient, ambient_bound, x0, sx, y0 + sy * (i + 0.5) - 0.5,
                    light, exposure, table, p, out[i])


@njit(parallel=True, cache=True, nogil=True, fastmath=True)
def _render_crop_yuv420(rec, vis, vsel, vwt, nearest_vis, ambient, ambient_bound, x0, y0, sx, sy, light, exposure,
                        table, out):
    """_render_crop's frame (h, w) straight to planar Y'CbCr 4:2:0 in out (h * 3 // 2, w) (_yuv420_pair): two
    rows rendered at a time into a scratch pair and converted while they are in the cache, no frame of R'G'B'
    written and read back. h and w even."""
    h, w = out.shape[0] * 2 // 3, out.shape[1]
    flat = out.reshape(-1)
    for i in prange(h // 2):
        p = np.empty(R_LEN, dtype=np.float32)
        pair = np.empty((2, w, 3), dtype=np.uint8)
        for r in range(2):
            _render_row(rec, vis, vsel, vwt, nearest_vis, ambient, ambient_bound, x0, sx,
                        y0 + sy * (2 * i + r + 0.5) - 0.5, light, exposure, table, p, pair[r])
        _yuv420_pair(pair, i, h, w, flat)


def _srgb8_table(n: int = 1 << 16) -> np.ndarray:
    """8-bit sRGB codes (IEC 61966-2-1) of n linear levels in [0, 1]: tone mapping by table, not by pow()."""
    v = np.linspace(0.0, 1.0, n)
    e = np.where(v <= 0.0031308, v * 12.92, 1.055 * v ** (1 / 2.4) - 0.055)
    return (e * 255.0 + 0.5).astype(np.uint8)


SRGB8 = _srgb8_table()


class FrameRenderer:
    """Frames of (height, width) from the maps: each one sampled from the crop, relit and tone mapped to 8-bit
    sRGB in a single compiled pass."""

    def __init__(self, maps: FittedMaps, width: int = 1920, height: int = 1080, exposure: float | None = None,
                 shadows: bool = True, ambient: bool = True):
        self.w, self.h = width, height
        self.shadows = shadows
        if ambient and maps.ambient is not None:
            self.ambient = np.empty(maps.ambient.shape, dtype=np.float32)
            self.ambient_bound = np.empty(maps.ambient.shape[:2], dtype=np.float32)
            _ambient_and_bound(np.ascontiguousarray(maps.ambient, dtype=np.float32), self.ambient, self.ambient_bound)
        else:
            self.ambient = np.zeros((0, 0, 3), dtype=np.float32)
            self.ambient_bound = np.zeros((0, 0), dtype=np.float32)
        self.maps = maps
        wmono = np.array(REC709_LUMA)     # (the excess colour's monochrome, as relight()'s default)
        self.records = np.empty(maps.shape + (R_LEN,), dtype=np.float32)
        _pack_records(maps.normal, maps.albedo, maps.specular_colour, maps.lobe, maps.axis, wmono, self.records)
        if exposure is None:        # (the 99th percentile of the finite pixels' mean albedo at half the range)
            a = maps.albedo.mean(axis=2)
            a = a[np.isfinite(a)]
            exposure = 0.5 / max(float(np.percentile(a, 99)) if a.size else 1.0, 1e-4)
        self.exposure = exposure

    def render(self, light: np.ndarray, crop) -> np.ndarray:
        """A new (h, w, 3) uint8 frame, 8-bit sRGB."""
        out = np.empty((self.h, self.w, 3), dtype=np.uint8)
        _render_crop(*self._arguments(light, crop), out)
        return out

    def render_yuv420(self, light: np.ndarray, crop) -> np.ndarray:
        """The same frame as render's, for the encoder: a new (h * 3 // 2, w) uint8 planar BT.709 limited-range
        Y'CbCr 4:2:0 frame (_yuv420_pair; h and w even)."""
        out = np.empty((self.h * 3 // 2, self.w), dtype=np.uint8)
        _render_crop_yuv420(*self._arguments(light, crop), out)
        return out

    def _arguments(self, light, crop) -> tuple:
        """The render kernels' arguments for one frame, all but the output."""
        x, y, cw, ch = (float(v) for v in crop)     # (whole pixels or not: one compiled kernel)
        light = np.asarray(light, dtype=np.float64)
        vis, vidx, vw = self.maps.visibility_for(light[None, :], False, self.shadows)
        if vidx.shape[1] > 4:
            raise ValueError("the flyover weighs a light's visibility over its four nearest lamps at most")
        vsel = np.zeros((2, 4), dtype=np.int64)         # (byte, bit) of each lamp's level, and its weight: _level
        vwt = np.zeros(4, dtype=np.float32)
        for i, (k, wk) in enumerate(zip(vidx[0], vw[0])):
            vsel[0, i], vsel[1, i], vwt[i] = k // VIS_PER_BYTE, VIS_BITS * (k % VIS_PER_BYTE), wk / VIS_TOP
        sx, sy = cw / self.w, ch / self.h
        # Not magnified, an output pixel spans a source pixel or more, and the visibility of the nearest one is
        # as good as four interpolated (a shadow's edge stays within the pixel), at a quarter of the reads: the
        # bench's 1080p frames of the whole 10 MP fit in 61-77 instead of 72-99 ms (12 alternated runs).
        return (self.records, vis, vsel, vwt, sx >= 1.0 and sy >= 1.0, self.ambient, self.ambient_bound, x, y, sx,
                sy, light, self.exposure, SRGB8)


@njit(cache=True, inline="always")
def _yuv420_pair(pair, i, h, w, flat):
    """Rows 2i and 2i + 1 of an (h, w) frame, pair (2, w, 3) 8-bit R'G'B', into flat, the frame's planar Y'CbCr
    4:2:0 (FFmpeg's yuv420p layout: the Y' plane, then Cb and Cr at half size each): BT.709, limited range (Y'
    16-235, Cb, Cr 16-240), chroma from the mean of each 2x2 block; their Y' rows and row i of Cb and Cr. (Done
    here rather than by FFmpeg in the encoder's thread, whose default is BT.601 and untagged.)"""
    cb0 = h * w
    cr0 = cb0 + (h // 2) * (w // 2)
    for r in range(2):
        for j in range(w):
            y = (np.float32(16.5) + np.float32(0.1826) * pair[r, j, 0] + np.float32(0.6142) * pair[r, j, 1]
                 + np.float32(0.0620) * pair[r, j, 2])
            flat[(2 * i + r) * w + j] = np.uint8(y)
    for j in range(w // 2):
        # the block's sums of R', G', B' (0..1020): a quarter of the coefficients
        sr = np.float32(pair[0, 2 * j, 0] + pair[0, 2 * j + 1, 0] + pair[1, 2 * j, 0] + pair[1, 2 * j + 1, 0])
        sg = np.float32(pair[0, 2 * j, 1] + pair[0, 2 * j + 1, 1] + pair[1, 2 * j, 1] + pair[1, 2 * j + 1, 1])
        sb = np.float32(pair[0, 2 * j, 2] + pair[0, 2 * j + 1, 2] + pair[1, 2 * j, 2] + pair[1, 2 * j + 1, 2])
        flat[cb0 + i * (w // 2) + j] = np.uint8(np.float32(128.5) - np.float32(0.1006 / 4) * sr
                                                - np.float32(0.3386 / 4) * sg + np.float32(0.4392 / 4) * sb)
        flat[cr0 + i * (w // 2) + j] = np.uint8(np.float32(128.5) + np.float32(0.4392 / 4) * sr
                                                - np.float32(0.3989 / 4) * sg - np.float32(0.0403 / 4) * sb)


BT709 = 1           # FFmpeg's AVCOL_PRI_BT709 = AVCOL_TRC_BT709 = AVCOL_SPC_BT709
LIMITED_RANGE = 1   # AVCOL_RANGE_MPEG


def av_frame(yuv: np.ndarray):
    """A planar BT.709 limited-range Y'CbCr 4:2:0 frame (h * 3 // 2, w) uint8 (FrameRenderer.render_yuv420) as a
    PyAV yuv420p frame, tagged so."""
    import av
    frame = av.VideoFrame.from_ndarray(yuv, format="yuv420p")
    frame.colorspace, frame.color_range = BT709, LIMITED_RANGE
    frame.color_primaries, frame.color_trc = BT709, BT709
    return frame


def _encode(container, stream, frame):
    for packet in stream.encode(frame):
        container.mux(packet)


def write_flyover(maps: FittedMaps, keys: list[Key], out: Path, *, width=1920, height=1080, fps=30, step_deg=0.1,
                  crf=20, preset="ultrafast", shadows=True, ambient=True, progress=None) -> dict:
    """Encode the flyover to `out` (.mp4, H.264). Returns frames, seconds and frames per second."""
    import time

    import av

    out = Path(out)
    if width % 2 or height % 2:
        raise FitError(f"video size {width}x{height}: H.264 in 4:2:0 needs an even width and height")
    frames = trajectory(keys, maps.shape, step_deg, width / height)
    renderer = FrameRenderer(maps, width, height, shadows=shadows, ambient=ambient)
    t0 = time.perf_counter()
    with replacing(out, durable=False) as tmp:
        with av.open(str(tmp), "w") as container:
            stream = container.add_stream("libx264", rate=fps)
            stream.width, stream.height = width, height
            stream.pix_fmt = "yuv420p"
            stream.options = {"crf": str(crf), "preset": preset}
            cc = stream.codec_context
            cc.colorspace, cc.color_range, cc.color_primaries, cc.color_trc = BT709, LIMITED_RANGE, BT709, BT709
            # Render the next frame while the encoder (in its own thread) compresses this one.
            with ThreadPoolExecutor(1) as encoder:
                pending = None
                for i, (light, crop) in enumerate(frames):
                    frame = av_frame(renderer.render_yuv420(light, crop))
                    if pending is not None:
                        pending.result()
                    pending = encoder.submit(_encode, container, stream, frame)
                    if progress:
                        progress(i + 1, len(frames))
                if pending is not None:
                    pending.result()
            for packet in stream.encode():
                container.mux(packet)
    seconds = time.perf_counter() - t0
    return {"frames": len(frames), "seconds": round(seconds, 3), "fps": round(len(frames) / seconds, 2),
            "file": str(out)}
