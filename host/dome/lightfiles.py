"""The light-geometry files other RTI software reads, written here and nowhere else: the RTIBuilder/relight `.lp`
(a count, then one image or lamp name and unit direction per line) and relight's `.dome` (JSON; lamp positions in
cm, the dome's diameter and the imaged width, per-lamp white balance and intensity). stack.py reads `.lp` folders.

relight's frame matches ours (origin at the centre, z up, x image right, y image top) but counts in centimetres;
its `lightsCalibration` entries are *correction* factors (it multiplies pixel values by them), so a lamp that
gives out 10 % more light gets intensity 1/1.1.
"""
from __future__ import annotations

import json

import numpy as np

from .colour import REC709_LUMA


def lp_text(entries: list[tuple[str, list]]) -> str:
    """The `.lp` document. entries: (file or lamp name, (x, y, z) unit direction in the dome frame)."""
    return f"{len(entries)}\n" + "".join(f"{name} {d[0]:.6f} {d[1]:.6f} {d[2]:.6f}\n" for name, d in entries)


def dome_json(positions_mm: list, *, diameter_mm: float, image_width_mm: float | None = None,
              gains: list | None = None, label: str = "") -> str:
    """The `.dome` document for lamps at positions_mm ((K, 3), dome frame) with optional (K, 3) RGB gains."""
    pos = np.asarray(positions_mm, dtype=float)
    dirs = pos / np.linalg.norm(pos, axis=1, keepdims=True)
    doc = {"label": label, "diameter": round(diameter_mm / 10, 4), "verticalOffset": 0.0,
           "lightConfiguration": "lights3d",
           "positions": [[round(v / 10, 5) for v in p] for p in pos.tolist()],
           "directions": [[round(v, 6) for v in d] for d in dirs.tolist()]}
    if image_width_mm:
        doc["imageWidth"] = round(image_width_mm / 10, 4)
    if gains is not None:
        cal = []
        for g in gains:
            if g is None:
                cal.append({"whiteBalance": {"r": 1.0, "g": 1.0, "b": 1.0}, "intensity": 1.0})
                continue
            g = np.asarray(g, dtype=float)
            lum = float(g @ np.array(REC709_LUMA))
            wb = lum / g
            cal.append({"whiteBalance": {"r": round(wb[0], 6), "g": round(wb[1], 6), "b": round(wb[2], 6)},
                        "intensity": round(1.0 / lum, 6)})
        doc["lightsCalibration"] = cal
    return json.dumps(doc, indent=1) + "\n"


def image_width_mm(camera: dict | None) -> float | None:
    """Width of the field of view on the baseplate (z = 0) for a camera looking down."""
    if not camera or "fx" not in camera or "position_mm" not in camera:
        return None
    return float(camera["width"] * camera["position_mm"][2] / camera["fx"])
