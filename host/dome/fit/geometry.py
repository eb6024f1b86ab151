"""Light geometry for the fit: near light (lamp positions + the camera model: a light vector and a 1/d^2 falloff
per pixel) or far light (one direction per lamp), packed for the kernels. A camera model with lens distortion or a
rotation other than straight down has its pixels' surface points computed through that model (surface_points)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..optics import LOOKING_DOWN, pixel_rays
from ..stack import Stack


@dataclass
class LightGeometry:
    near: bool
    lamps: np.ndarray            # (K, 3): positions in mm (near) or unit directions (far), dome frame
    camera: dict | None          # fx, fy, cx, cy, position_mm (near only)
    surface_height_mm: float = 0.0
    reference_mm: float = 1.0    # falloff factors are (d / reference)^2, so a lamp at the dome radius counts 1

    @property
    def rays(self) -> bool:
        """Whether pixels must go through the full camera model (distortion, rotation) rather than the pinhole."""
        if not self.near:
            return False
        cam = self.camera
        rot = cam.get("rotation")
        return (any(float(x) != 0.0 for x in cam.get("distortion") or []) or
                (rot is not None and not np.allclose(np.asarray(rot, dtype=float), LOOKING_DOWN, atol=1e-12)))

    def vector(self) -> np.ndarray:
        """G for the kernels: mode (0 far, 1 near through the pinhole, 2 near at surface_points), fx, fy, cx, cy,
        camera position (3), plane z, reference distance."""
        if not self.near:
            return np.zeros(10)
        cam = self.camera
        pos = cam.get("position_mm", [0.0, 0.0, 0.0])
        return np.array([2.0 if self.rays else 1.0, cam["fx"], cam.get("fy", cam["fx"]), cam["cx"], cam["cy"],
                         pos[0], pos[1], pos[2], self.surface_height_mm, self.reference_mm], dtype=np.float64)

    def surface_points(self, y0: int, y1: int, width: int) -> np.ndarray:
        """(y1 - y0, width, 3) points (mm, dome frame) where the rays of pixel rows y0..y1 meet the surface plane,
        through the camera model (its distortion and rotation: optics.pixel_rays)."""
        cam = self.camera
        rows, cols = np.mgrid[y0:y1, 0:width]
        d = pixel_rays(cam, cols, rows)
        o = np.asarray(cam["position_mm"], dtype=np.float64)
        t = (self.surface_height_mm - o[2]) / d[:, 2]
        if not np.all(t > 0):
            raise ValueError("some pixels' rays do not reach the surface plane (the camera looks away from it)")
        return np.ascontiguousarray((o + t[:, None] * d).reshape(y1 - y0, width, 3))

    def points_at(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """(N, 3) points (mm) where the rays of pixels (rows, cols) meet the surface plane (camera model)."""
        cam = self.camera
        d = pixel_rays(cam, np.asarray(cols, dtype=np.float64), np.asarray(rows, dtype=np.float64))
        o = np.asarray(cam["position_mm"], dtype=np.float64)
        t = (self.surface_height_mm - o[2]) / d[:, 2]
        return o + t[:, None] * d

    def describe(self) -> str:
        if self.near:
            return (f"near light: {len(self.lamps)} lamp positions, per-pixel vectors and 1/d^2 falloff on the plane "
                    f"z = {self.surface_height_mm:g} mm (reference distance {self.reference_mm:.1f} mm)")
        return f"far light: {len(self.lamps)} lamp directions"


def light_geometry(stack: Stack, surface_height_mm: float = 0.0, far: bool = False) -> LightGeometry:
    """Near light when the stack knows lamp positions and a camera with intrinsics and a position; far light from
    the directions otherwise (or when `far`)."""
    pos = stack.positions_mm()
    cam = stack.camera or {}
    can_near = pos is not None and all(k in cam for k in ("fx", "cx", "cy", "position_mm"))
    if can_near and not far:
        ref = float(np.median(np.linalg.norm(pos, axis=1)))
        if cam["position_mm"][2] <= surface_height_mm:
            raise ValueError(f"the camera ({cam['position_mm'][2]} mm) is not above the surface plane "
                             f"({surface_height_mm} mm)")
        return LightGeometry(True, pos.astype(np.float64), cam, surface_height_mm, ref)
    d = stack.directions()
    return LightGeometry(False, d / np.linalg.norm(d, axis=1, keepdims=True), None)


def light_from_azel(az_deg: float, el_deg: float) -> np.ndarray:
    """A unit light direction from azimuth (degrees, counter-clockwise from image right, +x) and elevation
    (degrees above the baseplate)."""
    az, el = np.radians(az_deg), np.radians(el_deg)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
