"""Relighting from fitted maps (Eq. 3 of the paper, with the l.n factor on both terms since the quotient is
measured against the Lambertian prediction A l.n):

    I_rgb = l.n * (A_rgb + (f(w) - 1) * S_rgb * A_m / S_m) / falloff,   f(w) = pa / (1 + (w/ps)^2) + fa*w + fs

for any light direction (far) or 3-D position in mm (near, using the fit's camera model, its distortion and tilt
included), several lights summed."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .geometry import LightGeometry, light_from_azel
from .kernels import relight_kernel
from .pipeline import NO_POINTS, read_map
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


def load_maps(fit_dir) -> FittedMaps:
    fit_dir = Path(fit_dir)
    try:
        manifest = json.loads((fit_dir / "fit.json").read_text())
    except FileNotFoundError:
        raise FitError(f"{fit_dir}: no fit.json — run `dome fit STACK --out {fit_dir}` first") from None
    lobe = np.concatenate([read_map(fit_dir, f"{k}.exr") for k in ("pa", "ps", "fa", "fs")], axis=2)
    return FittedMaps(normal=read_map(fit_dir, "normals.exr"), albedo=read_map(fit_dir, "albedo.exr"),
                      axis=read_map(fit_dir, "lobe_axis.exr"), specular_colour=read_map(fit_dir, "specular_colour.exr"),
                      lobe=np.ascontiguousarray(lobe), manifest=manifest)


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
            weights=(0.2126, 0.7152, 0.0722)) -> np.ndarray:
    """(H, W, 3) linear RGB under the lights (J, 3), each with optional (J, 3) colour/intensity gains."""
    lights = np.ascontiguousarray(np.atleast_2d(lights), dtype=np.float64)
    if not near:
        lights = lights / np.linalg.norm(lights, axis=1, keepdims=True)
    gains = np.ones((len(lights), 3)) if gains is None else np.ascontiguousarray(gains, dtype=np.float64)
    out = np.zeros(maps.normal.shape, dtype=np.float32)
    G, pts = maps.geometry(lights, near)
    relight_kernel(maps.normal, maps.albedo, maps.axis, maps.specular_colour, maps.lobe, G, pts, lights, gains,
                   np.asarray(weights, dtype=np.float64), out)
    return out
