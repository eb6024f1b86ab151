"""Fitting speed and memory: the full fit (steps 1-5, adaptive, tiled and streaming) of a large synthetic stack,
against a straightforward vectorised numpy version of step 1 (the paper's cumulative band) run on the same
strips in the same run.

The stack: the synthetic metal relief (Lorentzian lobe, near light, cast shadows, noise) rendered at the asked
size by the generator (dome.sim.synth: about 100 s per megapixel, once), stored as 64 uncompressed 16-bit TIFFs
(as a camera writes them; zip-compressed ones take 8x longer to decode, about 2.4 s of CPU per megapixel of 64
images, JPEGs 0.5 s), cached in build/bench/. With --tiled, a 640x480 rendering tiled up to the size instead (the
figures before 2026-12-13): quick to make, but its outer tiles show the centre's shading under the lamps' angles
for pixels far from the centre, an inconsistent stack on which the fit works harder than on any capture.
The fit runs in a child process so its peak RSS is its own.
Also prints the relight time of one full-size frame and the flyover's frames per second at 1080p.
Last line: fit megapixels=P lamps=K seconds=S peak_rss_mib=R reference_seconds=T ratio=T/S
Usage: python bench/fit.py [--megapixels 10] [--pool 3] [--tiled]
"""
import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _size(mp: float) -> tuple[int, int]:
    w = int(round(np.sqrt(mp * 1e6 * 4 / 3)))
    return w, int(round(w * 3 / 4))


def make_rendered_stack(mp: float) -> Path:
    """The relief rendered at full size (cached), rewritten as uncompressed TIFFs."""
    from dome import stack as st
    from dome.sim import synth

    w, h = _size(mp)
    out = ROOT / f"build/bench/fit-{w}x{h}-render"
    if (out / "stack.json").exists():
        return out
    src = ROOT / f"build/bench/fit-{w}x{h}-render-src"
    if not (src / "stack.json").exists():
        t = time.perf_counter()
        synth.generate(src, synth.Scene(camera=synth.CameraModel(width=w, height=h, field_mm=64.0)),
                       progress=lambda i, n: print(f"\rrendering {w}x{h}: lamp {i}/{n}", end="", file=sys.stderr,
                                                   flush=True))
        print(f" ({time.perf_counter() - t:.0f} s)", file=sys.stderr)
    s = st.open_stack(src)
    (out / "images").mkdir(parents=True, exist_ok=True)
    for i, im in enumerate(s.images):
        st.write_image(out / im.file, s.read(i), "uint16", {"compression": "none"})
        print(f"\rstoring uncompressed {i + 1}/{len(s.images)}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    m = json.loads((src / "stack.json").read_text())
    st.write_manifest(out, "bench", s.lamps, [st.StackImage(lamp=im.lamp, file=im.file) for im in s.images],
                      camera=m["camera"])
    return out


def base_stack() -> Path:
    """The 640x480 rendering (cached): the tiled stack's tile, and the kernels' warm-up."""
    from dome.sim import synth

    base = ROOT / "build/bench/fit-base"
    if not (base / "stack.json").exists():
        print("rendering the 640x480 base stack ...", file=sys.stderr)
        synth.generate(base, synth.Scene(camera=synth.CameraModel(width=640, height=480, field_mm=64.0)))
    return base


def make_stack(mp: float) -> Path:
    """A 640x480 rendering tiled up to the size (cached; --tiled)."""
    from dome import stack as st

    w, h = _size(mp)
    out = ROOT / f"build/bench/fit-{w}x{h}-tiff"
    if (out / "stack.json").exists():
        return out
    base = base_stack()
    s = st.open_stack(base)
    (out / "images").mkdir(parents=True, exist_ok=True)
    ry, rx = -(-h // 480), -(-w // 640)
    for i, im in enumerate(s.images):
        img = s.read(i)
        big = np.tile(img, (ry, rx, 1))[:h, :w]
        st.write_image(out / im.file, big, "uint16", {"compression": "none"})
        print(f"\rtiling {i + 1}/{len(s.images)}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    m = json.loads((base / "stack.json").read_text())
    cam = dict(m["camera"], width=w, height=h, cx=(w - 1) / 2, cy=(h - 1) / 2)
    st.write_manifest(out, "bench", s.lamps, [st.StackImage(lamp=im.lamp, file=im.file) for im in s.images],
                      camera=cam)
    return out


def child_fit(path: str, out: str, pool: int):
    from dome.fit import FitParams, fit_stack

    # Compile outside the timing (numba caches it on disk after the first run anyway).
    small = base_stack()
    fit_stack(small, out + "-warm", FitParams(pool=pool, strip_pixels=1 << 14))
    t = time.perf_counter()
    res = fit_stack(path, out, FitParams(pool=pool))
    sec = time.perf_counter() - t
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"seconds": sec, "peak_rss_mib": rss, "megapixels": res.megapixels, "lamps": res.lamps,
                      "stats": res.stats}))


def reference(path: Path, pool: int) -> float:
    from dome import stack as st
    from dome.fit.geometry import light_geometry
    from dome.fit.reference import bounded_regression, light_vectors
    from dome.fit.strips import StripReader

    s = st.open_stack(path)
    geom = light_geometry(s)
    reader = StripReader(s)
    H, W = reader.height, reader.width
    rows = max(1, (1 << 16) // W)
    t = time.perf_counter()
    for y0 in range(0, H, rows):
        y1 = min(H, y0 + rows)
        pix = np.stack(reader.read(y0, y1), axis=2)        # (rows, W, K, 3): the layout the reference takes
        L, fall = light_vectors((y1 - y0, W), geom, y0)
        bounded_regression(pix, L, fall, pool=pool)
    reader.close()
    return time.perf_counter() - t


def render_figures(fit_out: Path) -> str:
    """Relight time of one full-size frame and flyover frames per second at 1080p (pan and zoom on)."""
    from dome.fit.flyover import parse_keys, write_flyover
    from dome.fit.relight import load_maps, parse_lights, relight

    maps = load_maps(fit_out)
    lights, _ = parse_lights(["30,40"])
    relight(maps, lights)
    t = time.perf_counter()
    for _ in range(5):
        relight(maps, lights)
    rel = (time.perf_counter() - t) / 5
    H, W = maps.shape
    info = write_flyover(maps, parse_keys(f"0,30;15,45,{W // 4},{H // 4},{W // 2},{H // 2}"),
                         ROOT / "build/bench/flyover.mp4")
    return (f"relight {H * W / 1e6:.1f} MP frame: {rel:.3f} s; flyover 1920x1080 with pan/zoom: "
            f"{info['frames']} frames at {info['fps']} frames/s")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--megapixels", type=float, default=10.0)
    ap.add_argument("--pool", type=int, default=1, choices=[1, 3])
    ap.add_argument("--tiled", action="store_true", help="a 640x480 rendering tiled up (the earlier figures)")
    ap.add_argument("--child", nargs=2)
    a = ap.parse_args()
    if a.child:
        child_fit(a.child[0], a.child[1], a.pool)
        return
    path = make_stack(a.megapixels) if a.tiled else make_rendered_stack(a.megapixels)
    base_stack()        # (rendered here, if not yet cached: in the child its memory would count as the fit's)
    out = ROOT / "build/bench/fit-out"
    r = subprocess.run([sys.executable, __file__, "--child", str(path), str(out), "--pool", str(a.pool)],
                       capture_output=True, text=True, check=True)
    child = json.loads(r.stdout.strip().splitlines()[-1])
    ref = reference(path, a.pool)
    m = json.loads((out / "fit.json").read_text())
    print(render_figures(out))
    st = child["stats"]
    print(f"stack: {path.name} ({'tiled' if a.tiled else 'rendered at full size'})")
    print(f"fit mode: adaptive, pool {a.pool}; valid {m['stats']['valid_fraction']:.3f}; "
          f"{child['megapixels'] / child['seconds']:.3f} MP/s; reference: numpy cumulative band, step 1 only")
    print(f"fit wall split: kernels {st['kernel_seconds']:.2f} s, waiting for strips {st['read_wait_seconds']:.2f} s, "
          f"last maps written {st['write_seconds']:.2f} s (the others while fitting)")
    print(f"fit megapixels={child['megapixels']:.2f} lamps={child['lamps']} seconds={child['seconds']:.2f} "
          f"peak_rss_mib={child['peak_rss_mib']:.0f} reference_seconds={ref:.2f} ratio={ref / child['seconds']:.3f}")


if __name__ == "__main__":
    main()
