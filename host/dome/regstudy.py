"""How well each frame's registration reads a capture that has a fiducial in view: the fiducial gives every frame's
true position, and each per-frame method's readings on the rest of the image are compared with the motion they
should have read.

Why: verify.py leaves one question open. On the two real captures at hand the per-frame readings reach several
tenths of a pixel, and those captures drifted, so nobody can say which readings are false alarms. A capture with
a matte target in view (a checkerboard on the baseplate, beside the object) answers it: the target looks the same
under every lamp but for its brightness, so its position is each frame's own (fiducial_positions: spline shifts
of a rendered capture are read to 0.02 px). The per-frame methods then run as a capture runs them, frame by frame with only the earlier frames as
references, on each frame with the target blanked out; a reading against reference frames j should equal the
frame's position less the references' (the nearest lamp's; the lighting model's prediction moves by sum_j w_j p_j,
registration.lighting_model_weights). A frame flagged is not taken as a reference for the frames after it, as
in a capture; unlike a capture, the study goes on to the end.

Plain functions: positions and readings in pixels of the frames given, x toward image right, y toward image top.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from .registration import (binned_mono, estimate_shift, gradient_of_log, lighting_model_weights, log_of,
                           refine_shift)
from .verify import REGISTRATION_METHODS, Verifier, VerifyConfig

# The target's crops are smoothed by this much (Gaussian sigma, px) before they are registered: a checkerboard's
# edges are sharper than a pixel, and Lucas-Kanade on them locked a pixel off (a rendered 0.25 px motion read 1.0).
FIDUCIAL_SMOOTHING_PX = 1.0


def fiducial_positions(frames, box: tuple[int, int, int, int]) -> np.ndarray:
    """(N, 2) each frame's position (dx, dy) px relative to the first, read on the fiducial crop box = (x0, y0,
    x1, y1) px of the N linear frames (H, W[, 3]).

    Each crop is registered onto the brightest one, the least noisy (a noisy reference pulls Lucas-Kanade toward
    no motion: onto the first frame, under a low lamp, 0.3 px read 0.13 on the synthetic target), in linear light,
    where a motion moves the image a sensor integrates (on the log image the target's 20:1 edges read 0.3 px as
    0.38), with a free gain and a gain ramp in x and y (the lamps' near light falls off across the target)."""
    x0, y0, x1, y1 = box
    crops = [ndimage.gaussian_filter(binned_mono(np.asarray(img)[y0:y1, x0:x1])[0], FIDUCIAL_SMOOTHING_PX)
             for img in frames]
    if not crops:
        return np.zeros((0, 2))
    ref = crops[int(np.argmax([c.mean() for c in crops]))]
    ref_grad = gradient_of_log(log_of(ref))
    rows, cols = np.mgrid[0:ref.shape[0], 0:ref.shape[1]].astype(np.float64)
    ramps = [ref * (cols / ref.shape[1] - 0.5), ref * (rows / ref.shape[0] - 0.5)]
    out = [refine_shift(c, ref, ramps, estimate_shift(ref_grad, gradient_of_log(log_of(c)))) for c in crops]
    out = np.array(out, dtype=np.float64).reshape(-1, 2)
    return out - out[0]


def blank_box(img: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """A copy of img (H, W, C) with the box filled by the median of the pixels around it: flat, so the per-frame
    registration reads the rest of the image alone."""
    x0, y0, x1, y1 = box
    out = np.array(img, copy=True)
    h, w = out.shape[:2]
    around = np.zeros((h, w), dtype=bool)
    around[max(y0 - 2, 0):min(y1 + 2, h), max(x0 - 2, 0):min(x1 + 2, w)] = True
    around[y0:y1, x0:x1] = False
    if around.any():
        out[y0:y1, x0:x1] = np.median(out[around], axis=0)
    return out


def registration_study(stack, box: tuple[int, int, int, int], methods=REGISTRATION_METHODS,
                       config: VerifyConfig | None = None, progress=None) -> dict:
    """Every frame of stack.Stack `stack` (in its order, taken as the capture's), registered by each of `methods`
    with the fiducial box blanked out, against the motion the fiducial shows. config: the verification settings
    (the registration method, fiducial box and check-shot deferral are set here). progress(done, total): as the
    frames are read, once each.

    Returns {"box", "frames", "span_px" (x, y: the positions' range), "positions": [{lamp, dx, dy}], "methods": {method: {"frames": [{lamp, registration,
    reference_lamps, dx, dy, expected_dx, expected_dy, error_px, limit_px, flagged}], "summary": {...}}}}: a frame
    is flagged when its reading is at or over its limit; a false alarm is a flagged frame whose expected motion is
    under the limit, a miss an unflagged one whose expected motion is at or over it."""
    base = config or VerifyConfig()
    verifiers = {m: Verifier(config=VerifyConfig(**{**vars(base), "registration_method": m, "fiducial_box": None,
                                                      "defer_to_check_shots": False})) for m in methods}
    x0, y0, x1, y1 = box
    n, crops, checks = len(stack.images), [], {m: [] for m in methods}
    for i, im in enumerate(stack.images):
        img = stack.read(i)
        crops.append(img[y0:y1, x0:x1].copy())
        blanked = blank_box(img, box)
        for m, verifier in verifiers.items():
            checks[m].append(verifier.check(im.lamp, stack.lamp(im.lamp).direction, blanked))
        if progress:
            progress(i + 1, n)
    positions = fiducial_positions(crops, (0, 0, x1 - x0, y1 - y0))
    where = {im.lamp: i for i, im in enumerate(stack.images)}
    report = {"box": list(box), "frames": n, "span_px": [round(float(v), 4) for v in np.ptp(positions, axis=0)],
              "positions": [{"lamp": im.lamp, "dx": round(float(x), 4), "dy": round(float(y), 4)}
                            for im, (x, y) in zip(stack.images, positions)], "methods": {}}
    for m in methods:
        frames = [_against(r, i, stack, positions, where) for i, r in enumerate(checks[m])
                  if r.reference_lamp is not None and not r.unreliable]
        report["methods"][m] = {"frames": frames, "summary": _summary(frames)}
    return report


def _against(r, i: int, stack, positions: np.ndarray, where: dict) -> dict:
    """Frame i's verification `r` beside the reading its references' positions call for."""
    light = stack.lamp(r.lamp).direction
    if r.model_lamps:
        refs = list(r.model_lamps)
        w = lighting_model_weights(np.array([stack.lamp(k).direction for k in refs]), light)
    else:
        refs, w = [r.reference_lamp], np.ones(1)
    expected = positions[i] - w @ positions[[where[k] for k in refs]]
    return {"lamp": r.lamp, "registration": r.registration, "reference_lamps": refs,
            "dx": round(r.dx, 4), "dy": round(r.dy, 4),
            "expected_dx": round(float(expected[0]), 4), "expected_dy": round(float(expected[1]), 4),
            "error_px": round(float(np.hypot(r.dx - expected[0], r.dy - expected[1])), 4),
            "limit_px": r.limit_px, "flagged": bool(r.shift_px >= r.limit_px)}


def _summary(frames: list[dict]) -> dict:
    errors = np.array([f["error_px"] for f in frames]) if frames else np.zeros(0)
    moved = [float(np.hypot(f["expected_dx"], f["expected_dy"])) >= f["limit_px"] for f in frames]
    return {"registered": len(frames),
            "error_median_px": round(float(np.median(errors)), 4) if len(errors) else None,
            "error_p95_px": round(float(np.percentile(errors, 95)), 4) if len(errors) else None,
            "error_max_px": round(float(errors.max()), 4) if len(errors) else None,
            "flagged": sum(f["flagged"] for f in frames),
            "false_alarms": [f["lamp"] for f, mv in zip(frames, moved) if f["flagged"] and not mv],
            "misses": [f["lamp"] for f, mv in zip(frames, moved) if mv and not f["flagged"]],
            "moved": sum(moved)}


def plot_study(report: dict, out) -> None:
    """The fiducial's positions over the capture, and per method the shift each frame read beside the shift it
    should have read, with the method's limit, as a PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = report["methods"]
    fig, axes = plt.subplots(1 + len(methods), 1, figsize=(7, 2.4 * (1 + len(methods))), dpi=120, sharex=True)
    t = np.arange(report["frames"])
    order = {p["lamp"]: i for i, p in enumerate(report["positions"])}
    for key, colour in (("dx", "tab:red"), ("dy", "tab:blue")):
        axes[0].plot(t, [p[key] for p in report["positions"]], "o-", ms=3, lw=0.8, color=colour, label=key[1])
    axes[0].set_ylabel("fiducial (px)")
    axes[0].legend(fontsize=7, loc="upper right")
    axes[0].set_title("camera position on the fiducial, and each frame's registration against it", fontsize=9)
    for ax, (method, m) in zip(axes[1:], methods.items()):
        f = m["frames"]
        x = [order[r["lamp"]] for r in f]
        ax.plot(x, [np.hypot(r["expected_dx"], r["expected_dy"]) for r in f], "s", ms=4, mfc="none",
                color="0.4", label="should read")
        ax.plot(x, [np.hypot(r["dx"], r["dy"]) for r in f], "o", ms=3, color="tab:green", label="read")
        ax.step(x, [r["limit_px"] for r in f], where="mid", color="tab:red", lw=0.8, label="limit")
        s = m["summary"]
        ax.set_title(f"{method}: error median {s['error_median_px']} px, max {s['error_max_px']} px; "
                     f"{len(s['false_alarms'])} false alarm(s), {len(s['misses'])} miss(es)", fontsize=8)
        ax.set_ylabel("shift (px)")
        ax.legend(fontsize=7, loc="upper right")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("frame, in the order shot")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
