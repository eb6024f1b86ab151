"""Leave-one-out relighting: fit without lamp k, render lamp k, compare with the photograph (PSNR and SSIM on
the sRGB-encoded images) — for this module's model (with and without its cast shadows, with and without its
ambient floor) and, as references, a plain PTM (6 terms) and HSH (order 2, 9 terms) fitted per pixel and channel
to the same images by least squares with far light."""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from scipy.special import lpmv
from skimage.metrics import structural_similarity

from .. import stack as st
from ..colour import REC709_LUMA
from .params import FitParams
from .pipeline import fit_stack
from .relight import load_maps, relight


def ptm_basis(d: np.ndarray) -> np.ndarray:
    """(K, 6) PTM terms lu^2, lv^2, lu*lv, lu, lv, 1 of unit directions (K, 3)."""
    u, v = d[:, 0], d[:, 1]
    return np.stack([u * u, v * v, u * v, u, v, np.ones_like(u)], axis=1)


def hsh_basis(d: np.ndarray, order: int = 3) -> np.ndarray:
    """(K, order^2) hemispherical harmonics (shifted associated Legendre in cos(theta), cos/sin(m phi)); the
    normalisation is left out (it only scales the least-squares coefficients)."""
    theta = np.arccos(np.clip(d[:, 2], -1, 1))
    phi = np.arctan2(d[:, 1], d[:, 0])
    x = 2 * np.cos(theta) - 1
    cols = []
    for l in range(order):
        for m in range(-l, l + 1):
            p = lpmv(abs(m), l, x)
            cols.append(p * (np.cos(m * phi) if m > 0 else np.sin(-m * phi) if m < 0 else 1.0))
    return np.stack(cols, axis=1)


def basis_relight(images: np.ndarray, dirs: np.ndarray, target: np.ndarray, basis) -> np.ndarray:
    """Fit images (K, H, W, 3) at dirs (K, 3) with `basis`, evaluate at target (3,): (H, W, 3)."""
    B = basis(dirs)
    coef, *_ = np.linalg.lstsq(B, images.reshape(len(dirs), -1), rcond=None)
    return (basis(target[None, :]) @ coef).reshape(images.shape[1:]).astype(np.float32)


def psnr_ssim(pred_lin: np.ndarray, ref_lin: np.ndarray, mask: np.ndarray | None = None) -> tuple[float, float]:
    """PSNR (dB) and SSIM of two linear RGB images compared as sRGB in [0, 1]."""
    a, b = st.linear_to_srgb(pred_lin), st.linear_to_srgb(ref_lin)
    sel = mask if mask is not None else np.ones(a.shape[:2], bool)
    mse = float(((a - b) ** 2)[sel].mean())
    psnr = 10 * np.log10(1.0 / max(mse, 1e-12))
    w = np.array(REC709_LUMA, dtype=np.float32)
    ssim = structural_similarity((a * w).sum(-1), (b * w).sum(-1), data_range=1.0)
    return psnr, float(ssim)


def leave_one_out(source, lamps: list[int], params: FitParams | None = None, progress=None) -> list[dict]:
    """Per left-out lamp: PSNR and SSIM of this model (with the cast shadows its visibility map carries from the
    neighbouring lamps, and without: model_noshadow; with its ambient floor, and without: model_noambient), PTM
    and HSH against the photograph."""
    stack = source if isinstance(source, st.Stack) else st.open_stack(source)
    images = np.stack([stack.read(i) for i in range(len(stack.images))])
    dirs = stack.directions()
    pos = stack.positions_mm()
    results = []
    with tempfile.TemporaryDirectory(prefix="dome-loo-") as tmp:
        for j, lamp in enumerate(lamps):
            i = stack.lamp_indices.index(lamp)
            out = Path(tmp) / f"without{lamp}"
            fit_stack(stack, out, params, exclude=[lamp])
            maps = load_maps(out)
            near = maps.manifest["geometry"]["near"]
            light = pos[i] if near else dirs[i]
            gain = np.array([stack.lamp(lamp).gain or (1.0, 1.0, 1.0)])
            model = relight(maps, light[None, :], near, gain)
            unshadowed = relight(maps, light[None, :], near, gain, shadows=False)
            unfloored = relight(maps, light[None, :], near, gain, ambient=False)
            keep = np.arange(len(stack.images)) != i
            ptm = basis_relight(images[keep], dirs[keep], dirs[i], ptm_basis)
            hsh = basis_relight(images[keep], dirs[keep], dirs[i], hsh_basis)
            row = {"lamp": lamp}
            for name, img in (("model", model), ("model_noshadow", unshadowed), ("model_noambient", unfloored),
                              ("ptm", ptm), ("hsh", hsh)):
                p, s = psnr_ssim(img, images[i])
                row[f"{name}_psnr"], row[f"{name}_ssim"] = round(p, 3), round(s, 4)
            results.append(row)
            if progress:
                progress(j + 1, len(lamps))
    return results
