"""A fit's maps as an image pyramid for the web viewer: level 0 is the fit itself, each level above it half the size
(2x2 blocks averaged, NaN-aware; the unit vectors renormalised), so a large fit opens at once from a small level
and detail is read from a finer one only for the part on screen."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import stack as st
from .pipeline import read_map

# The viewer's maps: file, channels; "lobe" stacks pa, ps, fa, fs.
MAPS = {"normal": ("normals.exr",), "albedo": ("albedo.exr",), "axis": ("lobe_axis.exr",),
        "specular_colour": ("specular_colour.exr",), "lobe": ("pa.exr", "ps.exr", "fa.exr", "fs.exr"),
        "ambient": ("ambient.exr",)}
UNIT = ("normal", "axis")          # renormalised after averaging


def half(arr: np.ndarray, unit: bool = False) -> np.ndarray:
    """(H, W, C) -> (ceil(H/2), ceil(W/2), C): each 2x2 block's mean over its finite values (NaN where none),
    an odd last row or column averaged with itself; unit vectors renormalised."""
    if arr.shape[0] % 2:
        arr = np.concatenate([arr, arr[-1:]], axis=0)
    if arr.shape[1] % 2:
        arr = np.concatenate([arr, arr[:, -1:]], axis=1)
    h, w, c = arr.shape
    blocks = arr.reshape(h // 2, 2, w // 2, 2, c)
    finite = np.isfinite(blocks)
    n = finite.sum(axis=(1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(finite, blocks, 0).sum(axis=(1, 3)) / n
    if unit:
        norm = np.linalg.norm(out, axis=2, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            out = out / norm
    return out.astype(np.float32)


class Pyramid:
    """The maps of one fit folder by level. Level 0 is read only when asked for; every level above it is kept in
    fit/viewer/ once made (level K.npz, of the fit's fit.json as it was), so a fit opens at its small level without
    its full maps being read again (`dome fit` and the daemon make them after every fit: build())."""

    def __init__(self, fit_dir: Path):
        self.fit_dir = Path(fit_dir)
        self.manifest = json.loads((self.fit_dir / "fit.json").read_text())
        present = set(self.manifest.get("maps", []))
        self.names = [name for name, files in MAPS.items() if all(f in present for f in files)]
        spec = st.image_spec(self.fit_dir / "normals.exr")
        self.width, self.height = spec.width, spec.height
        self.stamp = (self.fit_dir / "fit.json").stat().st_mtime_ns
        self.levels: dict[int, dict[str, np.ndarray]] = {}

    def size(self, level: int) -> tuple[int, int]:
        """(width, height) of a level."""
        w, h = self.width, self.height
        for _ in range(level):
            h, w = -(-h // 2), -(-w // 2)
        return w, h

    def level_for(self, max_width: int) -> int:
        """The finest level no wider than max_width (the top one for a tiny fit)."""
        level = 0
        while self.size(level)[0] > max_width and self.size(level)[0] > 1:
            level += 1
        return level

    def _cached(self, k: int) -> Path:
        return self.fit_dir / "viewer" / f"level{k}.npz"

    def level(self, k: int) -> dict[str, np.ndarray]:
        if k in self.levels:
            return self.levels[k]
        path = self._cached(k)
        if k == 0:
            out = {name: np.concatenate([read_map(self.fit_dir, f) for f in MAPS[name]], axis=2) for name in self.names}
        elif path.exists():
            with np.load(path) as z:
                out = {name: z[name] for name in self.names} if int(z["stamp"]) == self.stamp else None
            if out is None:
                path.unlink()
                return self.level(k)
        else:
            out = {name: half(arr, name in UNIT) for name, arr in self.level(k - 1).items()}
            try:
                path.parent.mkdir(exist_ok=True)
                tmp = path.with_suffix(".part.npz")
                np.savez(tmp, stamp=np.int64(self.stamp), **out)
                tmp.replace(path)
            except OSError:
                pass                    # (a read-only fit: made again next time)
        self.levels[k] = out
        return out

    def window(self, name: str, level: int, x: int, y: int, w: int, h: int) -> np.ndarray:
        """Map `name` of `level`, the window [x, x+w) x [y, y+h) clipped to it: (h', w', C) float32. Of level 0
        (the fit's own maps) only the window's rows are read, unless the whole level is in memory already."""
        W, H = self.size(level)
        x0, y0, x1, y1 = max(0, x), max(0, y), min(W, x + w), min(H, y + h)
        if level == 0 and 0 not in self.levels:
            return np.concatenate([_rows(self.fit_dir / f, y0, max(y0, y1))[:, x0:max(x0, x1)]
                                   for f in MAPS[name]], axis=2)
        return self.level(level)[name][y0:y1, x0:x1]


def _rows(path: Path, y0: int, y1: int) -> np.ndarray:
    """Rows [y0, y1) of an EXR map: (rows, W, C) float32 (an EXR is stored in bands of rows: only those are read)."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ValueError(f"cannot read {path}: {oiio.geterror()}")
    try:
        spec = inp.spec()
        if y1 <= y0:
            return np.zeros((0, spec.width, spec.nchannels), np.float32)
        arr = inp.read_scanlines(0, 0, y0, y1, 0, 0, spec.nchannels, "float")
    finally:
        inp.close()
    return np.asarray(arr, dtype=np.float32).reshape(y1 - y0, spec.width, -1)


def visibility_rows(fit_dir: Path, y0: int, y1: int) -> np.ndarray | None:
    """Rows [y0, y1) of the fit's visibility.tif as (rows, W, B) uint8, packed as the fit writes it (B = lamps / 4:
    2 bits a lamp); None when the fit has none. Level 0 only: packed levels do not average."""
    import OpenImageIO as oiio

    path = Path(fit_dir) / "visibility.tif"
    if not path.exists():
        return None
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ValueError(f"cannot read {path}: {oiio.geterror()}")
    try:
        spec = inp.spec()
        arr = inp.read_scanlines(0, 0, y0, max(y0 + 1, y1), 0, 0, spec.nchannels, "uint8")
    finally:
        inp.close()
    return np.asarray(arr, dtype=np.uint8).reshape(max(1, y1 - y0), spec.width, -1)[:max(0, y1 - y0)]


OVERVIEW_WIDTH = 1024              # px: the level a fit opens at in the viewer is the finest no wider than this


def build(fit_dir: Path) -> int:
    """Make a fit's pyramid up to its overview level (kept in fit/viewer/); returns that level."""
    pyr = Pyramid(fit_dir)
    top = pyr.level_for(OVERVIEW_WIDTH)
    pyr.level(top)
    return top
