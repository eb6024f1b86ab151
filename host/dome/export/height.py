"""Shape from the fitted normals: a height map by least-squares integration of the normals' gradient field, with
its metric scale from the camera model, written as a float TIFF, a 16-bit PNG preview and a mesh (PLY with the
albedo as vertex colour, and binary STL).

The integration solves the Poisson equation lap(z) = div(p, q) with Neumann boundaries by the discrete cosine
transform (Simchony, Chellappa & Shao 1990): the least-squares surface of the gradient field, with no assumption
that the surface repeats across the image's edges (Frankot-Chellappa's FFT would). Gradients come from the normals
as p = -nx / nz, q = -ny / nz, in mm per mm; pixels with no fit (valid = 0) or normals too grazing to trust
(nz < min_nz) contribute no gradient, so the surface bridges them smoothly. The height is relative: it is set so
that the median of the image's border pixels (the baseplate, for an object that does not fill the view) is 0.
The pixel pitch is that of the baseplate seen by the camera (height above it over fx): an orthographic reading
of a perspective view, off by the object's height over the camera's, a fraction of a percent in a 1 m dome.

method "robust" (for reliefs with steps): the same least squares with a weight per pixel pair, reweighted
(iteratively reweighted least squares, a Cauchy M-estimator as in Agrawal, Raskar & Chellappa 2006 and Durou et
al. 2009): where the normals' gradient disagrees with the surface found so far by more than `tau` (a wall the
normals barely see, a cast shadow's wrong normals), that pair's weight falls as 1 / (1 + (r / tau)^2), so the
error stays at the step instead of bending the flats around it. Solved by conjugate gradients (scipy.sparse) from
the Poisson surface; slower (minutes at 10 MP) and still unable to see a wall no normal points at.
"""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

MIN_NZ = 0.1          # normals flatter than this (84 deg from the view) give no gradient


METHODS = ("poisson", "robust")
ROBUST_ITERATIONS = 4
ROBUST_TAU = 0.05     # the reweighting's scale, in pixel pitches of height per pixel (a 3 deg slope error)


def _gradients(normals: np.ndarray, pixel_mm: float, valid, min_nz: float):
    """(gx, gy, ok): the height's change per pixel right and down (mm) of (.., 3) normals, and where they give one
    (fitted, finite, nz > min_nz); 0 elsewhere."""
    n = np.asarray(normals, dtype=np.float32)
    nz = n[..., 2]
    ok = np.isfinite(n).all(axis=-1) & (nz > min_nz)
    if valid is not None:
        ok &= np.asarray(valid) > 0
    safe = np.where(ok, nz, 1.0)
    gx = np.where(ok, -n[..., 0] / safe, 0.0).astype(np.float32) * np.float32(pixel_mm)   # dz per column (x right)
    gy = np.where(ok, n[..., 1] / safe, 0.0).astype(np.float32) * np.float32(pixel_mm)    # dz per row (rows go down)
    return gx, gy, ok


def _pair_steps(gx: np.ndarray, gy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p, q), in place of (gx, gy): the height step from each pixel to the next one right (p, last column 0) and
    down (q, last row 0), read as the mean gradient of the two pixels."""
    gx[:, :-1] += gx[:, 1:]
    gx[:, :-1] *= np.float32(0.5)
    gx[:, -1] = 0
    gy[:-1] += gy[1:]
    gy[:-1] *= np.float32(0.5)
    gy[-1] = 0
    return gx, gy


def _pair_weights(ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wp, wq): 1 where both pixels of a right (down) pair give a gradient."""
    wp, wq = np.zeros(ok.shape, np.float32), np.zeros(ok.shape, np.float32)
    wp[:, :-1] = ok[:, :-1] & ok[:, 1:]
    wq[:-1, :] = ok[:-1, :] & ok[1:, :]
    return wp, wq


def integrate_normals(normals: np.ndarray, pixel_mm: float, valid: np.ndarray | None = None,
                      min_nz: float = MIN_NZ, method: str = "poisson") -> np.ndarray:
    """(H, W) float32 height in mm from (H, W, 3) unit normals (x image right, y image top, z up); pixel_mm: the
    pixel pitch on the surface; valid (H, W): where the normals were fitted (default: everywhere finite);
    method: "poisson" or "robust" (see the module's docstring)."""
    if method not in METHODS:
        raise ValueError(f"height method {method!r}: one of {', '.join(METHODS)}")
    return integrate_gradients(*_gradients(normals, pixel_mm, valid, min_nz), pixel_mm, method)


def integrate_gradients(gx: np.ndarray, gy: np.ndarray, ok: np.ndarray, pixel_mm: float,
                        method: str = "poisson") -> np.ndarray:
    """integrate_normals from the gradients (_gradients; gx and gy are overwritten): (H, W) float32 mm."""
    p, q = _pair_steps(gx, gy)
    z = _poisson(p, q)
    if method == "robust":
        z = _robust(z, p, q, *_pair_weights(ok), ROBUST_TAU * pixel_mm)
    border = np.concatenate([z[0], z[-1], z[:, 0], z[:, -1]])
    z -= np.float32(np.median(border))
    return z


def _poisson(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The least-squares surface of the pair steps p, q (none across the last column and row: the Neumann
    boundary): their divergence, the Laplacian the DCT inverts."""
    from scipy import fft

    div = p.copy()
    div[:, 1:] -= p[:, :-1]
    div += q
    div[1:, :] -= q[:-1, :]
    H, W = div.shape
    d = fft.dctn(div, type=2, norm="ortho", workers=-1, overwrite_x=True)
    del div
    wy = 2.0 * np.cos(np.pi * np.arange(H, dtype=np.float32) / H) - 2.0
    wx = 2.0 * np.cos(np.pi * np.arange(W, dtype=np.float32) / W) - 2.0
    for y0 in range(0, H, 256):                   # (in row blocks: no (H, W) array of denominators)
        den = wy[y0:y0 + 256, None] + wx[None, :]
        if y0 == 0:
            den[0, 0] = 1.0                        # (the constant term, set to 0: the height's gauge)
        d[y0:y0 + 256] /= den
    d[0, 0] = 0.0
    return fft.idctn(d, type=2, norm="ortho", workers=-1, overwrite_x=True).astype(np.float32, copy=False)


def _robust(z: np.ndarray, p: np.ndarray, q: np.ndarray, wp: np.ndarray, wq: np.ndarray, tau: float) -> np.ndarray:
    """Iteratively reweighted least squares from z: each pair's weight (wp, wq: 1 or 0 to begin with) times
    1 / (1 + (r / tau)^2) of its residual r, then the weighted normal equations solved by conjugate gradients."""
    from scipy import sparse
    from scipy.sparse.linalg import cg

    H, W = z.shape
    idx = np.arange(H * W).reshape(H, W)
    # the pair operator D: one row per right pair and per down pair, z[j] - z[i]
    ri = np.concatenate([idx[:, :-1].ravel(), idx[:-1, :].ravel()])
    rj = np.concatenate([idx[:, 1:].ravel(), idx[1:, :].ravel()])
    g = np.concatenate([p[:, :-1].ravel(), q[:-1, :].ravel()]).astype(np.float64)
    w0 = np.concatenate([wp[:, :-1].ravel(), wq[:-1, :].ravel()]).astype(np.float64)
    m = len(g)
    D = sparse.csr_matrix((np.concatenate([-np.ones(m), np.ones(m)]),
                           (np.concatenate([np.arange(m), np.arange(m)]), np.concatenate([ri, rj]))),
                          shape=(m, H * W))
    x = z.ravel().astype(np.float64)
    for _ in range(ROBUST_ITERATIONS):
        r = D @ x - g
        w = w0 / (1 + (r / tau) ** 2) + 1e-6              # (a little weight everywhere: one connected surface)
        A = (D.T @ sparse.diags(w) @ D).tocsr()
        b = D.T @ (w * g)
        M = sparse.diags(1 / np.maximum(A.diagonal(), 1e-12))
        x, _ = cg(A, b, x0=x, M=M, rtol=1e-6, maxiter=2000)
    return x.reshape(H, W).astype(np.float32)


def pixel_pitch_mm(camera: dict | None) -> float:
    """mm per pixel on the baseplate (z = 0) for a camera looking down; 1 without a camera model."""
    if not camera or "fx" not in camera or "position_mm" not in camera:
        return 1.0
    return float(camera["position_mm"][2] / camera["fx"])


def write_ply(path: Path, height: np.ndarray, pixel_mm: float, colour: np.ndarray | None = None, step: int = 1,
              colour_step: int | None = None):
    """A binary little-endian PLY mesh of the height map, every `step`-th pixel a vertex (x right, y up, z the
    height, mm; origin at the image's centre), two triangles per grid cell; colour (H, W, 3) in [0, 1] sRGB, or
    already taken every step-th pixel (colour_step=1)."""
    z = height[::step, ::step]
    h, w = z.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    cx, cy = (height.shape[1] - 1) / 2, (height.shape[0] - 1) / 2
    verts = np.stack([(xs * step - cx) * pixel_mm, (cy - ys * step) * pixel_mm, z], axis=-1).reshape(-1, 3)
    faces = _grid_faces(h, w)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colour is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    v = np.empty(len(verts), dtype=fields)
    v["x"], v["y"], v["z"] = verts[:, 0], verts[:, 1], verts[:, 2]
    if colour is not None:
        cs = step if colour_step is None else colour_step
        c = np.clip(colour[::cs, ::cs].reshape(-1, 3) * 255 + 0.5, 0, 255).astype(np.uint8)
        v["red"], v["green"], v["blue"] = c[:, 0], c[:, 1], c[:, 2]
    f = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"], f["i"] = 3, faces
    header = ["ply", "format binary_little_endian 1.0", "comment dome height map (mm)", f"element vertex {len(v)}",
              "property float x", "property float y", "property float z"]
    if colour is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    with open(path, "wb") as out:
        out.write(("\n".join(header) + "\n").encode())
        out.write(v.tobytes())
        out.write(f.tobytes())


def write_stl(path: Path, height: np.ndarray, pixel_mm: float, step: int = 1):
    """A binary STL of the same mesh (no colour: STL has none)."""
    z = height[::step, ::step]
    h, w = z.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    cx, cy = (height.shape[1] - 1) / 2, (height.shape[0] - 1) / 2
    verts = np.stack([(xs * step - cx) * pixel_mm, (cy - ys * step) * pixel_mm, z], axis=-1).reshape(-1, 3)
    tri = verts[_grid_faces(h, w)]                                     # (F, 3, 3)
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    rec = np.zeros(len(tri), dtype=[("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    rec["n"], rec["v"] = nrm, tri
    with open(path, "wb") as out:
        out.write(b"dome height map (mm)".ljust(80, b" "))
        out.write(struct.pack("<I", len(rec)))
        out.write(rec.tobytes())


def _grid_faces(h: int, w: int) -> np.ndarray:
    """(2 (h-1)(w-1), 3) vertex indices, counter-clockwise seen from above (+z)."""
    i = np.arange(h * w, dtype=np.int32).reshape(h, w)
    a, b, c, d = i[:-1, :-1], i[:-1, 1:], i[1:, :-1], i[1:, 1:]      # a b / c d, rows going down (y decreasing)
    return np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])


MESH_VERTICES = 1_000_000     # the mesh's vertex budget: every step-th pixel, step chosen to stay under it


def write_height_export(fit_dir: Path, out: Path, *, mesh_vertices: int = MESH_VERTICES,
                        method: str = "poisson") -> dict:
    """From a fit folder: out/height.tif (float32 mm), height_preview.png (16-bit, the height's range stretched),
    height.ply (with the albedo as sRGB vertex colour) and height.stl; returns what was written and the scale."""
    import json

    from .. import stack as st
    from ..atomic import atomic_write_json, replacing
    from .sources import FitMaps

    if method not in METHODS:
        raise ValueError(f"height method {method!r}: one of {', '.join(METHODS)}")
    manifest = json.loads((Path(fit_dir) / "fit.json").read_text())
    camera = (manifest.get("geometry") or {}).get("camera")
    pitch = pixel_pitch_mm(camera)
    maps = FitMaps(fit_dir, ("normals", "valid", "albedo"))
    try:
        H, W = maps.height, maps.width
        step = max(1, int(np.ceil(np.sqrt(H * W / mesh_vertices))))
        gx, gy = np.empty((H, W), np.float32), np.empty((H, W), np.float32)
        ok = np.empty((H, W), bool)
        albedo = []                                             # (the mesh's pixels only)
        for y0, y1, m in maps.strips():                         # (the maps strip by strip: no whole normal map)
            gx[y0:y1], gy[y0:y1], ok[y0:y1] = _gradients(m["normals"], pitch, m["valid"][..., 0], MIN_NZ)
            first = -y0 % step
            albedo.append(m["albedo"][first::step, ::step])
    finally:
        maps.close()
    height = integrate_gradients(gx, gy, ok, pitch, method)
    del gx, gy, ok
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    st.write_image(out / "height.tif", height, "float", attributes={"dome:units": "mm", "dome:pixel_mm": pitch})
    lo, hi = float(height.min()), float(height.max())
    st.write_image(out / "height_preview.png", (height - lo) / max(hi - lo, 1e-9), "uint16")
    albedo = np.concatenate(albedo)
    colour = st.linear_to_srgb(np.clip(albedo / max(float(np.percentile(albedo, 99.5)), 1e-9), 0, 1))
    with replacing(out / "height.ply") as tmp:
        write_ply(tmp, height, pitch, colour, step, colour_step=1)
    with replacing(out / "height.stl") as tmp:
        write_stl(tmp, height, pitch, step)
    info = {"pixel_mm": pitch, "method": method, "mesh_step": step, "height_range_mm": [lo, hi],
            "camera": camera is not None, "files": ["height.tif", "height_preview.png", "height.ply", "height.stl"]}
    atomic_write_json(out / "height.json", info)
    return info
