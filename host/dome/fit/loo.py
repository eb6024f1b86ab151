"""Leave-one-out relighting: fit without lamp k, render lamp k, compare with the photograph (PSNR and SSIM on
the sRGB-encoded images) — for this module's model (with and without its cast shadows, with and without its
ambient floor) and, as references, a plain PTM (6 terms) and HSH (order 2, 9 terms) fitted per pixel and channel
to the same images by least squares with far light, and relight's RBF (its default basis: Gaussian blending over
the light directions, uncompressed and with its 9 PCA planes). A lamp on the rim of the lights' hull is an
extrapolation for every method; one inside it, an interpolation."""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull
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


RBF_SIGMA = 0.125          # relight's default Gaussian width over unit light directions (relight-cli -S)
RBF_MIN_WEIGHT = 0.001     # relight drops lights whose normalised weight is below this, and renormalises


def rbf_weights(dirs: np.ndarray, target: np.ndarray, sigma: float = RBF_SIGMA) -> np.ndarray:
    """(K,) relight's RBF weights of the sample lights dirs (K, 3) at the unit direction target (3,): Gaussians
    exp(-|target - d|^2 / sigma^2), normalised, those under RBF_MIN_WEIGHT dropped and the rest renormalised."""
    w = np.exp(-np.sum((dirs - target) ** 2, axis=1) / sigma ** 2)
    w = w / w.sum() if w.sum() > 0 else np.full(len(dirs), 1.0 / len(dirs))
    w = np.where(w > RBF_MIN_WEIGHT, w, 0.0)
    return w / w.sum()


def rbf_relight(images: np.ndarray, dirs: np.ndarray, target: np.ndarray, sigma: float = RBF_SIGMA,
                planes: int | None = None, sample_pixels: int = 200_000, seed: int = 0) -> np.ndarray:
    """relight's RBF relighting (its default basis): the images (K, H, W, 3) at dirs (K, 3) blended with
    rbf_weights at target (3,) -> (H, W, 3). planes: as relight compresses them, each pixel's K x 3 values
    projected on the first `planes` principal components of the pixels' records (its mean per lamp and channel
    kept; components from at most sample_pixels pixels); None: uncompressed."""
    K, H, W, _ = images.shape
    w = rbf_weights(dirs / np.linalg.norm(dirs, axis=1, keepdims=True), target / np.linalg.norm(target), sigma)
    if planes is None:
        return np.tensordot(w, images, axes=1).astype(np.float32)
    X = images.transpose(1, 2, 0, 3).reshape(H * W, K * 3).astype(np.float64)   # relight's record: lamp-major RGB
    mean = X.mean(axis=0)
    rows = np.random.default_rng(seed).choice(H * W, size=min(sample_pixels, H * W), replace=False)
    _, _, vt = np.linalg.svd(X[rows] - mean, full_matrices=False)
    V = vt[:planes].T                                             # (K*3, planes), unit columns
    coef = (X - mean) @ V                                         # (H*W, planes)
    wk = np.repeat(w, 3).reshape(K, 3)                            # (weights per lamp, for each channel)
    base = (mean.reshape(K, 3) * wk).sum(axis=0)                  # (3,)
    basis = (V.reshape(K, 3, planes) * wk[..., None]).sum(axis=0)  # (3, planes)
    return (base + coef @ basis.T).reshape(H, W, 3).astype(np.float32)


def psnr_ssim(pred_lin: np.ndarray, ref_lin: np.ndarray, mask: np.ndarray | None = None) -> tuple[float, float]:
    """PSNR (dB) and SSIM of two linear RGB images compared as sRGB in [0, 1]."""
    a, b = st.linear_to_srgb(pred_lin), st.linear_to_srgb(ref_lin)
    sel = mask if mask is not None else np.ones(a.shape[:2], bool)
    mse = float(((a - b) ** 2)[sel].mean())
    psnr = 10 * np.log10(1.0 / max(mse, 1e-12))
    w = np.array(REC709_LUMA, dtype=np.float32)
    ssim = structural_similarity((a * w).sum(-1), (b * w).sum(-1), data_range=1.0)
    return psnr, float(ssim)


def hull_rim(dirs: np.ndarray) -> set[int]:
    """Indices of the lights (K, 3) on the rim of their hull seen from above (the vertices of the convex hull of
    their x, y): left out, each lies outside the others' hull, so relighting it extrapolates."""
    return {int(i) for i in ConvexHull(dirs[:, :2]).vertices}


def leave_one_out(source, lamps: list[int], params: FitParams | None = None, progress=None) -> list[dict]:
    """Per left-out lamp: PSNR and SSIM of this model (with the cast shadows its visibility map carries from the
    neighbouring lamps, and without: model_noshadow; with its ambient floor, and without: model_noambient), PTM,
    HSH and relight's RBF (rbf uncompressed, rbf9 with 9 planes) against the photograph; `rim`: whether the lamp is
    on the rim of the lights' hull (hull_rim)."""
    stack = source if isinstance(source, st.Stack) else st.open_stack(source)
    images = np.stack([stack.read(i) for i in range(len(stack.images))])
    dirs = stack.directions()
    pos = stack.positions_mm()
    results = []
    rim = hull_rim(dirs)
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
            rbf = rbf_relight(images[keep], dirs[keep], dirs[i])
            rbf9 = rbf_relight(images[keep], dirs[keep], dirs[i], planes=9)
            row = {"lamp": lamp, "rim": i in rim}
            for name, img in (("model", model), ("model_noshadow", unshadowed), ("model_noambient", unfloored),
                              ("ptm", ptm), ("hsh", hsh), ("rbf", rbf), ("rbf9", rbf9)):
                p, s = psnr_ssim(img, images[i])
                row[f"{name}_psnr"], row[f"{name}_ssim"] = round(p, 3), round(s, 4)
            results.append(row)
            if progress:
                progress(j + 1, len(lamps))
    return results
