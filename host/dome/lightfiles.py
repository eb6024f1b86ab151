"""The light-geometry files other RTI software reads, written here and nowhere else: the RTIBuilder/relight `.lp`
(a count, then one image or lamp name and unit direction per line) and relight's `.dome` (relight's Dome::fromJson
in src/dome.cpp: JSON, lengths in mm). stack.py reads `.lp` folders.

relight's frame differs from ours only in its origin: its x, y, z are ours (x image right, y image top, z up), but
its origin is the point of the object plane at the image's centre, ours the baseplate's centre (docs/exports.md).
A lamp's relight position is ours minus that point (image_centre_mm); its `ledAdjust` is what relight multiplies
the lamp's pixel values by, the inverse of the lamp's measured (R, G, B) output.
"""
from __future__ import annotations

import json

import numpy as np

from .optics import pixel_rays



def lp_text(entries: list[tuple[str, list]]) -> str:
    """The `.lp` document. entries: (file or lamp name, (x, y, z) unit direction in the dome frame)."""
    return f"{len(entries)}\n" + "".join(f"{name} {d[0]:.6f} {d[1]:.6f} {d[2]:.6f}\n" for name, d in entries)


def dome_json(positions_mm, *, camera: dict | None = None, gains: list | None = None, label: str = "",
              notes: str = "") -> str:
    """relight's `.dome` document for lamps at positions_mm ((K, 3), our frame, mm): `lights3d` with their
    positions in relight's frame (positions3d), their unit directions from the image centre (directions, for
    relight's `directional`), the same directions on a sphere of the dome's diameter (positionsSphere, for
    `spherical`), imageWidth (mm on the baseplate, from the camera model when there is one) and, with gains
    ((K, 3) relative RGB outputs, None for a lamp not measured), ledAdjust."""
    centre = image_centre_mm(camera)
    pos = np.asarray(positions_mm, dtype=float).reshape(-1, 3) - centre
    dirs = pos / np.linalg.norm(pos, axis=1, keepdims=True)
    radius = float(np.median(np.linalg.norm(pos, axis=1))) if len(pos) else 0.0

    def xyz(rows):
        return [{"x": round(float(v[0]), 6), "y": round(float(v[1]), 6), "z": round(float(v[2]), 6)} for v in rows]

    doc = {"label": label, "notes": notes, "imageWidth": round(image_width_mm(camera) or 0.0, 4),
           "domeDiameter": round(2 * radius, 4), "verticalOffset": 0.0, "lightConfiguration": "lights3d",
           "directions": xyz(dirs), "positionsSphere": xyz(dirs * radius), "positions3d": xyz(pos)}
    if gains is not None:
        adjust = [np.ones(3) if g is None else 1.0 / np.asarray(g, dtype=float) for g in gains]
        doc["ledAdjust"] = [{"r": round(float(a[0]), 6), "g": round(float(a[1]), 6), "b": round(float(a[2]), 6)}
                            for a in adjust]
    return json.dumps(doc, indent=1) + "\n"


def image_centre_mm(camera: dict | None) -> np.ndarray:
    """(3,) the baseplate point (z = 0, mm) seen at the image's centre: relight's origin. The baseplate's centre
    when there is no camera model."""
    if not camera or "fx" not in camera or "position_mm" not in camera:
        return np.zeros(3)
    ray = pixel_rays(camera, [(camera["width"] - 1) / 2], [(camera["height"] - 1) / 2])[0]
    origin = np.asarray(camera["position_mm"], dtype=float)
    if ray[2] >= 0:
        return np.zeros(3)
    return origin - ray * origin[2] / ray[2]


def image_width_mm(camera: dict | None) -> float | None:
    """Width of the field of view on the baseplate (z = 0) for a camera looking down."""
    if not camera or "fx" not in camera or "position_mm" not in camera:
        return None
    return float(camera["width"] * camera["position_mm"][2] / camera["fx"])
