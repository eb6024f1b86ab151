"""The DiLiGenT photometric-stereo benchmark's folder layout, read as a stack: `filenames.txt` (the images, one per
line), `light_directions.txt` and `light_intensities.txt` (one row per image: x y z; r g b), `mask.png`, 16-bit
linear PNGs, and the ground truth `Normal_gt.txt` (H·W rows of nx ny nz, row by row) or `Normal_gt.png`. Its axes
are ours (x image right, y image top, z toward the camera); its lights are far (directions only). stack.open_stack
makes the Stack of it."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

FILENAMES, DIRECTIONS, INTENSITIES, MASK = "filenames.txt", "light_directions.txt", "light_intensities.txt", "mask.png"
NORMALS = ("Normal_gt.txt", "Normal_gt.png", "normal.txt")


class LayoutError(ValueError):
    """The folder is not a sound DiLiGenT layout; the message names the file and what is wrong."""


@dataclass
class Layout:
    """What a DiLiGenT folder holds: image files (relative), (N, 3) unit directions, (N, 3) RGB intensities,
    and the mask's and the ground-truth normals' file names (None when absent)."""

    files: list[str]
    directions: np.ndarray
    intensities: np.ndarray
    mask: str | None
    normals: str | None


def is_diligent(folder: Path) -> bool:
    return (Path(folder) / FILENAMES).is_file() and (Path(folder) / DIRECTIONS).is_file()


def _rows(path: Path, n: int, what: str) -> np.ndarray:
    """(n, 3) float rows of a whitespace-separated text file; LayoutError naming the file and what is wrong."""
    try:
        rows = np.loadtxt(path, ndmin=2)
    except ValueError as exc:
        raise LayoutError(f"{path}: not rows of three numbers ({exc})") from None
    if rows.shape != (n, 3):
        raise LayoutError(f"{path}: {rows.shape[0]} rows of {rows.shape[1]} numbers; {FILENAMES} lists {n} images, "
                         f"so {n} rows of {what} are needed")
    return rows


def read_layout(folder: Path) -> Layout:
    """The layout of a DiLiGenT object folder, checked: every image there, one direction and intensity each."""
    folder = Path(folder)
    names = [ln.strip() for ln in (folder / FILENAMES).read_text().splitlines() if ln.strip()]
    if not names:
        raise LayoutError(f"{folder / FILENAMES}: lists no image")
    missing = [n for n in names if not (folder / n).is_file()]
    if missing:
        raise LayoutError(f"{folder / FILENAMES}: {len(missing)} image(s) missing, the first {missing[0]}")
    dirs = _rows(folder / DIRECTIONS, len(names), "light directions (x y z)")
    norms = np.linalg.norm(dirs, axis=1)
    if not (norms > 0).all():
        raise LayoutError(f"{folder / DIRECTIONS}: row {int(np.argmin(norms)) + 1} is a zero direction")
    gains = (_rows(folder / INTENSITIES, len(names), "light intensities (r g b)")
             if (folder / INTENSITIES).exists() else np.ones((len(names), 3)))
    if not (gains > 0).all():
        raise LayoutError(f"{folder / INTENSITIES}: every intensity must be positive")
    return Layout(names, dirs / norms[:, None], gains, MASK if (folder / MASK).exists() else None,
                  next((n for n in NORMALS if (folder / n).exists()), None))
