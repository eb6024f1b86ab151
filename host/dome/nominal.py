"""The dome's nominal geometry: where the lamps are by design (before calibration measures them), in the dome
frame (mm; origin at the baseplate centre, z up toward the camera, x image right, y image top)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class DomeGeometry:
    radius_mm: float = 520.0
    tiers_deg: tuple = (8.0, 25.0, 45.0, 65.0, 82.0)   # lamp elevations: lowest below 10 deg, one at 45 deg
    per_tier: tuple = (20, 16, 14, 10, 4)              # 64 lamps

    def nominal_positions(self) -> np.ndarray:
        """(64, 3) lamp centroids in mm, tier by tier, azimuths staggered between tiers."""
        out = []
        for t, (el, n) in enumerate(zip(self.tiers_deg, self.per_tier)):
            el = np.radians(el)
            for i in range(n):
                az = 2 * np.pi * (i + 0.5 * (t % 2)) / n
                out.append([self.radius_mm * np.cos(el) * np.cos(az), self.radius_mm * np.cos(el) * np.sin(az),
                            self.radius_mm * np.sin(el)])
        return np.array(out)
