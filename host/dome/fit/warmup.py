"""Compile the fitting and rendering kernels once, into numba's disk cache (`make setup` runs this), so that every
fit, relighting and flyover after it loads them from there.

Why: numba compiles a kernel the first time a process calls it and caches it on disk, and code compiled in the
process and code loaded from the cache are optimised differently (numba issue 10617): the fit in the process
that compiles came out different in the last bits, and in a few ill-conditioned pixels by more (item9: 0.005 deg
mean, a handful by up to 26 deg), from every fit that loads the cache. With the kernels compiled here, the first
fit after an install is like every other one, and does not spend minutes compiling either.

Run: `python -m dome.fit.warmup` (prints what it compiled; nothing to compile when the cache is current)."""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

from .. import stack as st
from ..lightfiles import lp_text


def dispatchers() -> dict:
    """Every compiled kernel of the fit and the renderers that a fit, a relighting or a flyover calls from
    Python, by name."""
    from . import flyover, kernels
    found = {}
    for module in (kernels, flyover):
        for name, obj in vars(module).items():
            if hasattr(obj, "stats") and hasattr(obj, "overloads") and obj.__module__ == module.__name__:
                found[f"{module.__name__.rsplit('.', 1)[1]}.{name}"] = obj
    return found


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
    compiled = warm_up()
    print(f"fit kernels compiled into numba's cache: {', '.join(compiled)}" if compiled
          else "fit kernels: numba's cache is current, nothing compiled")
    return 0


if __name__ == "__main__":
    sys.exit(main())
