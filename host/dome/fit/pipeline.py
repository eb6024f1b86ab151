"""The photometric fit of a whole stack, tiled and streaming: strips of rows are read from every image (the next
strip read while the current one is fitted), fitted on every core, and written to the output maps, so peak memory
depends on the strip size, not the image size.

Outputs (float EXR, dome-frame axes: x image right, y image top, z toward the camera):
    normals.exr (3), albedo.exr (3, linear RGB), normals_ls.exr (3, the plain least-squares baseline),
    quotient_max.exr, specular_normal.exr (3), specular_vector.exr (3), specular_angle.exr (degrees),
    specular_colour.exr (3), pa.exr, ps.exr (degrees), fa.exr (per degree), fs.exr, lobe_rms.exr, lobe_axis.exr (3: the
    direction w is measured from), ambient.exr (3, linear RGB: the mean light of the lamps behind the surface,
    which give it no direct light: relighting's floor), residual.exr,
    samples.exr (samples used by step 1), valid.png (1 = fitted), fit.json (parameters, geometry, statistics);
    visibility.tif (uint8, ceil(K/4) channels: each lamp's visibility, 2 bits per lamp, see read_visibility).
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .. import stack as st
from ..atomic import atomic_write_json
from .geometry import LightGeometry, light_geometry
from .kernels.layout import HIST_HI, HIST_LO, MODEL_NAMES, NCH, VIS_BITS, VIS_PER_BYTE, VIS_TOP, group_views
from .kernels.strip import FitSetup, Strip, StripMaps, fit_strip
from .params import FitParams
from .strips import FitError, MapWriter, StripReader, read_mask

SCHEMA = "dome-fit/1"
VISIBILITY_LAYOUT = (f"{VIS_BITS} bits per lamp, lamps in the fit's order (fit.json 'lamps'): lamp k at bits "
                     f"{VIS_BITS}*(k % {VIS_PER_BYTE}) of channel k // {VIS_PER_BYTE}; level / {VIS_TOP} = the light "
                     "measured over the light the fitted model predicts, clipped to 1")
NO_POINTS = np.zeros((0, 0, 3))          # fit_strip's pts when the pinhole model serves
# (file, kernel channel group, channel names)
MAPS = [("normals.exr", "normal", "XYZ"), ("albedo.exr", "albedo", "RGB"), ("normals_ls.exr", "normal_ls", "XYZ"),
        ("albedo_ls.exr", "albedo_ls", "Y"), ("samples.exr", "used", "Y"), ("residual.exr", "residual", "Y"),
        ("quotient_max.exr", "quotient_max", "Y"), ("specular_normal.exr", "specular_normal", "XYZ"),
        ("specular_vector.exr", "specular_vector", "XYZ"), ("specular_angle.exr", "specular_angle", "Y"),
        ("specular_colour.exr", "specular_colour", "RGB"), ("pa.exr", "pa", "Y"), ("ps.exr", "ps", "Y"),
        ("fa.exr", "fa", "Y"), ("fs.exr", "fs", "Y"), ("lobe_rms.exr", "lobe_rms", "Y"),
        ("lobe_axis.exr", "lobe_axis", "XYZ"), ("ambient.exr", "ambient", "RGB"), ("model.exr", "model", "Y")]


@dataclass
class FitResult:
    out: Path
    width: int
    height: int
    lamps: int
    seconds: float
    stats: dict = field(default_factory=dict)
    histogram: np.ndarray | None = None
    scatter: np.ndarray | None = None      # (n, 3): normal zenith, specular-normal zenith, their angle (degrees)

    @property
    def megapixels(self) -> float:
        return self.width * self.height / 1e6


def subset(stack: st.Stack, exclude: list[int] | None = None) -> st.Stack:
    """The stack without the images of lamps in `exclude` (for leave-one-out)."""
    if not exclude:
        return stack
    images = [im for im in stack.images if im.lamp not in set(exclude)]
    return replace(stack, images=images)


def lamp_gains(stack: st.Stack) -> np.ndarray:
    """(K, 3) per-lamp, per-channel intensity factors, image order (1 where the stack has none)."""
    return np.array([stack.lamp(im.lamp).gain or (1.0, 1.0, 1.0) for im in stack.images], dtype=np.float64)


NO_BEAM = np.ones((0, 1, 1))


def lamp_beams(stack: st.Stack) -> np.ndarray:
    """(K, rows, cols) each lamp's beam falloff over the image (its cells' centres; the kernel interpolates
    bilinearly between them), image order; a lamp without one is flat, a cell without a reading (saturated, off the
    card) takes its nearest cell's. NO_BEAM (K = 0) when no lamp has one. FitError for grids of unequal size."""
    from scipy import ndimage

    grids = [stack.lamp(im.lamp).beam for im in stack.images]
    shapes = {np.shape(g) for g in grids if g is not None}
    if not shapes:
        return NO_BEAM
    if len(shapes) > 1:
        raise FitError(f"{stack.name}: the lamps' beam grids differ in size ({', '.join(map(str, sorted(shapes)))}): "
                       "measure them on one grid (dome calibrate --target white --grid ROWSxCOLS)")
    shape = shapes.pop()
    out = np.ones((len(grids),) + shape)
    for k, g in enumerate(grids):
        if g is None:
            continue
        a = np.array(g, dtype=np.float64)
        bad = ~np.isfinite(a) | (a <= 0)
        if bad.all():
            continue
        if bad.any():
            idx = ndimage.distance_transform_edt(bad, return_distances=False, return_indices=True)
            a = a[tuple(idx)]
        out[k] = a
    return out


def fit_stack(source, out, params: FitParams | None = None, *, mask=None, exclude: list[int] | None = None,
              far: bool = False, progress=None, workers_note: str | None = None) -> FitResult:
    """Fit the stack (a stack folder, session folder, .lp folder or an open Stack) into maps in folder `out`.

    mask: an image path or (H, W) array (nonzero = fit; default: the stack's own mask, if it has one). exclude: lamp
    indices to leave out.
    progress(done_rows, total_rows) is called after every strip. Raises FitError / StackError on unusable input."""
    params = (params or FitParams()).validate()
    stack = source if isinstance(source, st.Stack) else st.open_stack(Path(source))
    stack = subset(stack, exclude)
    K = len(stack.images)
    if K < params.min_samples:
        raise FitError(f"{stack.name}: {K} images; the fit needs at least {params.min_samples} lamps")
    try:
        geom = light_geometry(stack, params.surface_height_mm, far=far)
    except (KeyError, ValueError) as exc:
        raise FitError(f"{stack.name}: lamp geometry unusable: {exc}") from None
    if len(geom.lamps) != K:
        raise FitError(f"{stack.name}: {len(geom.lamps)} lamp positions for {K} images")
    if not np.all(np.isfinite(geom.lamps)):
        raise FitError(f"{stack.name}: a lamp position or direction is not a number")
    beams = lamp_beams(stack)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    reader = StripReader(stack, native=True)
    H, W = reader.height, reader.width
    if mask is None and stack.mask:                 # the stack's own object mask (a benchmark's mask.png)
        mask = stack.root / stack.mask
    if mask is not None:
        mask = read_mask(mask, (H, W)) if not isinstance(mask, np.ndarray) else (mask != 0).astype(np.uint8)
        if mask.shape != (H, W):
            reader.close()
            raise FitError(f"mask is {mask.shape[1]}x{mask.shape[0]}, the stack is {W}x{H}")
        if not mask.any():
            reader.close()
            raise FitError("the mask excludes every pixel: nothing to fit")
    gains = lamp_gains(stack)
    attrs = {"dome:frame": "x image right, y image top, z toward the camera", "dome:stack": str(stack.root)}
    writers = []
    try:
        writers = [MapWriter(out / f, W, H, list(ch), "float", attrs, params.map_compression) for f, _, ch in MAPS]
        writers.append(MapWriter(out / "valid.png", W, H, ["Y"], "uint8"))
        if params.write_quotients:
            writers.append(MapWriter(out / "quotients.exr", W, H, [f"q{im.lamp:02d}" for im in stack.images],
                                     "float", attrs, params.map_compression))
        if params.write_visibility:
            names = [f"v{j:02d}" for j in range(visibility_channels(K))]
            # (PackBits: the levels are mostly runs of 'lit' bytes; on the 10 MP bench fit 28 MB against zip's 6 MB,
            # but 0.4 against 3.0 s of CPU, which the writer's thread takes from the kernels beside it)
            writers.append(MapWriter(out / "visibility.tif", W, H, names, "uint8",
                                     dict(attrs, **{"dome:visibility": VISIBILITY_LAYOUT}), "packbits"))
        result = _run(reader, stack, geom, gains, beams, params, mask, writers, progress, out)
        for w in writers:
            w.commit()
    except BaseException:
        for w in writers:
            w.discard()
        raise
    finally:
        reader.close()
    manifest = {"schema": SCHEMA, "stack": str(stack.root), "name": stack.name, "width": W, "height": H,
                "lamps": [im.lamp for im in stack.images], "excluded": sorted(exclude or []),
                "geometry": {"near": geom.near, "description": geom.describe(),
                             "lamps": np.round(geom.lamps, 6).tolist(), "camera": geom.camera,
                             "surface_height_mm": geom.surface_height_mm, "reference_mm": geom.reference_mm},
                "gains": np.round(gains, 6).tolist(), "encoding": stack.encoding,
                "beam_grid": list(beams.shape[1:]) if beams.shape[0] else None,
                "params": params.as_dict(), "seconds": round(result.seconds, 3), "stats": result.stats,
                "histogram": {"log10_range": [HIST_LO, HIST_HI], "counts": result.histogram.tolist()},
                "maps": [f for f, _, _ in MAPS] + ["valid.png"] + (["quotients.exr"] if params.write_quotients else [])
                + (["visibility.tif"] if params.write_visibility else []),
                "truth": _truth_paths(stack)}
    if workers_note:
        manifest["worker"] = workers_note
    atomic_write_json(out / "fit.json", manifest)
    if result.scatter is not None:
        np.save(out / ".scatter.npy", result.scatter)     # the report's specular-vs-normal plot
    return result


def _truth_paths(stack: st.Stack) -> dict:
    t = stack.truth or {}
    return {k: str(stack.root / t[k]) for k in ("normals", "albedo", "specular", "mask") if k in t}


class _Summary:
    """What fit.json reports of the maps, gathered strip by strip: the quotient histogram, the fitted pixels, a
    subsample's medians and p95s, and the normal/specular scatter of the report."""
    MEDIANS = ("residual", "used", "specular_angle", "pa", "ps", "fa", "fs", "lobe_rms", "quotient_max")

    def __init__(self, H: int, W: int, bins: int):
        self.hist = np.zeros(bins, dtype=np.int64)
        self.stride = max(1, int(np.sqrt(H * W / 20000)))
        self.valid = 0
        self.scatter = []
        self.samples = {k: [] for k in self.MEDIANS}
        self.models = np.zeros(len(MODEL_NAMES), dtype=np.int64)

    def add(self, maps: dict, hist: np.ndarray):
        self.hist += hist.sum(axis=0)
        ok = maps["valid"][:, :, 0] > 0
        self.valid += int(ok.sum())
        codes = maps["model"][ok][:, 0].astype(np.int64)
        self.models += np.bincount(codes, minlength=len(MODEL_NAMES))[:len(MODEL_NAMES)]
        sub = {g: v[::self.stride, ::self.stride] for g, v in maps.items()}
        oks = sub["valid"][:, :, 0] > 0
        if oks.any():
            nz = np.degrees(np.arccos(np.clip(sub["normal"][oks][:, 2], -1, 1)))
            sz = np.degrees(np.arccos(np.clip(sub["specular_normal"][oks][:, 2], -1, 1)))
            self.scatter.append(np.stack([nz, sz, sub["specular_angle"][oks][:, 0]], axis=1))
            for k in self.samples:
                self.samples[k].append(sub[k][oks][:, 0])

    def stats(self) -> dict:
        # (the share of the fitted pixels whose normal each reflectance model gave)
        out = {"models": {name: round(float(n) / max(self.valid, 1), 4) for name, n in zip(MODEL_NAMES, self.models)}}
        for k, parts in self.samples.items():
            v = np.concatenate(parts) if parts else np.array([np.nan])
            v = v[np.isfinite(v)]
            if v.size:
                out[f"{k}_median"] = round(float(np.median(v)), 6)
                out[f"{k}_p95"] = round(float(np.percentile(v, 95)), 6)
        return out


def _fit_setup(reader: StripReader, geom: LightGeometry, gains, params: FitParams, beams=NO_BEAM) -> FitSetup:
    # (the saturation level is of the values as stored: an image with a longer exposure divided out clips lower)
    return FitSetup(G=geom.vector(), lamps=np.ascontiguousarray(geom.lamps, dtype=np.float64),
                    gain=np.ascontiguousarray(gains, dtype=np.float64),
                    wmono=np.asarray(params.mono_weights, dtype=np.float64), prm=params.vector(),
                    pscale=np.ascontiguousarray(reader.pixel_scale, dtype=np.float64),
                    psat=params.saturation * np.asarray(reader.scale, dtype=np.float64),
                    beam=np.ascontiguousarray(beams, dtype=np.float64), height=reader.height)


def _run(reader: StripReader, stack, geom: LightGeometry, gains, beams, params: FitParams, mask, writers, progress,
         out: Path):
    H, W, K = reader.height, reader.width, len(stack.images)
    halo = 1 if params.pool == 3 else 0
    rows = max(1, params.strip_pixels // W)
    setup = _fit_setup(reader, geom, gains, params, beams)
    summary = _Summary(H, W, params.histogram_bins)
    strips = [(y0, min(H, y0 + rows)) for y0 in range(0, H, rows)]
    # Two map buffers in turn: one strip's maps are written to their files (a thread of its own) while the next
    # strip is fitted. Copying and writing ~1.2 GB of maps at 10 MP cost a tenth of the fit's wall time in line.
    out_bufs = [np.empty(rows * W * NCH, dtype=np.float32) for _ in range(2)]
    hist_buf = np.empty(rows * params.histogram_bins, dtype=np.int64)
    nv = visibility_channels(K) if params.write_visibility else 0
    vis_bufs = [np.empty(rows * W * nv, dtype=np.uint8) for _ in range(2)]
    t0 = time.perf_counter()
    t_wait = t_kernel = t_write = 0.0      # where the wall time goes (fit.json "stats")

    def load(i):
        y0, y1 = strips[i]
        a, b = max(0, y0 - halo), min(H, y1 + halo)
        return a, reader.read(a, b)

    def write(maps, result: StripMaps):
        for w, (_, group, _) in zip(writers, MAPS):
            w.write(maps[group])
        writers[len(MAPS)].write(maps["valid"])
        extra = writers[len(MAPS) + 1:]
        if params.write_quotients:
            extra.pop(0).write(result.quotients)
        if params.write_visibility:
            extra.pop(0).write(result.visibility)

    with ThreadPoolExecutor(1) as pool, ThreadPoolExecutor(1) as writer:
        nxt = pool.submit(load, 0)
        pending = [None, None]             # the write of each buffer's maps, not yet finished
        for i, (y0, y1) in enumerate(strips):
            ta = time.perf_counter()
            a, pix = nxt.result()
            if pending[i % 2] is not None:     # the buffer's previous maps must be in their files first
                pending[i % 2].result()
                pending[i % 2] = None
            tb = time.perf_counter()
            if i + 1 < len(strips):
                nxt = pool.submit(load, i + 1)
            nout = y1 - y0
            m = mask[y0:y1] if mask is not None else np.ones((nout, W), dtype=np.uint8)
            strip = Strip(pix=pix, row0=a, first=y0 - a, nout=nout, mask=np.ascontiguousarray(m),
                          points=geom.surface_points(y0, y1, W) if geom.rays else NO_POINTS)
            result = StripMaps(
                out=out_bufs[i % 2][:nout * W * NCH],
                hist=hist_buf[:nout * params.histogram_bins].reshape(nout, params.histogram_bins),
                quotients=np.empty((nout, W, K) if params.write_quotients else (0, 0, 0), dtype=np.float32),
                visibility=vis_bufs[i % 2][:nout * W * nv].reshape((nout, W, nv) if nv else (0, 0, 0)))
            fit_strip(strip, setup, result)
            del pix, strip
            tc = time.perf_counter()
            maps = group_views(result.out, nout, W)
            pending[i % 2] = writer.submit(write, maps, result)
            t_wait, t_kernel = t_wait + tb - ta, t_kernel + tc - tb
            summary.add(maps, result.hist)
            if progress:
                progress(y1, H)
        td = time.perf_counter()
        for p in pending:
            if p is not None:
                p.result()
        t_write = time.perf_counter() - td
    seconds = time.perf_counter() - t0
    if summary.valid == 0:
        raise FitError(f"{stack.name}: no pixel could be fitted (all dark, all invalid, or masked out) — check the "
                       "exposure and that the images are of a lit object")
    stats = {"valid_pixels": summary.valid,
             "valid_fraction": round(summary.valid / (H * W if mask is None else int(mask.sum())), 6),
             "seconds": round(seconds, 3), "megapixels_per_second": round(H * W / 1e6 / seconds, 3),
             # wall seconds spent waiting for strips to be read (and for a map buffer to be written out), in the
             # kernels, and waiting at the end for the last maps to be written
             "read_wait_seconds": round(t_wait, 3), "kernel_seconds": round(t_kernel, 3),
             "write_seconds": round(t_write, 3), **summary.stats()}
    return FitResult(out=out, width=W, height=H, lamps=K, seconds=seconds, stats=stats, histogram=summary.hist,
                     scatter=np.concatenate(summary.scatter) if summary.scatter else np.zeros((0, 3)))


def read_map(out: Path, name: str) -> np.ndarray:
    """One output map as float32 (H, W, C)."""
    path = Path(out) / name
    if not path.exists():
        raise FitError(f"{path} is missing: run `dome fit` on the stack first (or it was an older fit)")
    return st.read_image(path, encoding="linear") if name.endswith(".png") else _read_exr(path)


def visibility_channels(lamps: int) -> int:
    """Bytes per pixel of visibility.tif: ceil(lamps / VIS_PER_BYTE)."""
    return -(-lamps // VIS_PER_BYTE)


def read_visibility(out: Path, lamps: int) -> np.ndarray:
    """visibility.tif as (H, W, ceil(lamps / VIS_PER_BYTE)) uint8, packed as written (VISIBILITY_LAYOUT)."""
    import OpenImageIO as oiio
    path = Path(out) / "visibility.tif"
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise FitError(f"cannot read {path}: {oiio.geterror()} — fit the stack again to remake it")
    try:
        spec = inp.spec()
        if spec.nchannels != visibility_channels(lamps):
            raise FitError(f"{path} has {spec.nchannels} channels for {lamps} lamps: it is not this fit's (fit again)")
        arr = inp.read_image(0, 0, 0, spec.nchannels, "uint8")
    finally:
        inp.close()
    return np.ascontiguousarray(np.asarray(arr, dtype=np.uint8).reshape(spec.height, spec.width, spec.nchannels))


def visibility_levels(vis: np.ndarray, k: int) -> np.ndarray:
    """Lamp k's visibility (fit order) from the packed map (H, W, C): (H, W) float32 in [0, 1]."""
    lev = (vis[..., k // VIS_PER_BYTE] >> (VIS_BITS * (k % VIS_PER_BYTE))) & VIS_TOP
    return lev.astype(np.float32) / VIS_TOP


def _read_exr(path: Path) -> np.ndarray:
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise FitError(f"cannot read {path}: {oiio.geterror()}")
    try:
        arr = inp.read_image(0, 0, 0, inp.spec().nchannels, "float")
    finally:
        inp.close()
    arr = np.asarray(arr, dtype=np.float32)
    return arr[..., None] if arr.ndim == 2 else arr
