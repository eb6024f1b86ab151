"""Per-lamp HDR by flash pulse: which frames a session shoots again at a shorter pulse, how short, and how the long
and the short frame of one lamp merge into one linear frame.

The short frame's light is not the nominal pulse ratio of the long one's (a flash tube's discharge decays, so half
the pulse gives more than half the light): the ratio is measured from the pixels well exposed in both frames. The
merged frame is kept in the short frame's units (its values are at most 1, full scale only where the short frame
clipped too), with the ratio as its relative exposure: a reader divides it out (stack.StackImage.exposure) and
the fit's saturation test still finds the samples clipped in both."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .stack import subtract_ambient

FULL_SCALE = 0.98           # a linear value at or above this (any channel) is clipped (fit.params.saturation)
WELL_EXPOSED = (0.1, 0.9)   # the long frame's range (of full scale) whose pixels measure the ratio
MIN_PIXELS = 200            # fewer than this in both frames' good range: the ratio is not measured


class HdrError(ValueError):
    """A bracket that cannot be merged (no pixels to measure the ratio from, frames of different sizes)."""


@dataclass(frozen=True)
class Ratio:
    """The long frame's light over the short one's (measure_ratio), the robust scatter of the long frame's values
    about the fitted line relative to their mean, and how many channel values it was measured from."""
    value: float
    spread: float
    pixels: int


@dataclass
class Merged:
    """A lamp's merged frame (H, W, 3) float32 in the short frame's units, and what the merge found."""
    image: np.ndarray
    ratio: Ratio
    replaced: float            # share of the pixels taken from the short frame (clipped in the long)
    still_clipped: float       # share clipped in both


def to_bracket(shares: dict[int, float], clip_share: float, budget: int) -> list[int]:
    """The lamps to bracket, of those whose frames clip more than clip_share of their pixels (shares: lamp ->
    share): the most clipped first, at most `budget` of them (the flashes a session may add)."""
    over = sorted((k for k, v in shares.items() if v > clip_share), key=lambda k: -shares[k])
    return over[:max(0, budget)]


STEPS = (4, 16)              # how much shorter a bracket's pulse is (step_for); a white card's run measures both


def step_for(clipped_share: float) -> int:
    """How much shorter the bracket's light should be: 4x for a frame that clips a little (up to 1 % of its
    pixels), 16x for one that clips more (a mirror highlight is tens of times brighter than the diffuse light)."""
    return STEPS[0] if clipped_share <= 0.01 else STEPS[1]


def short_pulse(long_pulse_us: int, step: int, min_pulse_us: int) -> int:
    """The bracket's pulse for a frame shot at long_pulse_us, `step` times shorter (step_for), never below the
    firmware's minimum. (The light falls by less than the pulse: the ratio is measured.)"""
    return max(int(min_pulse_us), int(round(long_pulse_us / step)))


def clipped_mask(img: np.ndarray, full: float = FULL_SCALE) -> np.ndarray:
    """(H, W) bool: pixels with any channel at or above full scale."""
    return img.max(axis=2) >= full


def measure_ratio(long: np.ndarray, short: np.ndarray, full: float = FULL_SCALE) -> Ratio:
    """The long frame's light over the short one's (both (H, W, 3) linear, the same lamp), from the channel values
    well exposed in the long frame (WELL_EXPOSED of full scale, in unclipped pixels) and lit in the short one.

    A line through the origin, long = ratio * short, fitted as the ratio of sums (a median of per-pixel ratios is
    biased up by the short frame's noise: the mean of 1/x is more than 1/mean), once more without the values
    over 4 robust sigmas off the first fit (a moving highlight's edge, a hot pixel). Raises HdrError when too few
    values qualify (the object all clipped or all dark)."""
    if long.shape != short.shape:
        raise HdrError(f"the short frame is {short.shape[1]}x{short.shape[0]}, the long {long.shape[1]}x{long.shape[0]}")
    lo, hi = WELL_EXPOSED
    good = (long >= lo * full) & (long <= hi * full) & ~clipped_mask(long, full)[..., None]
    n = int(good.sum())
    if n < MIN_PIXELS:
        raise HdrError(f"only {n} pixel values are well exposed in the long frame (at least {MIN_PIXELS} are "
                       "needed to measure the ratio)")
    lv, sv = long[good].astype(np.float64), short[good].astype(np.float64)
    if sv.sum() <= 0:
        raise HdrError("the short frame is dark where the long one is well exposed: its flash did not fire")
    r = lv.sum() / sv.sum()
    res = lv - r * sv
    sigma = 1.4826 * float(np.median(np.abs(res - np.median(res))))
    keep = np.abs(res) <= 4 * sigma + 1e-12
    r = float(lv[keep].sum() / sv[keep].sum())
    return Ratio(r, float(sigma / lv[keep].mean()), int(keep.sum()))


def merge(long: np.ndarray, short: np.ndarray, ratio: Ratio | None = None, full: float = FULL_SCALE,
          ambient: np.ndarray | None = None) -> Merged:
    """One frame from a lamp's long and short frames (both (H, W, 3) linear in [0, 1]): each pixel from the long
    frame where it is unclipped (divided by the ratio), else from the short one. ratio: measured when not given.
    ambient: the room's light (H, W, 3), in both frames alike: taken out of both first (a clipped value stays as it
    is), so the ratio is the flashes' and the merged frame holds no room light."""
    if long.shape != short.shape:
        raise HdrError(f"the short frame is {short.shape[1]}x{short.shape[0]}, the long {long.shape[1]}x{long.shape[0]}")
    clipped = clipped_mask(long, full)
    still = clipped & clipped_mask(short, full)
    if ambient is not None:
        long, short = subtract_ambient(long, ambient, full), subtract_ambient(short, ambient, full)
    ratio = ratio or measure_ratio(long, short, full)
    out = long.astype(np.float32) / np.float32(ratio.value)
    out[clipped] = short[clipped]
    return Merged(out, ratio, replaced=float(clipped.mean()), still_clipped=float(still.mean()))
