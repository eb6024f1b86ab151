"""Camera drift over a whole capture, read from every pair of frames lit by nearby lamps: for stacks without check
shots (an imported .lp folder, an old session), and as a second opinion on those with them.

Why pairs and a trend: one frame registered onto another lamp's frame reads part of the change in shading as
motion (registration.py: up to 0.23 px p95 between neighbouring lamps on perfectly registered stacks), so no single
reading tells a quarter-pixel drift. But a reading between frames i and j is the difference of their positions plus
a shading term that depends on the two lamps only. Solved over all pairs within `max_deg`, each frame gets a position
(least squares, Cauchy-weighted against the estimator's occasional whole-pixel failure); shading leaves them
scattered about zero with no order, while a camera creeping on its mount moves them along the capture's order. The
straight line through the positions against the frame's place in the capture is the drift.

Measured on the real captures (frames in their files' order, taken as the capture's; 35 deg): item12's positions
climb steadily by 0.69 px in y (and 0.11 in x) over its 47 frames and scatter 0.07 px about that line; its odd and
its even frames alone read 0.66 and 0.67 px. Pairs of lamps under 28 deg apart read a median 0.21 px in y when
12 or more frames apart in the capture, 0.03 px when under 4 apart, with one sign throughout: a camera moving, not
shading (whose sign would follow the lamps, not the clock). item9 reads 0.79 px (x 0.74, y 0.30; halves 0.92 and
0.76), with pair readings spread 0.4 px about the positions (a coin's shading pulls them far more).
Neither real capture is in register to a quarter pixel, so neither can serve as a clean stack for testing the
per-frame registration's false alarms (verify.py).

What it cannot see: a motion that comes back (a knock and return) leaves little trend; a motion that follows the
lamps' order exactly (each ring lit in turn while the camera sags) is partly taken for shading. Check shots, the first
lamp fired again during the capture, read the camera against the same light to 0.01 px and see both.
Its readings fall short of the truth under half a pixel: the phase correlation locks toward whole pixels. A frame
against a spline-shifted copy of itself reads 0.1 px as 0.05 and 0.25 as 0.16, and against a camera motion rendered
as a sensor takes it (synth.render_moved: aliasing and all) 0.25 as 0.11-0.18; only a Fourier (alias-free) shift
reads true. So the real captures have likely drifted more than they read, and the limit below is set from that gain.
Two ways round it were tried and are not done: moving every frame back by its position and reading the pairs again
does not converge (on a synthetic relief the positions changed by up to 0.28 px from round to round, a 0.25 px drift
reading 0.19 and 0.26 in turn); refining each pair's reading by Lucas-Kanade on the gradient images reads synthetic
drifts at 1.0-1.15x, but on the real captures its odd and even frames disagree (item12 0.37 against 1.44 px).
Check shots (the same lamp, registered by Lucas-Kanade on the images themselves) read the rendered motion to 0.005 px.
Plain functions over arrays; shifts in pixels of the frames given, x toward image right, y toward image top.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from .registration import binned_mono, gradient_of_log, log_of, shift_between, shift_spectrum

CAUCHY_SCALE_PX = 0.25  # pair readings this far from the solution count half (an estimator failure reads whole pixels)
# A drift is flagged from this reading. The phase correlation pulls sub-pixel readings toward whole pixels: measured
# on synthetic stacks (64 lamps, 320x240, GGX and Lorentzian reliefs) moved by a spline shift, a linear drift of
# 0.25 px over the capture reads 0.16-0.19 px, a clean stack at most 0.02 px. So 0.12 flags the verification
# goal's quarter pixel with a margin on both sides.
DRIFT_LIMIT_PX = 0.12


class CaptureDrift(NamedTuple):
    offsets: np.ndarray     # (N, 2) each frame's position (dx, dy) px, mean zero, in the order given
    drift: np.ndarray       # (2,) px: the straight line's change from the first frame to the last
    scatter_px: float       # rms distance of the positions from that line
    residual_px: float      # rms of the pair readings about the positions' differences (the estimator's spread)
    pairs: int              # pair readings used

    @property
    def drift_px(self) -> float:
        return float(np.hypot(*self.drift))


def registration_image(img: np.ndarray, size: int = 512) -> tuple[np.ndarray, int]:
    """(log-gradient image (H', W'), binning factor) of a linear image (H, W[, 3]), as the per-frame registration
    prepares it: binned to at most `size` wide."""
    mono, factor = binned_mono(img, size)
    return gradient_of_log(log_of(mono)), factor


def lamp_pairs(directions: np.ndarray, max_deg: float) -> list[tuple[int, int]]:
    """(i, j), i < j, of the unit light vectors (N, 3) at most max_deg apart."""
    d = np.asarray(directions, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    close = d @ d.T >= np.cos(np.radians(max_deg))
    i, j = np.nonzero(np.triu(close, k=1))
    return list(zip(i.tolist(), j.tolist()))


def capture_drift(gradients: list[np.ndarray], directions: np.ndarray, max_deg: float = 35.0,
                  iterations: int = 3) -> CaptureDrift:
    """The drift of a capture from its frames' log-gradient images (N of shape (H, W), e.g. registration_image's)
    in the order they were shot, lit from `directions` (N, 3). ValueError when fewer than three frames, or when
    the lamps within max_deg of one another do not chain every frame to every other."""
    n = len(gradients)
    if n < 3 or len(directions) != n:
        raise ValueError(f"a drift needs three frames or more, each with its light direction ({n} frames, "
                         f"{len(directions)} directions)")
    if len({g.shape for g in gradients}) > 1:
        raise ValueError("the frames differ in size: " + ", ".join(sorted({f"{w}x{h}" for h, w in
                                                                           (g.shape for g in gradients)})))
    pairs = lamp_pairs(directions, max_deg)
    if pairs:
        i, j = np.array(pairs).T
        links = csr_matrix((np.ones(len(pairs)), (i, j)), shape=(n, n))
    if not pairs or connected_components(links, directed=False)[0] > 1:
        raise ValueError(f"the lamps within {max_deg:g} deg of one another do not link every frame: no common "
                         "position for them all (a wider max_deg, or more lamps)")
    # (each frame's windowed spectrum once: estimate_shift's reading of every pair, for a third of its FFTs)
    shape = gradients[0].shape
    spectra = [shift_spectrum(g) for g in gradients]
    readings = np.array([shift_between(spectra[a], spectra[b], shape) for a, b in pairs])  # (P, 2): b - a
    design = np.zeros((len(pairs) + 1, n))
    design[np.arange(len(pairs)), j] = 1.0
    design[np.arange(len(pairs)), i] = -1.0
    design[-1] = 1.0                                            # the positions' mean is zero
    weights = np.ones(len(pairs))
    for _ in range(iterations):
        w = np.sqrt(np.append(weights, 1.0))[:, None]
        offsets, *_ = np.linalg.lstsq(design * w, np.vstack([readings, [0.0, 0.0]]) * w, rcond=None)
        resid = np.linalg.norm(design[:-1] @ offsets - readings, axis=1)
        weights = 1.0 / (1.0 + (resid / CAUCHY_SCALE_PX) ** 2)
    t = np.arange(n, dtype=np.float64)
    line = np.polynomial.polynomial.polyfit(t, offsets, 1)      # (2, 2): intercepts, slopes
    fitted = line[0] + np.outer(t, line[1])
    return CaptureDrift(offsets=offsets, drift=line[1] * (n - 1),
                        scatter_px=float(np.sqrt(np.mean(np.sum((offsets - fitted) ** 2, axis=1)))),
                        residual_px=float(np.sqrt(np.mean(resid ** 2))), pairs=len(pairs))


def stack_drift(stack, max_deg: float = 35.0, size: int = 512, progress=None) -> dict:
    """capture_drift of a stack.Stack's frames in its order (a session's stack lists them as shot; an .lp folder is
    taken to), as a report: the drift (px of the full-size frames), the limit and verdict, each frame's position.
    progress(done, total) is called as frames are read."""
    gradients, factors = [], set()
    for k in range(len(stack.images)):
        g, f = registration_image(stack.read(k), size)
        gradients.append(g)
        factors.add(f)
        if progress:
            progress(k + 1, len(stack.images))
    factor = factors.pop() if len(factors) == 1 else None
    if factor is None:
        raise ValueError("the frames differ in size")
    dirs = np.array([stack.lamp(im.lamp).direction for im in stack.images])
    d = capture_drift(gradients, dirs, max_deg)
    drift = d.drift * factor
    return {"frames": len(gradients), "pairs": d.pairs, "max_deg": max_deg,
            "drift_px": round(float(np.hypot(*drift)), 4), "dx": round(float(drift[0]), 4),
            "dy": round(float(drift[1]), 4), "limit_px": DRIFT_LIMIT_PX * factor,
            "moved": bool(d.drift_px >= DRIFT_LIMIT_PX),
            "scatter_px": round(d.scatter_px * factor, 4), "residual_px": round(d.residual_px * factor, 4),
            "positions": [{"lamp": im.lamp, "dx": round(float(x) * factor, 4), "dy": round(float(y) * factor, 4)}
                          for im, (x, y) in zip(stack.images, d.offsets)]}


def plot_drift(report: dict, out) -> None:
    """The frames' positions against their place in the capture, with the drift's line, as a PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pos = report["positions"]
    t = np.arange(len(pos))
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=120)
    for key, colour in (("dx", "tab:red"), ("dy", "tab:blue")):
        v = np.array([p[key] for p in pos])
        line = np.polynomial.polynomial.polyfit(t, v, 1)
        ax.plot(t, v, "o", ms=3, color=colour, label=f"{key[1]} (drift {report[key]:+.2f} px)")
        ax.plot(t, line[0] + line[1] * t, "-", color=colour, lw=1)
    ax.set_xlabel("frame, in the order shot")
    ax.set_ylabel("position (px)")
    ax.set_title(f"registration across the capture: {report['drift_px']:.2f} px "
                 f"({'over' if report['moved'] else 'under'} the {report['limit_px']:.2f} px limit)", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
