"""Compiled per-pixel kernels of the photometric fit (numba, parallel over rows): light geometry, sample
selection, normals and albedo, specular quotient, specular vector and colour, the lobe fit.

Everything here works on one strip of the stack at a time:

    pix   (K, R, W, 3) float32  linear RGB of K images for R rows (the strip plus a one-row halo when pooling),
          or uint16             the images' own values, linear once multiplied by pscale (K,) (strips.StripReader)
    out   (Rout * W * NCH,) float32 the maps for the strip's output rows, one block per channel group of CH below:
                                 group [lo, hi) is out[Rout*W*lo : Rout*W*hi] as (Rout, W, hi - lo) (group_views),
                                 so each map is written to its file without a copy
    hist  (Rout, B) int64        per-row counts of the quotient histogram (log-spaced bins from 0.1 to 1000; pixels
                                 in every HIST_STRIDE-th row and column)

Geometry vector G (see geometry.py): mode (0 far light, 1 near light through the pinhole, 2 near light at given
surface points), fx, fy, cx, cy, camera position (3), plane z, reference distance.
Lamps (K, 3): positions in mm (near light) or unit directions (far light). gain (K, 3): per-lamp, per-channel
intensity factors divided out of every sample.

The kernels, one concern per file, importing one way (layout <- linalg <- selection, pixel_light, lobe <- strip;
layout, pixel_light <- relighting): layout.py (channels, encodings, parameter indices), linalg.py, selection.py,
pixel_light.py, lobe.py, strip.py (fit_strip), relighting.py (relight_kernel).

numba caches each compiled function by its own file's timestamp only: a kernel whose callee in another file
changed would load its stale compiled copy. fit.warmup (run by `make setup` whenever the fit's code changes)
therefore clears the whole cache of these files when any of them changed since it last compiled them.
"""
