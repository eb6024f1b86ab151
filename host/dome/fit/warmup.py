"""Compile the fitting and rendering kernels once, into numba's disk cache (`make setup` runs this), so that every
fit, relighting and flyover after it loads them from there.

Why: numba compiles a kernel the first time a process calls it and caches it on disk, and code compiled in the
process and code loaded from the cache are optimised differently (numba issue 10617): the fit in the process
that compiles came out different in the last bits, and in a few ill-conditioned pixels by more (item9: 0.005 deg
mean, a handful by up to 26 deg), from every fit that loads the cache. With the kernels compiled here, the first
fit after an install is like every other one, and does not spend minutes compiling either.

numba checks a cached kernel against its own file only, so a kernel calling one in another file that changed
would load a stale copy (kernels/__init__.py). The warm-up therefore clears every cached kernel of the fit's files
when any of those files changed since its last run (clear_stale_cache), and compiles them all again.

Run: `python -m dome.fit.warmup` (prints what it compiled; nothing to compile when the cache is current)."""
from __future__ import annotations

import hashlib
import sys
import tempfile
from pathlib import Path

import numpy as np

from .. import stack as st
from ..lightfiles import lp_text


FIT = Path(__file__).parent
KERNEL_SOURCES = sorted((FIT / "kernels").glob("*.py")) + [FIT / "flyover.py"]   # every file with numba kernels
CACHE_STAMP = FIT / "kernels" / "__pycache__" / "sources.sha256"     # the sources the cache was compiled from


def dispatchers() -> dict:
    """Every compiled kernel of the fit and the renderers that a fit, a relighting or a flyover calls from
    Python, by name ("strip.fit_strip_kernel")."""
    import importlib

    found = {}
    for path in KERNEL_SOURCES:
        if path.stem == "__init__":
            continue
        module = importlib.import_module(f"{__package__}{'.kernels' if path.parent.name == 'kernels' else ''}"
                                         f".{path.stem}")
        for name, obj in vars(module).items():
            if hasattr(obj, "stats") and hasattr(obj, "overloads") and obj.__module__ == module.__name__:
                found[f"{path.stem}.{name}"] = obj
    return found


def sources_digest(sources: list[Path]) -> str:
    h = hashlib.sha256()
    for path in sources:
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def clear_stale_cache(sources: list[Path], stamp: Path) -> list[Path]:
    """When `sources` differ from those `stamp` records, remove numba's cache files (*.nbi, *.nbc) of every one of
    them (each source's __pycache__ beside it) and return them; the caller records the new digest once it has
    compiled (write_stamp). A missing stamp counts as changed."""
    digest = sources_digest(sources)
    if stamp.exists() and stamp.read_text().strip() == digest:
        return []
    removed = []
    for path in sources:
        for f in sorted((path.parent / "__pycache__").glob(f"{path.stem}.*.nb[ic]")):
            f.unlink(missing_ok=True)
            removed.append(f)
    return removed


def write_stamp(sources: list[Path], stamp: Path):
    stamp.parent.mkdir(parents=True, exist_ok=True)
    stamp.write_text(sources_digest(sources) + "\n")


def compiled_here() -> list[str]:
    """The kernels this process compiled rather than loaded from the cache (numba's per-dispatcher counts)."""
    return sorted(name for name, d in dispatchers().items() if sum(d.stats.cache_misses.values()))


def write_lp(stack: st.Stack, folder: Path) -> Path:
    """The stack's images as 8-bit sRGB JPEGs in an RTIBuilder/relight `.lp` folder (directions only)."""
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for i, im in enumerate(stack.images):
        name = f"{im.lamp:02d}.jpg"
        st.write_image(folder / name, st.linear_to_srgb(np.clip(stack.read(i), 0, 1)), "uint8", durable=False)
        entries.append((name, stack.lamp(im.lamp).direction))
    (folder / "dirs.lp").write_text(lp_text(entries))
    return folder


def warm_up() -> list[str]:
    """Fit, relight and render a tiny synthetic stack the ways the daemon and `dome` do (a session's 16-bit
    linear TIFFs with lamp positions; an `.lp` folder of JPEGs with directions only; relighting by direction
    and by position; flyover frames in R'G'B' and Y'CbCr). Returns the kernels compiled."""
    from ..sim import synth
    from .flyover import FrameRenderer, trajectory, parse_keys
    from .geometry import light_from_azel
    from .pipeline import fit_stack
    from .relight import load_maps, relight

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        stack = synth.generate(tmp / "stack", synth.Scene(camera=synth.CameraModel(64, 48)))
        fit_stack(stack, tmp / "fit16")
        fit_stack(write_lp(stack, tmp / "lp"), tmp / "fit8")
        for fit in ("fit16", "fit8"):
            maps = load_maps(tmp / fit)
            relight(maps, light_from_azel(30, 40)[None, :])
            if fit == "fit16":
                relight(maps, np.array([[100.0, 50.0, 300.0]]), near=True)
            renderer = FrameRenderer(maps, 32, 18)
            for light, crop in trajectory(parse_keys("0,30;1,30,8,8,32,24"), maps.shape, 1.0):
                renderer.render(light, crop)
                renderer.render_yuv420(light, crop)
    return compiled_here()


def main() -> int:
    stale = clear_stale_cache(KERNEL_SOURCES, CACHE_STAMP)
    if stale:
        print(f"fit kernels: the sources changed, {len(stale)} cached files cleared")
    compiled = warm_up()
    write_stamp(KERNEL_SOURCES, CACHE_STAMP)
    print(f"fit kernels compiled into numba's cache: {', '.join(compiled)}" if compiled
          else "fit kernels: numba's cache is current, nothing compiled")
    return 0


if __name__ == "__main__":
    sys.exit(main())
