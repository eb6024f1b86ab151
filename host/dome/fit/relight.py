"""Relighting from fitted maps (Eq. 3 of the paper, with the l.n factor on both terms since the quotient is
measured against the Lambertian prediction A l.n):

    I_rgb = l.n * (A_rgb + (f(w) - 1) * S_rgb * A_m / S_m) / falloff,   f(w) = pa / (1 + (w/ps)^2) + fa*w + fs

for any light direction (far) or 3-D position in mm (near, using the fit's camera model, its distortion and tilt
included), several lights summed. Where no specular colour was measured (S_m below kernels.SPECULAR_COLOUR_MIN of
A_m), S is the albedo's colour: the lobe still shapes the light (in monochrome I = l.n A_m f(w), the fitted model).

Cast shadows are not in Eq. 3: each light is also weighted by the visibility the fit measured at its nearest
fitted lamps (visibility.tif: the light a lamp gave over the light the model predicts, clipped to 1), so a shadow
the photographs show stays in the relit image and moves between the lamps as the light does."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..colour import REC709_LUMA
from .geometry import LightGeometry, light_from_azel
from .kernels.relighting import relight_kernel
from .pipeline import NO_POINTS, read_map, read_visibility
from .strips import FitError


@dataclass
class FittedMaps:
    """The maps relighting needs, (H, W, C) float32 each, and the fit's manifest."""
    normal: np.ndarray
    albedo: np.ndarray
    axis: np.ndarray
    specular_colour: np.ndarray
    lobe: np.ndarray            # (H, W, 4): pa, ps, fa, fs
    manifest: dict
    visibility: np.ndarray | None = None    # (H, W, ceil(K/4)) uint8: the fitted lamps' visibility levels, packed
    ambient: np.ndarray | None = None       # (H, W, 3): the ambient level each light's contribution is floored at
    _points: np.ndarray | None = field(default=None, repr=False)   # surface points, when the camera model needs them

    @property
    def shape(self) -> tuple[int, int]:
        return self.normal.shape[:2]

    def geometry(self, lights: np.ndarray, near: bool) -> tuple[np.ndarray, np.ndarray]:
        """(G, points) for the kernel: near light with the fit's camera, or far. With a camera model that has lens
        distortion or a tilt, points (H, W, 3) are the pixels' surface points through that model (the fit's own,
        computed once per FittedMaps), else an empty array (the pinhole serves)."""
        if not near:
            return np.zeros(10), NO_POINTS
        g = self.manifest.get("geometry", {})
        if not g.get("camera"):
            raise FitError("this fit has no camera model (far light only): give light directions, not positions")
        lg = LightGeometry(True, lights, g["camera"], g.get("surface_height_mm", 0.0), g.get("reference_mm", 1.0))
        if not lg.rays:
            return lg.vector(), NO_POINTS
        if self._points is None:
            H, W = self.shape
            self._points = lg.surface_points(0, H, W)
        return lg.vector(), self._points

    def lamp_directions(self) -> np.ndarray:
        """(K, 3) unit directions of the fitted lamps from the scene centre (the baseplate's, raised to the fit's
        surface height): how near a light is to each lamp, for the visibility."""
        g = self.manifest["geometry"]
        lamps = np.asarray(g["lamps"], dtype=np.float64)
        if g.get("near"):
            lamps = lamps - np.array([0.0, 0.0, g.get("surface_height_mm", 0.0)])
        return lamps / np.linalg.norm(lamps, axis=1, keepdims=True)

    def visibility_for(self, lights: np.ndarray, near: bool, use: bool = True):
        """(vis, vidx, vw) for the kernels: the visibility levels and, per light (J, 3), its nearest lamps and
        their weights; empty arrays when the fit has no visibility map or `use` is false."""
        if not use or self.visibility is None:
            return np.zeros((0, 0, 0), dtype=np.uint8), np.zeros((len(lights), 0), np.int64), np.zeros((len(lights), 0))
        d = np.asarray(lights, dtype=np.float64)
        if near:
            d = d - np.array([0.0, 0.0, self.manifest["geometry"].get("surface_height_mm", 0.0)])
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        vidx, vw = visibility_weights(self.lamp_directions(), d)
        return self.visibility, vidx, vw


def visibility_weights(lamp_dirs: np.ndarray, light_dirs: np.ndarray, n: int = 4,
                       elevation_weight: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """For each light (J, 3 unit vectors), its n nearest lamps (K, 3), and weights summing to 1.

    Nearness is the angle between the two with its elevation part counted `elevation_weight` times,
    d^2 = a^2 + (e^2 - 1) de^2 (degrees): a cast shadow's length follows the light's elevation and only its
    direction the azimuth, so a lamp at the light's elevation but off in azimuth predicts its shadow better than
    one as far off straight below it (on the synthetic relief, 3 dB more held-out PSNR than the plain angle; the
    same on the real captures). Weights 1/d_i^2 - 1/d_(n+1)^2 (d at least 0.5): a lamp's weight falls to 0 just as
    it stops being among the n nearest, so the visibility changes continuously as a light moves (a flyover), and
    at a lamp's own direction that lamp's visibility all but stands alone. Returns (J, n) indices and weights."""
    K = len(lamp_dirs)
    m = min(n, K)
    ang = np.degrees(np.arccos(np.clip(light_dirs @ lamp_dirs.T, -1.0, 1.0)))
    de = (np.degrees(np.arcsin(np.clip(light_dirs[:, 2:3], -1.0, 1.0)))
          - np.degrees(np.arcsin(np.clip(lamp_dirs[:, 2], -1.0, 1.0)))[None, :])
    d = np.sqrt(ang ** 2 + (elevation_weight ** 2 - 1.0) * de ** 2)
    order = np.argsort(d, axis=1, kind="stable")[:, :m + 1]
    a = np.maximum(np.take_along_axis(d, order, axis=1), 0.5)
    w = 1.0 / a[:, :m] ** 2
    if K > m:
        w = w - 1.0 / a[:, m:m + 1] ** 2
    total = w.sum(axis=1, keepdims=True)
    w = np.where(total > 0, w / np.where(total > 0, total, 1.0), 1.0 / m)     # (all at one distance: equal)
    return np.ascontiguousarray(order[:, :m], dtype=np.int64), np.ascontiguousarray(w, dtype=np.float64)


def load_maps(fit_dir) -> FittedMaps:
    fit_dir = Path(fit_dir)
    try:
        manifest = json.loads((fit_dir / "fit.json").read_text())
    except FileNotFoundError:
        raise FitError(f"{fit_dir}: no fit.json — run `dome fit STACK --out {fit_dir}` first") from None
    lobe = np.concatenate([read_map(fit_dir, f"{k}.exr") for k in ("pa", "ps", "fa", "fs")], axis=2)
    # (a fit written before the visibility map, or with write_visibility off, relights without cast shadows)
    vis = read_visibility(fit_dir, len(manifest["lamps"])) if "visibility.tif" in manifest.get("maps", []) else None
    # (and one written before the ambient map relights without its floor)
    ambient = read_map(fit_dir, "ambient.exr") if "ambient.exr" in manifest.get("maps", []) else None
    return FittedMaps(normal=read_map(fit_dir, "normals.exr"), albedo=read_map(fit_dir, "albedo.exr"),
                      axis=read_map(fit_dir, "lobe_axis.exr"), specular_colour=read_map(fit_dir, "specular_colour.exr"),
                      lobe=np.ascontiguousarray(lobe), manifest=manifest, visibility=vis, ambient=ambient)


def parse_lights(specs: list[str]) -> tuple[np.ndarray, bool]:
    """'AZ,EL' (degrees: a far light) or 'X,Y,Z' with 'mm' or three numbers prefixed '@' (a position in mm).
    Returns (J, 3) and whether they are positions."""
    dirs, pos = [], []
    for spec in specs:
        s = spec.strip()
        is_pos = s.startswith("@") or s.endswith("mm")
        s = s.lstrip("@").removesuffix("mm")
        try:
            vals = [float(x) for x in s.split(",")]
        except ValueError:
            raise FitError(f"light {spec!r}: give AZ,EL in degrees or @X,Y,Z in mm") from None
        if is_pos:
            if len(vals) != 3:
                raise FitError(f"light {spec!r}: a position needs three numbers (mm)")
            pos.append(vals)
        else:
            if len(vals) != 2:
                raise FitError(f"light {spec!r}: a direction is AZ,EL (degrees)")
            if not 0 < vals[1] <= 90:
                raise FitError(f"light {spec!r}: elevation must be in (0, 90] degrees")
            dirs.append(light_from_azel(*vals))
    if dirs and pos:
        raise FitError("give either directions or positions, not both")
    if not dirs and not pos:
        raise FitError("no light given")
    return (np.array(pos, dtype=np.float64), True) if pos else (np.array(dirs, dtype=np.float64), False)


def relight(maps: FittedMaps, lights: np.ndarray, near: bool = False, gains: np.ndarray | None = None,
            weights=REC709_LUMA, shadows: bool = True, ambient: bool = True) -> np.ndarray:
    """(H, W, 3) linear RGB under the lights (J, 3), each with optional (J, 3) colour/intensity gains; with the
    cast shadows the fit measured (shadows=True, when it has a visibility map) or without; with each light's
    contribution floored at the ambient level the fit measured (ambient=True, when it has the map) or not."""
    lights = np.ascontiguousarray(np.atleast_2d(lights), dtype=np.float64)
    if not near:
        lights = lights / np.linalg.norm(lights, axis=1, keepdims=True)
    gains = np.ones((len(lights), 3)) if gains is None else np.ascontiguousarray(gains, dtype=np.float64)
    out = np.zeros(maps.normal.shape, dtype=np.float32)
    G, pts = maps.geometry(lights, near)
    vis, vidx, vw = maps.visibility_for(lights, near, shadows)
    amb = maps.ambient if ambient and maps.ambient is not None else np.zeros((0, 0, 3), dtype=np.float32)
    relight_kernel(maps.normal, maps.albedo, maps.axis, maps.specular_colour, maps.lobe, G, pts, lights, gains,
                   np.asarray(weights, dtype=np.float64), vis, vidx, vw, np.ascontiguousarray(amb), out)
    return out
