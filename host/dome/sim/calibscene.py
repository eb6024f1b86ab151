"""Synthetic calibration captures with ground truth: chrome spheres of known diameter on a matte baseplate, under
every lamp, the lamps' true positions perturbed from nominal; glints and limbs supersampled (a lamp's reflection
on a 2-inch ball is one or two pixels across, which point sampling would get wrong), then lens blur, shot and
read noise and saturation. Units and axes: the dome frame (mm; z up toward the camera, x image right, y image top).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.ndimage import binary_dilation, gaussian_filter

from .. import stack as st
from .synth import CameraModel, DomeGeometry, store_lamp_image


@dataclass
class CalibrationScene:
    dome: DomeGeometry = field(default_factory=DomeGeometry)
    camera: CameraModel = field(default_factory=lambda: CameraModel(width=1600, height=1200, field_mm=440.0))
    # four 2-inch balls as far apart as the view allows (rays from a wide spread meet at steeper angles)
    spheres: list = field(default_factory=lambda: [(-170.0, -120.0, 25.4), (170.0, -120.0, 25.4),
                                                   (-170.0, 120.0, 25.4), (170.0, 120.0, 25.4)])
    placement_error_mm: float = 5.0     # true sphere positions off the listed ones by up to this (x, y)
    lamp_jitter_mm: float = 10.0        # true lamps: moved along the dome shell by up to this (each tangent axis) ...
    lamp_radial_mm: float = 2.0         # ... and off it by up to this (the mounts sit on the shell)
    lamp_radius_mm: float = 12.0        # the flash's diffuser: a glowing disc of this radius
    lamp_radiance: float = 8.0          # its reflection's brightness (saturates, as a real glint does)
    baseplate_albedo: float = 0.18      # black velvet 0.02, grey card 0.18, white card 0.80
    interior_radiance: float = 0.0      # what the balls mirror of the dome's inside while a lamp fires: 0 a black
                                        # interior; a white-painted dome scatters the flash back (0.3: bright)
    sphere_diffuse: float = 0.03        # a polished ball still scatters a little
    sphere_reflectance: float = 0.6     # chrome: what the mirror passes on of what it sees
    # What makes real sphere captures harder; off by default (the benchmark's main figure is without them; it
    # renders them too, see calibration/README.md, "Known limits"): the balls' cast shadows on the plate, the plate mirrored in the
    # balls (a bright rim out to the limb, and beside a low lamp's glint the strongly lit plate near that lamp as a
    # saturated arc), each ball seen (with its glint) in the others, and bloom (a halo around a saturated glint,
    # its peak `bloom` times the glint's excess over full scale, Gaussian of bloom_px).
    shadows: bool = False
    reflections: bool = False
    bloom: float = 0.0
    bloom_px: float = 3.0
    # A matte grey board of these half-sizes under the balls, the rest of the baseplate black; None: grey all over.
    board_half_mm: tuple | None = None
    supersample: int = 4                # per axis, on the spheres
    edge_supersample: int = 16          # per axis, on the pixels a glint's edge crosses (0: none): a camera's pixel
                                        # integrates the edge, which 4 x 4 point samples alias by hundredths of a pixel
    blur_px: float = 0.6                # lens blur (Gaussian sigma, pixels)
    noise: bool = True
    full_well_e: float = 15000.0
    read_noise: float = 0.0015
    dead_lamps: tuple = ()              # lamps that do not fire (their images stay dark)
    lamps: tuple | None = None          # render only these lamps (None: all)
    lamp_offsets_mm: dict = field(default_factory=dict)   # {lamp: (dx, dy, dz)} on top (a serviced lamp)
    seed: int = 1


def _sphere_hits(o, d, centre, r):
    """Ray (o + t d, unit d) / sphere: hit mask, points, normals."""
    oc = o - centre
    b = d @ oc
    disc = b * b - (oc @ oc - r * r)
    hit = disc > 0
    t = -b - np.sqrt(np.where(hit, disc, 0.0))
    p = o + t[..., None] * d
    return hit, p, (p - centre) / r


def _plate_radiance(scene: CalibrationScene, p: np.ndarray, lamp_pos, spheres_true) -> np.ndarray:
    """Radiance of the matte baseplate at points p (..., 3) on z = 0 under the lamp, the balls' shadows included."""
    to = lamp_pos - p
    dist = np.linalg.norm(to, axis=-1)
    val = scene.baseplate_albedo * np.clip(to[..., 2] / dist, 0, None) * (scene.dome.radius_mm / dist) ** 2
    if scene.board_half_mm is not None:
        bx, by = scene.board_half_mm
        val = np.where((np.abs(p[..., 0]) <= bx) & (np.abs(p[..., 1]) <= by), val, 0.0)
    if scene.shadows:
        u = to / dist[..., None]
        for cx, cy, r in spheres_true:
            oc = p - np.array([cx, cy, r])
            b = np.einsum("...k,...k->...", u, oc)
            disc = b * b - (np.einsum("...k,...k->...", oc, oc) - r * r)
            val = np.where((disc > 0) & (-b - np.sqrt(np.where(disc > 0, disc, 0)) > 0), 0.0, val)
    return val


def _lamp_disc(scene, p, d, lamp_pos):
    """How much of the lamp's disc the rays p + t d (unit d) see (soft edge a tenth of a millimetre wide)."""
    tl = lamp_pos - p
    along = np.einsum("...k,...k->...", tl, d)
    miss = np.linalg.norm(tl - along[..., None] * d, axis=-1)
    edge = np.clip((miss - scene.lamp_radius_mm) / 0.1, -50, 50)
    return np.where(along > 0, 1.0 / (1.0 + np.exp(edge)), 0.0)


def _seen_in_mirror(scene, p, d, lamp_pos, spheres_true, own: int, depth: int = 0):
    """Radiance along reflected rays p + t d ((N, 3) each, unit d) leaving ball `own`: the lamp, another ball (what
    its mirror shows, one bounce on), the baseplate, or the dark dome. The caller weights all but the direct lamp
    by the ball's reflectance."""
    out = scene.lamp_radiance * _lamp_disc(scene, p, d, lamp_pos)
    if not scene.reflections:
        return out + scene.interior_radiance * (d[..., 2] > 0)
    nearest = np.full(len(p), np.inf)
    which = np.full(len(p), -1)
    for j, (cx, cy, r) in enumerate(spheres_true):
        if j == own:
            continue
        oc = p - np.array([cx, cy, r])
        b = np.einsum("ik,ik->i", d, oc)
        disc = b * b - (np.einsum("ik,ik->i", oc, oc) - r * r)
        t = -b - np.sqrt(np.where(disc > 0, disc, 0.0))
        hit = (disc > 0) & (t > 1e-6) & (t < nearest)
        nearest = np.where(hit, t, nearest)
        which = np.where(hit, j, which)
    seen = np.zeros(len(p))
    for j in np.unique(which[which >= 0]):
        m = which == j
        c = np.array(spheres_true[j][:2] + (spheres_true[j][2],), dtype=float)
        q = p[m] + nearest[m, None] * d[m]
        n = (q - c) / spheres_true[j][2]
        d2 = d[m] - 2 * np.einsum("ik,ik->i", d[m], n)[:, None] * n
        seen[m] = (_seen_in_mirror(scene, q, d2, lamp_pos, spheres_true, int(j), depth + 1) if depth < 1 else
                   scene.lamp_radiance * _lamp_disc(scene, q, d2, lamp_pos))
    up = (d[:, 2] > 0) & ~np.isfinite(nearest)          # to the dome's inside, no other ball in the way
    seen[up] = scene.interior_radiance
    down = d[:, 2] < -1e-9
    t = np.full(len(p), np.inf)
    t[down] = -p[down, 2] / d[down, 2]
    plate_first = down & (t < nearest)
    if plate_first.any():
        q = p[plate_first] + t[plate_first, None] * d[plate_first]
        seen[plate_first] = _plate_radiance(scene, q, lamp_pos, spheres_true)
    return out + seen


def _ball_rays(cam, o, rr, cc, centre, r):
    """The camera's rays through pixel positions (rr, cc) met with the ball: hit, point, normal, reflected ray."""
    d = np.stack([(cc - cam.cx) / cam.fx, -(rr - cam.cy) / cam.fx, -np.ones_like(rr)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    hit, sp, n = _sphere_hits(o, d, centre, r)
    return hit, sp, n, d - 2 * np.einsum("...k,...k->...", d, n)[..., None] * n


def _glint_mean(scene: CalibrationScene, o, centre, r, lamp_pos, rows, cols) -> np.ndarray:
    """The direct glint's mean over each pixel (rows, cols) at edge_supersample x edge_supersample."""
    cam, f = scene.camera, scene.edge_supersample
    off = (np.arange(f) + 0.5) / f - 0.5
    rr = rows[:, None, None] + off[None, :, None] + 0 * off[None, None, :]
    cc = cols[:, None, None] + off[None, None, :] + 0 * off[None, :, None]
    hit, sp, _, refl = _ball_rays(cam, o, rr, cc, centre, r)
    return np.where(hit, scene.lamp_radiance * _lamp_disc(scene, sp, refl, lamp_pos), 0.0).mean(axis=(1, 2))


def render(scene: CalibrationScene, lamp_pos, spheres_true, rng) -> np.ndarray:
    """(H, W, 3) linear image under one lamp at lamp_pos (mm)."""
    cam = scene.camera
    o = np.array([0.0, 0.0, cam.height_mm])
    rays = cam.rays()
    # Baseplate (z = 0): matte, near light, the balls' shadows.
    t = cam.height_mm / -rays[..., 2]
    p = o + t[..., None] * rays
    img = _plate_radiance(scene, p, lamp_pos, spheres_true)
    img = np.repeat(img[..., None], 3, axis=2)
    s = scene.supersample
    for i, (cx, cy, r) in enumerate(spheres_true):
        c = np.array([cx, cy, r])
        # Pixel box around the sphere's image (generously), supersampled s x s.
        uv = cam.project(np.array([[cx - r * 1.3, cy + r * 1.3, r], [cx + r * 1.3, cy - r * 1.3, r]]))
        c0, r0 = np.floor(uv.min(axis=0)).astype(int)
        c1, r1 = np.ceil(uv.max(axis=0)).astype(int)
        c0, r0 = max(c0, 0), max(r0, 0)
        c1, r1 = min(c1, cam.width - 1), min(r1, cam.height - 1)
        rr, cc = np.mgrid[r0:r1 + 1:1.0 / s, c0:c1 + 1:1.0 / s]
        rr, cc = rr + (0.5 / s - 0.5), cc + (0.5 / s - 0.5)
        hit, sp, n, refl = _ball_rays(cam, o, rr, cc, c, r)
        tl = lamp_pos - sp
        dl = np.linalg.norm(tl, axis=-1)
        diffuse = scene.sphere_diffuse * np.clip(np.einsum("...k,...k->...", n, tl) / dl, 0, None) * (
            scene.dome.radius_mm / dl) ** 2
        # The direct glint at full strength (the lamp radiance is what the camera sees in the ball); what else the
        # mirror shows (plate, other balls) weighted by the reflectance.
        glint = scene.lamp_radiance * _lamp_disc(scene, sp, refl, lamp_pos)
        other = np.zeros(hit.shape)
        other[hit] = _seen_in_mirror(scene, sp[hit], refl[hit], lamp_pos, spheres_true, i) - glint[hit]
        val = np.where(hit, diffuse + glint + scene.sphere_reflectance * other, np.nan)
        # Where a subsample misses the sphere it sees the baseplate: take the plate's pixel value there.
        plate = img[np.clip(np.round(rr).astype(int), 0, cam.height - 1), np.clip(np.round(cc).astype(int), 0,
                                                                                    cam.width - 1), 0]
        val = np.where(hit, val, plate)
        h, w = (r1 - r0 + 1), (c1 - c0 + 1)
        block = val.reshape(h, s, w, s).mean(axis=(1, 3))
        if scene.edge_supersample > s:
            # (every pixel a sample of the glint falls in, and their neighbours: an edge can pass between the
            # coarse samples of a pixel next to the glint)
            g = np.where(hit, glint, 0.0).reshape(h, s, w, s)
            edge = np.nonzero(binary_dilation(g.max(axis=(1, 3)) > 1e-3 * scene.lamp_radiance, np.ones((3, 3))))
            if len(edge[0]):
                block[edge] += _glint_mean(scene, o, c, r, lamp_pos, edge[0] + r0, edge[1] + c0) - g.mean(
                    axis=(1, 3))[edge]
        img[r0:r1 + 1, c0:c1 + 1] = block[..., None]
    if scene.blur_px > 0:
        img = gaussian_filter(img, sigma=(scene.blur_px, scene.blur_px, 0))
    if scene.bloom > 0:
        over = np.clip(img - 1.0, 0, None)
        img = img + scene.bloom * gaussian_filter(over, sigma=(scene.bloom_px, scene.bloom_px, 0)) * (
            2 * np.pi * scene.bloom_px ** 2)
    if scene.noise:
        img = rng.poisson(np.clip(img, 0, 4) * scene.full_well_e) / scene.full_well_e + rng.normal(
            0, scene.read_noise, img.shape)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def _start(out, scene):
    """A generator's start: the output folder (with images/), the scene's random generator, the nominal lamps."""
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    return out, np.random.default_rng(scene.seed), scene.dome.nominal_positions()


def _dead_frame(scene, k: int) -> np.ndarray:
    """A lamp that did not fire: read noise only."""
    shape = (scene.camera.height, scene.camera.width, 3)
    return np.clip(np.random.default_rng(k).normal(0, scene.read_noise, shape), 0, 1)


def perturb_on_shell(nominal: np.ndarray, tangential_mm: float, radial_mm: float, rng) -> np.ndarray:
    """(K, 3) positions moved by uniform(-t, t) along two tangents of the shell and uniform(-r, r) along the
    radius."""
    out = []
    for p in nominal:
        u = p / np.linalg.norm(p)
        t1 = np.cross(u, [0.0, 0.0, 1.0])
        t1 = t1 / np.linalg.norm(t1) if np.linalg.norm(t1) > 1e-6 else np.array([1.0, 0.0, 0.0])
        t2 = np.cross(u, t1)
        a, b, c = rng.uniform(-tangential_mm, tangential_mm, 2).tolist() + [rng.uniform(-radial_mm, radial_mm)]
        out.append(p + a * t1 + b * t2 + c * u)
    return np.array(out)


def generate(out, scene: CalibrationScene | None = None, *, name="calibration-target", progress=None) -> st.Stack:
    """Render the calibration capture into stack folder `out` (16-bit linear TIFF), truth in stack.json."""
    scene = scene or CalibrationScene()
    out, rng, nominal = _start(out, scene)
    true_pos = perturb_on_shell(nominal, scene.lamp_jitter_mm, scene.lamp_radial_mm, rng)
    for k, off in scene.lamp_offsets_mm.items():
        true_pos[int(k)] += np.asarray(off, dtype=float)
    spheres = [(x + rng.uniform(-1, 1) * scene.placement_error_mm, y + rng.uniform(-1, 1) * scene.placement_error_mm,
                r) for x, y, r in scene.spheres]
    lamps, images = [], []
    for k, pos in enumerate(true_pos):
        if scene.lamps is not None and k not in scene.lamps:
            continue
        img = (_dead_frame(scene, k) if k in scene.dead_lamps else
               render(scene, pos, spheres, np.random.default_rng(scene.seed * 1000 + k)))
        store_lamp_image(out, k, img, nominal[k], lamps, images)
        if progress:
            progress(k + 1, len(true_pos))
    truth = {"lamp_positions_mm": true_pos.round(6).tolist(),
             "spheres": [{"centre_mm": [x, y, r], "radius_mm": r} for x, y, r in spheres],
             "scene": json.loads(json.dumps(asdict(scene), default=float))}
    st.write_manifest(out, name, lamps, images, camera=scene.camera.as_manifest(), truth=truth)
    return st.open_stack(out)


# ---------------------------------------------------------------------------------------------- white target
@dataclass
class WhiteTargetScene:
    """A flat matte white card on the baseplate under every lamp. Each lamp has a true relative output
    (R, G, B) — intensity uniform within +-intensity_spread, each channel within +-colour_spread more — and a beam
    that falls off as cos(angle off its axis)^beam_exponent (the axis points at the dome's centre)."""

    dome: DomeGeometry = field(default_factory=DomeGeometry)
    camera: CameraModel = field(default_factory=lambda: CameraModel(width=480, height=360, field_mm=440.0))
    albedo: tuple = (0.80, 0.78, 0.74)       # a slightly warm white card
    target_height_mm: float = 2.0             # the card's thickness: its surface is this far above the baseplate
    intensity_spread: float = 0.15
    colour_spread: float = 0.04
    beam_exponent: float = 2.0
    exposure: float = 0.5                      # image level of the card's middle under a typical lamp
    noise: bool = True
    full_well_e: float = 15000.0
    read_noise: float = 0.0015
    dead_lamps: tuple = ()
    lamp_positions_mm: list | None = None     # where the lamps are (default: nominal); the calibration's positions
    lamps: tuple | None = None                # render only these lamps (None: all)
    seed: int = 2


def render_white(scene: WhiteTargetScene, lamp_pos, gain, rng) -> np.ndarray:
    cam = scene.camera
    o = np.array([0.0, 0.0, cam.height_mm])
    rays = cam.rays()
    t = (scene.target_height_mm - cam.height_mm) / rays[..., 2]
    p = o + t[..., None] * rays
    to = lamp_pos - p
    d = np.linalg.norm(to, axis=-1)
    cos_in = np.clip(to[..., 2] / d, 0, None)
    axis = -lamp_pos / np.linalg.norm(lamp_pos)
    beam = np.clip(np.einsum("...k,k->...", -to / d[..., None], axis), 0, None) ** scene.beam_exponent
    r = scene.dome.radius_mm
    img = scene.exposure * cos_in[..., None] * beam[..., None] * (r / d[..., None]) ** 2 * np.asarray(
        scene.albedo) / np.mean(scene.albedo) * np.asarray(gain)
    if scene.noise:
        img = rng.poisson(np.clip(img, 0, 4) * scene.full_well_e) / scene.full_well_e + rng.normal(
            0, scene.read_noise, img.shape)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def generate_white(out, scene: WhiteTargetScene | None = None, *, name="white-target", progress=None) -> st.Stack:
    """Render the white-target capture into stack folder `out`; the true per-lamp (R, G, B) outputs in truth."""
    scene = scene or WhiteTargetScene()
    out, rng, nominal = _start(out, scene)
    pos = np.asarray(scene.lamp_positions_mm, float) if scene.lamp_positions_mm is not None else nominal
    inten = 1 + rng.uniform(-scene.intensity_spread, scene.intensity_spread, len(pos))
    gains = inten[:, None] * (1 + rng.uniform(-scene.colour_spread, scene.colour_spread, (len(pos), 3)))
    lamps, images = [], []
    for k, p in enumerate(pos):
        if scene.lamps is not None and k not in scene.lamps:
            continue
        img = (_dead_frame(scene, k) if k in scene.dead_lamps else
               render_white(scene, p, gains[k], np.random.default_rng(scene.seed * 1000 + k)))
        store_lamp_image(out, k, img, p, lamps, images)
        if progress:
            progress(k + 1, len(pos))
    truth = {"lamp_gains": gains.round(6).tolist(), "lamp_positions_mm": pos.round(6).tolist(),
             "scene": json.loads(json.dumps(asdict(scene), default=float))}
    st.write_manifest(out, name, lamps, images, camera=scene.camera.as_manifest(), truth=truth)
    return st.open_stack(out)
