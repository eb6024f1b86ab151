"""The focus aid's figure: how sharp a region of a preview frame is, normalised so that it peaks at best focus
whatever the scene's brightness and contrast, and its running peak while the operator turns the focus ring."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .colour import REC709_LUMA


def centre_box(width: int, height: int, share: float = 0.25) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) pixels: the centred box `share` of the frame's width and height (the default region)."""
    w, h = max(1, int(width * share)), max(1, int(height * share))
    x0, y0 = (width - w) // 2, (height - h) // 2
    return x0, y0, x0 + w, y0 + h


def sharpness(image: np.ndarray, box: tuple[int, int, int, int] | None = None) -> float:
    """The normalised gradient energy of the region box (x0, y0, x1, y1; default centre_box) of image (H, W) or
    (H, W, C), any scale: mean |grad I|^2 / var(I), in 1/pixel^2. Blur lowers the gradients much more than the
    variance, and both scale alike with contrast, so the figure peaks at best focus for any scene; 0 for a flat
    region."""
    a = np.asarray(image, dtype=np.float32)
    if a.ndim == 3:
        a = a[..., :3] @ np.asarray(REC709_LUMA, dtype=np.float32) if a.shape[2] >= 3 else a[..., 0]
    H, W = a.shape
    x0, y0, x1, y1 = box if box is not None else centre_box(W, H)
    if not (0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H) or x1 - x0 < 3 or y1 - y0 < 3:
        raise ValueError(f"focus box {x0},{y0},{x1},{y1}: must lie inside the {W}x{H} frame, at least 3 x 3 pixels")
    r = a[y0:y1, x0:x1]
    var = float(r.var())
    if var <= 1e-12:
        return 0.0
    gx, gy = np.diff(r, axis=1), np.diff(r, axis=0)
    return float(((gx ** 2).mean() + (gy ** 2).mean()) / var)


@dataclass
class FocusTracker:
    """The figure of each preview frame and the best seen since the last reset (the operator's "best so far")."""
    best: float = 0.0
    last: float = 0.0
    frames: int = 0

    def update(self, figure: float) -> float:
        self.last, self.frames = figure, self.frames + 1
        self.best = max(self.best, figure)
        return self.best

    def reset(self):
        self.best = self.last = 0.0
        self.frames = 0
