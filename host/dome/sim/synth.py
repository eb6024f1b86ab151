"""Synthetic stacks with ground truth: a metallic relief (and optionally chrome spheres and a matte fiducial) on the
baseplate of a dome, rendered under each lamp with near light.

Units and axes are the dome frame's: millimetres, origin at the centre of the baseplate, z up toward the camera,
x to image right, y to image top. Everything is deterministic from `seed`.

Reflectance (per channel c, lamp k, surface point p with normal n, unit light l, unit view v):

    I_c = E_k * (R / d_k)^2 * [ max(l.n, 0) * A_c  +  specular_c ]        (0 in cast shadow)

with d_k the distance from p to lamp k, R the dome radius (so a lamp at the dome's radius gives E_k), A the diffuse
albedo. The specular term is either the fitting model's lobe, f(w) = pa / (1 + (w/ps)^2) + fa*w + fs with w the
angle in degrees between l and the mirror direction of v about n, applied as
``specular_c = max(l.n,0) * mean(A) * (f(w) - 1) * S_c / mean(S)`` (so the monochrome quotient I / (A l.n) is
exactly f(w)), or a heavy-tailed GGX microfacet lobe (``lobe="ggx"``) that the fitter does not assume.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from .. import stack as st
from ..nominal import DomeGeometry  # noqa: F401  (re-exported: scenes are built with it)
from .brdf import Material


# ---------------------------------------------------------------------------------------------- geometry
@dataclass
class CameraModel:
    width: int = 320
    height: int = 240
    height_mm: float = 560.0        # projection centre above the baseplate (the dome's pole, plus the lens)
    field_mm: float = 80.0          # width of the field of view at the baseplate
    shift_px: tuple = (0.0, 0.0)    # the principal point moved by (right, down) px: the image of a camera moved

    @property
    def fx(self) -> float:
        return self.width * self.height_mm / self.field_mm

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2 + self.shift_px[0]

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2 + self.shift_px[1]

    def as_manifest(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fx, "cx": self.cx,
                "cy": self.cy, "position_mm": [0.0, 0.0, self.height_mm], "distortion": [0, 0, 0, 0, 0]}

    def rays(self) -> np.ndarray:
        """(H, W, 3) unit ray directions from the projection centre through each pixel (pointing down)."""
        r, c = np.mgrid[0:self.height, 0:self.width].astype(np.float64)
        d = np.stack([(c - self.cx) / self.fx, -(r - self.cy) / self.fx, -np.ones_like(r)], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def project(self, p: np.ndarray) -> np.ndarray:
        """(..., 3) points in mm -> (..., 2) pixel (col, row)."""
        z = self.height_mm - p[..., 2]
        return np.stack([self.cx + self.fx * p[..., 0] / z, self.cy - self.fx * p[..., 1] / z], axis=-1)


# ---------------------------------------------------------------------------------------------- the object
@dataclass
class Relief:
    """A coin-like metallic relief: a disc with a raised rim, a face-like boss and fine engraving; a gold ring
    around a silver centre (the bimetallic coin of the real captures, synthesised)."""

    radius_mm: float = 28.0
    inner_radius_mm: float = 15.0
    base_mm: float = 1.0
    rim_mm: float = 0.8
    boss_mm: float = 1.2
    engraving_mm: float = 0.12
    gold_albedo: tuple = (0.20, 0.14, 0.05)
    silver_albedo: tuple = (0.12, 0.12, 0.12)
    gold_specular: tuple = (1.00, 0.78, 0.34)
    silver_specular: tuple = (0.95, 0.95, 0.95)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        r = np.hypot(x, y)
        inside = r < self.radius_mm
        h = self.base_mm * _smoothstep(self.radius_mm + 0.6, self.radius_mm - 0.6, r)
        h = h + self.rim_mm * np.exp(-((r - (self.radius_mm - 1.8)) / 0.9) ** 2) * inside
        h = h + self.boss_mm * np.exp(-((x - 4.0) ** 2 + (y + 2.0) ** 2) / 45.0)
        h = h + 0.5 * self.boss_mm * np.exp(-((x + 7.0) ** 2 / 6.0 + (y - 6.0) ** 2 / 14.0))
        ring = (r > self.inner_radius_mm + 1.0) & (r < self.radius_mm - 3.0)
        h = h + self.engraving_mm * (np.sin(2 * np.pi * x / 2.2) * np.sin(2 * np.pi * y / 2.9)) * ring
        h = h + self.engraving_mm * np.cos(2 * np.pi * r / 1.6) * (r < self.inner_radius_mm - 1.0)
        return h

    def materials(self, x, y):
        """(albedo (..., 3), specular colour (..., 3), object mask (...)) at (x, y)."""
        r = np.hypot(x, y)
        gold = (r >= self.inner_radius_mm)[..., None]
        albedo = np.where(gold, self.gold_albedo, self.silver_albedo)
        spec = np.where(gold, self.gold_specular, self.silver_specular)
        return albedo, spec, r < self.radius_mm


@dataclass
class SteppedRelief(Relief):
    """Terraces with steep walls, for what smooth integration cannot hold: the disc (base_mm high), a square
    plateau step_mm above it and a square well sunk step_mm / 2 into that, each wall wall_mm wide per mm of step
    (0.3: about 73 degrees, seen by the normals across a pixel or two). No engraving, rim or boss."""
    step_mm: float = 1.0
    wall_mm: float = 0.3
    plateau_mm: float = 9.0          # the plateau's half side; centred at (3, -2) mm
    well_mm: float = 3.5             # the well's half side
    rim_mm: float = 0.0
    boss_mm: float = 1.0             # (only the cast-shadow march's ceiling: base + rim + boss + 0.3)
    engraving_mm: float = 0.0

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        r = np.hypot(x, y)
        w = self.wall_mm
        h = self.base_mm * _smoothstep(self.radius_mm + w * self.base_mm / 2, self.radius_mm - w * self.base_mm / 2, r)
        sq = np.maximum(np.abs(x - 3.0), np.abs(y + 2.0))
        h = h + self.step_mm * _smoothstep(self.plateau_mm + w * self.step_mm / 2,
                                           self.plateau_mm - w * self.step_mm / 2, sq)
        half = self.step_mm / 2
        return h - half * _smoothstep(self.well_mm + w * half / 2, self.well_mm - w * half / 2, sq)


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


@dataclass
class CapRelief(Relief):
    """A spherical cap of footprint radius_mm and height cap_mm on the baseplate (a ball's normals, from flat at the
    top to steep at the edge); no rim, boss or engraving."""
    radius_mm: float = 20.0
    cap_mm: float = 12.0
    base_mm: float = 12.0            # (the cast-shadow march's ceiling: base + rim + boss + 0.3)
    rim_mm: float = 0.0
    boss_mm: float = 0.0
    engraving_mm: float = 0.0

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        big = (self.radius_mm ** 2 + self.cap_mm ** 2) / (2 * self.cap_mm)      # the sphere's radius
        r2 = x * x + y * y
        return np.maximum(np.sqrt(np.maximum(big * big - r2, 0.0)) - (big - self.cap_mm), 0.0)


@dataclass
class Lobe:
    kind: str = "lorentzian"        # "lorentzian" (the fitting model), "ggx" (heavy-tailed), "brdf" (material's
                                    # own model, sim/brdf.py: the object's whole reflectance), or "none"
    pa: float = 40.0                # Lorentzian peak height (quotient units)
    ps: float = 6.0                 # Lorentzian half width, degrees
    fa: float = -0.002              # linear flank slope, per degree
    fs: float = 1.0                 # flank offset
    ggx_alpha: float = 0.12         # GGX roughness
    ggx_ks: float = 0.8             # GGX specular scale
    material: Material | None = None    # kind "brdf": the object's reflectance (the baseplate stays Lambertian)


def lobe_quotient(w_deg: np.ndarray, lobe: Lobe) -> np.ndarray:
    """The fitting model's f(w) = pa / (1 + (w/ps)^2) + fa*w + fs."""
    return lobe.pa / (1.0 + (w_deg / lobe.ps) ** 2) + lobe.fa * w_deg + lobe.fs


@dataclass
class Scene:
    dome: DomeGeometry = field(default_factory=DomeGeometry)
    camera: CameraModel = field(default_factory=CameraModel)
    relief: Relief = field(default_factory=Relief)
    lobe: Lobe = field(default_factory=Lobe)
    baseplate_albedo: float = 0.18
    spheres: list = field(default_factory=list)   # [(x, y, radius_mm)] chrome balls resting on the baseplate
    fiducial: tuple | None = None                  # (x, y, size_mm, squares): a matte checkerboard
    lamp_jitter_mm: float = 0.0                    # true lamp positions = nominal + uniform(-j, j) per axis
    lamp_positions_mm: list | None = None          # or exactly these (e.g. a calibration scene's true lamps)
    intensity_spread: float = 0.0                  # lamp energies = 1 + uniform(-s, s)
    cast_shadows: bool = True
    noise: bool = True
    full_well_e: float = 15000.0
    read_noise: float = 0.0015
    exposure: float = 1.0                          # scales everything; saturation at 1.0
    beam_tilt: float = 0.0                         # each lamp's beam falls off by this share across the field,
                                                   # brighter on its own side (0.2: the 20 %)
    beam_grid: tuple | None = None                 # (rows, cols): write each lamp's beam over the image as a grid
                                                   # in stack.json (as a white-card calibration would measure it)
    seed: int = 1


# ---------------------------------------------------------------------------------------------- rendering
def _surface(scene: Scene):
    """Per-pixel surface: points (H, W, 3) mm, normals (H, W, 3), albedo, specular colour, object mask,
    sphere mask, and which sphere (or -1)."""
    cam = scene.camera
    rays = cam.rays()
    centre = np.array([0.0, 0.0, cam.height_mm])
    # The relief (and the baseplate, height 0) as a height field: iterate the ray/height-field intersection.
    z = np.zeros(rays.shape[:2])
    for _ in range(4):
        t = (z - cam.height_mm) / rays[..., 2]
        x, y = centre[0] + t * rays[..., 0], centre[1] + t * rays[..., 1]
        z = scene.relief.height(x, y)
    pts = np.stack([x, y, z], axis=-1)
    eps = 0.01
    hx = (scene.relief.height(x + eps, y) - scene.relief.height(x - eps, y)) / (2 * eps)
    hy = (scene.relief.height(x, y + eps) - scene.relief.height(x, y - eps)) / (2 * eps)
    normals = np.stack([-hx, -hy, np.ones_like(hx)], axis=-1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    albedo, spec, mask = scene.relief.materials(x, y)
    albedo = np.where(mask[..., None], albedo, scene.baseplate_albedo)
    if scene.fiducial is not None:
        fx, fy, size, n = scene.fiducial
        u, v = (x - fx) / size * n, (y - fy) / size * n
        inside = (u >= 0) & (u < n) & (v >= 0) & (v < n) & ~mask
        checker = ((np.floor(u) + np.floor(v)) % 2 == 0)
        albedo = np.where((inside & checker)[..., None], 0.85, np.where((inside & ~checker)[..., None], 0.04, albedo))
    sphere_id = -np.ones(rays.shape[:2], dtype=int)
    best_t = np.full(rays.shape[:2], np.inf)
    for i, (sx, sy, sr) in enumerate(scene.spheres):
        c = np.array([sx, sy, sr])
        oc = centre - c
        b = np.einsum("hwk,k->hw", rays, oc)
        disc = b * b - (oc @ oc - sr * sr)
        t = -b - np.sqrt(np.where(disc > 0, disc, np.nan))
        hit = (disc > 0) & (t < best_t)
        best_t = np.where(hit, t, best_t)
        sphere_id = np.where(hit, i, sphere_id)
    on_sphere = sphere_id >= 0
    if on_sphere.any():
        sp = centre + best_t[..., None] * rays
        cs = np.array([[sx, sy, sr] for sx, sy, sr in scene.spheres])[np.maximum(sphere_id, 0)]
        sn = (sp - cs) / np.array([s[2] for s in scene.spheres])[np.maximum(sphere_id, 0)][..., None]
        pts = np.where(on_sphere[..., None], sp, pts)
        normals = np.where(on_sphere[..., None], sn, normals)
        mask = mask & ~on_sphere
    return pts, normals, albedo, spec, mask, sphere_id


class HeightGrid:
    """The relief sampled once on a regular grid (0.05 mm) for fast bilinear look-ups while marching shadows."""

    def __init__(self, relief: Relief, step_mm: float = 0.05):
        self.r = relief.radius_mm + 2.0
        self.step = step_mm
        n = int(2 * self.r / step_mm) + 1
        g = -self.r + step_mm * np.arange(n)
        self.h = relief.height(g[None, :], g[:, None])  # rows: y, cols: x
        self.h32 = self.h.astype(np.float32)
        self.n = n

    def __call__(self, x, y):
        u = np.clip((x + self.r) / self.step, 0, self.n - 1.001)
        v = np.clip((y + self.r) / self.step, 0, self.n - 1.001)
        i, j = v.astype(int), u.astype(int)
        fu, fv = u - j, v - i
        h = self.h
        return ((h[i, j] * (1 - fu) + h[i, j + 1] * fu) * (1 - fv) + (h[i + 1, j] * (1 - fu) + h[i + 1, j + 1] * fu) * fv)


def _cast_shadow(scene: Scene, grid: HeightGrid, pts: np.ndarray, lamp: np.ndarray, steps: int = 32) -> np.ndarray:
    """(H, W) True where the relief blocks the straight line from the surface point to the lamp.

    Only points over the relief are marched, in float32 with nearest-cell look-ups (0.05 mm cells)."""
    top = scene.relief.base_mm + scene.relief.rim_mm + scene.relief.boss_mm + 0.3
    flat = pts.reshape(-1, 3)
    cand = np.flatnonzero(np.hypot(flat[:, 0], flat[:, 1]) < grid.r)
    p = flat[cand].astype(np.float32)
    d = (lamp.astype(np.float32) - p)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    climb = np.maximum(top - p[:, 2], 0) / np.maximum(d[:, 2], 1e-3)
    blocked = np.zeros(len(cand), dtype=bool)
    inv, n1 = np.float32(1.0 / grid.step), grid.n - 1
    for s in range(1, steps + 1):
        q = p + (climb * (s / steps))[:, None] * d
        j = np.clip(((q[:, 0] + grid.r) * inv + 0.5).astype(np.int32), 0, n1)
        i = np.clip(((q[:, 1] + grid.r) * inv + 0.5).astype(np.int32), 0, n1)
        blocked |= grid.h32[i, j] > q[:, 2] + 1e-3
    out = np.zeros(flat.shape[0], dtype=bool)
    out[cand] = blocked
    return out.reshape(pts.shape[:2])


def beam_factor(scene: Scene, lamp_pos: np.ndarray, pts: np.ndarray) -> np.ndarray | float:
    """The lamp's beam at points pts (..., 3) mm: 1 + tilt/2 * (the point's offset toward the lamp's azimuth, over
    half the field's width): `beam_tilt` brighter on the lamp's side than across the field; 1 for an overhead lamp."""
    a = np.asarray(lamp_pos[:2], dtype=float)
    if scene.beam_tilt == 0 or np.linalg.norm(a) < 1e-6:
        return 1.0
    a /= np.linalg.norm(a)
    half = scene.camera.field_mm / 2
    return 1.0 + 0.5 * scene.beam_tilt * np.clip((pts[..., 0] * a[0] + pts[..., 1] * a[1]) / half, -1, 1)


def beam_grid(scene: Scene, lamp_pos: np.ndarray) -> list:
    """The lamp's beam at the centres of scene.beam_grid's cells over the image, on the baseplate, normalised to
    the image's middle (as intensity.measure_outputs' grid is)."""
    rows, cols = scene.beam_grid
    cam = scene.camera
    r = (np.arange(rows) + 0.5) * cam.height / rows - 0.5
    c = (np.arange(cols) + 0.5) * cam.width / cols - 0.5
    rr, cc = np.meshgrid(r, c, indexing="ij")
    x, y = (cc - cam.cx) / cam.fx * cam.height_mm, -(rr - cam.cy) / cam.fx * cam.height_mm
    pts = np.stack([x, y, np.zeros_like(x)], axis=-1)
    b = beam_factor(scene, lamp_pos, pts) * np.ones(x.shape)
    return np.round(b, 5).tolist()


def render_lamp(scene: Scene, surf, lamp_pos: np.ndarray, energy: float, rng, grid: HeightGrid | None = None
                ) -> np.ndarray:
    """The linear image (H, W, 3) for one lamp at lamp_pos (mm)."""
    pts, n, albedo, spec, mask, sphere_id = surf
    cam = scene.camera
    to_lamp = lamp_pos - pts
    dist = np.linalg.norm(to_lamp, axis=-1)
    light = to_lamp / dist[..., None]
    view = np.array([0.0, 0.0, cam.height_mm]) - pts
    view /= np.linalg.norm(view, axis=-1, keepdims=True)
    ndl = np.einsum("hwk,hwk->hw", n, light)
    lit = np.clip(ndl, 0, None)
    falloff = energy * (scene.dome.radius_mm / dist) ** 2 * beam_factor(scene, lamp_pos, pts)
    img = lit[..., None] * albedo
    ndv = np.einsum("hwk,hwk->hw", n, view)
    mirror = 2 * ndv[..., None] * n - view
    w = np.degrees(np.arccos(np.clip(np.einsum("hwk,hwk->hw", mirror, light), -1, 1)))
    a_mono = albedo.mean(axis=-1)
    s_mono = spec.mean(axis=-1)
    if scene.lobe.kind == "lorentzian":
        q = lobe_quotient(w, scene.lobe)
        img = img + (lit * a_mono * (q - 1.0) / s_mono)[..., None] * spec * mask[..., None]
    elif scene.lobe.kind == "ggx":
        h = light + view
        h /= np.linalg.norm(h, axis=-1, keepdims=True)
        nh = np.clip(np.einsum("hwk,hwk->hw", n, h), 0, 1)
        a2 = scene.lobe.ggx_alpha ** 2
        d = a2 / (np.pi * (nh * nh * (a2 - 1) + 1) ** 2)
        img = img + (scene.lobe.ggx_ks * d * lit / np.maximum(4 * ndv, 1e-3))[..., None] * spec * mask[..., None]
    elif scene.lobe.kind == "brdf":
        brushing = np.broadcast_to(np.array([1.0, 0.0, 0.0]), n.shape)     # (Ward: brushed along x)
        refl = scene.lobe.material.reflectance(n, light, view, brushing)
        img = np.where(mask[..., None], refl * lit[..., None], img)
    # Chrome spheres: a mirror reflecting the lamp (a diffuser disc of radius 8 mm), on a faint diffuse base.
    on_sphere = sphere_id >= 0
    if on_sphere.any():
        ray = pts - np.array([0.0, 0.0, cam.height_mm])
        ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
        refl = ray - 2 * np.einsum("hwk,hwk->hw", ray, n)[..., None] * n
        to = lamp_pos - pts
        along = np.einsum("hwk,hwk->hw", to, refl)
        miss = np.linalg.norm(to - along[..., None] * refl, axis=-1)
        glint = np.where(along > 0, 1.0 / (1.0 + np.exp((miss - 8.0) / 0.8)), 0.0) * 6.0
        sphere_img = (0.03 * lit + glint)[..., None] * np.ones(3)
        img = np.where(on_sphere[..., None], sphere_img / np.maximum(falloff, 1e-6)[..., None], img)
    img = np.clip(img, 0, None) * falloff[..., None]
    if scene.cast_shadows:
        shadow = _cast_shadow(scene, grid or HeightGrid(scene.relief), pts, lamp_pos) & ~on_sphere
        img = np.where(shadow[..., None], 0.0, img)
    img *= scene.exposure
    return sensor_noise(scene, img, rng) if scene.noise else np.clip(img, 0.0, 1.0).astype(np.float32)


def sensor_noise(scene: Scene, img: np.ndarray, rng) -> np.ndarray:
    """img (H, W, 3), linear and exposed, with the scene's shot and read noise, clipped to [0, 1] (float32)."""
    img = rng.poisson(img * scene.full_well_e) / scene.full_well_e + rng.normal(0, scene.read_noise, img.shape)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def true_lamps(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(nominal positions (K, 3) mm, true positions (K, 3) mm, energies (K,)) of the scene's lamps, as generate
    renders them."""
    rng = np.random.default_rng(scene.seed)
    nominal = scene.dome.nominal_positions()
    true_pos = nominal + rng.uniform(-scene.lamp_jitter_mm, scene.lamp_jitter_mm, nominal.shape)
    if scene.lamp_positions_mm is not None:
        true_pos = np.asarray(scene.lamp_positions_mm, dtype=float)
    energies = 1.0 + rng.uniform(-scene.intensity_spread, scene.intensity_spread, len(nominal))
    return nominal, true_pos, energies


def render_moved(scene: Scene, lamp: int, dx_px: float, dy_px: float, supersample: int = 3) -> np.ndarray:
    """Lamp `lamp`'s image (H, W, 3, float32 in [0, 1]) as generate renders it, but with the camera moved so that
    the scene stands (dx_px right, dy_px down) in the image: rendered `supersample` times denser each way with the
    principal point moved, and averaged over each pixel as a sensor integrates, then the scene's noise added. A
    motion's image as a camera takes it, not an interpolation of the still one: ground truth for registration."""
    cam = scene.camera
    ss = int(supersample)
    shift = ((cam.shift_px[0] + dx_px) * ss, (cam.shift_px[1] + dy_px) * ss)
    dense = CameraModel(width=cam.width * ss, height=cam.height * ss, height_mm=cam.height_mm, field_mm=cam.field_mm,
                        shift_px=shift)
    quiet = replace(scene, camera=dense, noise=False)
    _, true_pos, energies = true_lamps(scene)
    grid = HeightGrid(scene.relief) if scene.cast_shadows else None
    img = render_lamp(quiet, _surface(quiet), true_pos[lamp], energies[lamp], None, grid)
    img = img.reshape(cam.height, ss, cam.width, ss, 3).mean(axis=(1, 3))
    # (the noise's seed tells every motion from every other, its sign too: a seed sequence takes no negative ints)
    zigzag = lambda d: 2 * abs(int(round(d * 1e6))) + (d < 0)  # noqa: E731
    rng = np.random.default_rng([scene.seed, lamp, 1 + zigzag(dx_px), 1 + zigzag(dy_px)])
    return sensor_noise(scene, img, rng) if scene.noise else img.astype(np.float32)


# Byte-identical output for the same seed: OpenImageIO would otherwise stamp the time of writing.
FIXED_TIME = {"DateTime": "2000:01:01 00:00:00"}


def store_lamp_image(out: Path, k: int, img: np.ndarray, nominal_mm: np.ndarray, lamps: list, images: list):
    """Write lamp k's image (16-bit linear TIFF, fixed timestamp) and append its stack entries; the stack's lamps
    get the nominal positions (the true ones are in the ground truth)."""
    fname = f"images/lamp{k:02d}.tif"
    st.write_image(out / fname, img, "uint16", FIXED_TIME)
    lamps.append(st.Lamp(index=k, direction=nominal_mm / np.linalg.norm(nominal_mm), position_mm=nominal_mm))
    images.append(st.StackImage(lamp=k, file=fname))


def generate(out: str | Path, scene: Scene | None = None, *, name: str = "synthetic", progress=None) -> st.Stack:
    """Render `scene` under every lamp into stack folder `out` (16-bit linear TIFF, stack.json, truth/)."""
    scene = scene or Scene()
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "truth").mkdir(exist_ok=True)
    nominal, true_pos, energies = true_lamps(scene)
    surf = _surface(scene)
    grid = HeightGrid(scene.relief) if scene.cast_shadows else None
    lamps, images = [], []
    for k, pos in enumerate(true_pos):
        img = render_lamp(scene, surf, pos, energies[k], np.random.default_rng(scene.seed * 1000 + k), grid)
        store_lamp_image(out, k, img, nominal[k], lamps, images)
        if scene.beam_grid:
            lamps[-1].beam = beam_grid(scene, pos)
        if progress:
            progress(k + 1, len(true_pos))
    pts, normals, albedo, spec, mask, sphere_id = surf
    st.write_image(out / "truth/normals.exr", normals.astype(np.float32), "float")
    st.write_image(out / "truth/albedo.exr", albedo.astype(np.float32), "float")
    st.write_image(out / "truth/specular.exr", np.where(mask[..., None], spec, 0).astype(np.float32), "float")
    st.write_image(out / "truth/height.exr", pts[..., 2:3].astype(np.float32), "float")
    st.write_image(out / "truth/points.exr", pts.astype(np.float32), "float")
    st.write_image(out / "truth/mask.png", mask[..., None].astype(np.float32), "uint8")
    truth = {"normals": "truth/normals.exr", "albedo": "truth/albedo.exr", "specular": "truth/specular.exr",
             "height_mm": "truth/height.exr", "points_mm": "truth/points.exr", "mask": "truth/mask.png",
             "lamp_positions_mm": true_pos.round(6).tolist(), "lamp_energies": energies.round(6).tolist(),
             "lobe": asdict(scene.lobe),
             "spheres": [{"centre_mm": [sx, sy, sr], "radius_mm": sr} for sx, sy, sr in scene.spheres],
             "scene": json.loads(json.dumps(asdict(scene), default=float))}
    st.write_manifest(out, name, lamps, images, camera=scene.camera.as_manifest(), truth=truth)
    return st.open_stack(out)
