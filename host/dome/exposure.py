"""The exposure check's rule: for a few representative lamps' frames, how much of the object clips, the
percentiles of its linear light and the noise floor, a verdict per lamp and one plain recommendation (ISO,
aperture or pulse, by a factor the frames give), plus the picture with the clipped and the dark pixels marked.
docs/exposure.md says why each threshold is what it is."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

CLIP_LEVEL = 0.999        # a channel at or over this (linear, full scale 1) is clipped: verify.saturated_share's
CLIP_LIMIT = 0.002        # a lamp passes with at most this share of the object's pixels clipped
MIN_SNR = 5.0             # ... and its median object light at least this many times the noise floor
HEADROOM = 0.8            # a raised exposure keeps the brightest lamp's 99.9th percentile under this
MARGIN = 1.25             # a lowering factor is made this much larger (the clipped tail is extrapolated)
HEAVY_CLIP = 0.05         # past this share clipped, the clipped tail is not extrapolated (two stops down, then again)


@dataclass
class LampExposure:
    """One lamp's frame: shares of the object's pixels, linear light (full scale 1) and the verdict."""

    lamp: int
    elevation_deg: float
    clipped: float               # share of the object's pixels with a channel clipped
    p1: float                    # percentiles of the object's linear luminance
    p50: float
    p999: float
    noise_floor: float           # the sensor noise's standard deviation (linear)
    snr: float                   # p50 / noise_floor
    verdict: str                 # "ok", "clips" or "dark"
    lower_by: float = 1.0        # the factor the exposure must come down by for this lamp not to clip

    def as_dict(self) -> dict:
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in asdict(self).items()}


@dataclass
class ExposureAdvice:
    """The check's outcome: passed, the sentence for the operator, and the first option as camera settings."""

    passed: bool
    factor: float                        # change the exposure by this (below 1: darker)
    text: str
    apply: dict = field(default_factory=dict)    # {setting path: value}, for camera.config.set
    pulse_us: int | None = None                  # the pulse that would do the same, when within the controller's


def choose_lamps(dirs: dict[int, list], gains: dict[int, list] | None = None) -> list[int]:
    """The default lamps: the lowest lamp (least light on a flat object, longest shadows), the highest (the most
    light, the specular highlight of a flat metal), and the brightest lamp of the intensity calibration."""
    elev = {k: math.degrees(math.asin(max(-1.0, min(1.0, d[2] / max(1e-9, float(np.linalg.norm(d)))))))
            for k, d in dirs.items()}
    chosen = [min(elev, key=elev.get), max(elev, key=elev.get)]
    if gains:
        chosen.append(max(gains, key=lambda k: float(np.mean(gains[k]))))
    return list(dict.fromkeys(chosen))


def luminance(img: np.ndarray) -> np.ndarray:
    """(H, W) Rec. 709 luminance of an (H, W, 3) linear image (or the image itself if (H, W))."""
    img = np.asarray(img, np.float32)
    if img.ndim == 2:
        return img
    return img[..., 0] * np.float32(0.2126) + img[..., 1] * np.float32(0.7152) + img[..., 2] * np.float32(0.0722)


def noise_floor(img: np.ndarray) -> float:
    """The sensor noise's standard deviation (linear) of an (H, W[, 3]) frame: Immerkaer's estimate (the frame
    convolved with the difference of two Laplacians, which cancels smooth shading; the noise's share is 6 sigma)
    taken as the median of its magnitude rather than the mean, so that edges and texture barely move it. Pixels
    next to a clipped one (at 0 or full scale) are left out: there the noise is clipped too."""
    from scipy import ndimage

    g = np.asarray(img, np.float32)
    g = g[..., 1] if g.ndim == 3 else g                   # green: the most photosites, no channel mixing
    kernel = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
    response = np.abs(ndimage.convolve(g, kernel, mode="reflect"))
    valid = ndimage.minimum_filter((g > 0) & (g < np.float32(CLIP_LEVEL)), size=3)
    if valid.sum() < 100:
        return 0.0
    return float(np.median(response[valid])) / (0.6745 * 6.0)


def object_mask(frames: list[np.ndarray], noise: float) -> np.ndarray:
    """(H, W) bool: the pixels the lamps light, the object and what it stands on, not the dark surround: where the
    brightest of the frames is over 5 % of its 99th percentile and 5 noise floors. All pixels when that leaves
    less than 1 % of the frame."""
    top = np.max([luminance(f) for f in frames], axis=0)
    mask = top > max(0.05 * float(np.percentile(top, 99)), 5 * noise)
    return mask if mask.mean() >= 0.01 else np.ones_like(mask)


def clipped_pixels(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    return (img >= np.float32(CLIP_LEVEL)).any(axis=-1) if img.ndim == 3 else img >= np.float32(CLIP_LEVEL)


def lowering_factor(lum: np.ndarray, clipped: float, limit: float = CLIP_LIMIT) -> float:
    """How far the exposure must come down for at most `limit` of the pixels `lum` (the object's luminance, full
    scale 1) to clip, when `clipped` of them do now. The clipped tail is unseen. A few per cent clipped (highlights):
    it is extrapolated from the survival curve just below the clip level, as a power-law tail (straight on log-log
    axes, as a metal's highlights have) or an exponential one (straight on semi-log axes, as a matte surface's),
    whichever follows the curve closer, then MARGIN more, from one stop to four. More than HEAVY_CLIP clipped: the
    frame hides how bright the object is, and two stops down is the step (the check is then run again)."""
    if clipped <= limit:
        return 1.0
    if clipped > HEAVY_CLIP:
        return 4.0
    lum = np.sort(lum.ravel())
    xs = np.geomspace(0.5 * CLIP_LEVEL, 0.97 * CLIP_LEVEL, 10)
    surv = 1.0 - np.searchsorted(lum, xs, side="right") / lum.size     # share of the pixels above each level
    good = surv > clipped
    if good.sum() < 3:
        return 2.0
    ls = np.log(surv[good])
    best = None
    # a power-law tail (straight on log-log axes: highlights), an exponential one (straight on semi-log: matte)
    for x, to_level in ((np.log(xs[good]), math.exp), (xs[good], float)):
        slope, icept = np.polyfit(x, ls, 1)
        rms = float(np.std(ls - (icept + slope * x)))
        if slope < 0 and (best is None or rms < best[0]):
            best = (rms, to_level((math.log(limit) - icept) / slope))   # where `limit` of the pixels are above
    if best is None:
        return 2.0
    return min(16.0, max(2.0, MARGIN * best[1] / CLIP_LEVEL))


def lamp_exposure(lamp: int, elevation_deg: float, img: np.ndarray, mask: np.ndarray, noise: float,
                  limit: float = CLIP_LIMIT) -> LampExposure:
    """One lamp's figures over the object `mask` of its linear frame (H, W, 3), whose noise floor is `noise`."""
    lum = luminance(img)[mask]
    clipped = float(clipped_pixels(img)[mask].mean())
    p1, p50, p999 = (float(v) for v in np.percentile(lum, (1, 50, 99.9)))
    snr = p50 / noise if noise > 0 else float("inf")
    verdict = "clips" if clipped > limit else "dark" if snr < MIN_SNR else "ok"
    return LampExposure(lamp, float(elevation_deg), clipped, p1, p50, p999, noise, float(min(snr, 1e6)), verdict,
                        lowering_factor(lum, clipped, limit))


def _numbers(choices, parse) -> list[tuple[float, str]]:
    out = []
    for c in choices or ():
        try:
            out.append((parse(str(c)), str(c)))
        except ValueError:
            pass
    return sorted(out)


def _f_number(text: str) -> float:
    return float(text.lower().removeprefix("f/").removeprefix("f"))


def _setting(settings: list[dict], *names: str) -> dict | None:
    for s in settings:
        if s["name"].rsplit("/", 1)[-1].lower() in names and not s.get("readonly") and s.get("choices"):
            return s
    return None


def _options(lo: float, hi: float, prefer_high: bool, settings: list[dict], pulse_us: int, min_pulse_us: int,
             max_pulse_us: int) -> tuple[list[str], dict, int | None]:
    """The ways to change the exposure by a factor within [lo, hi] (the nearest step to `hi` when lowering and to
    `lo` when raising: as little change as does the job): an ISO step, an aperture step, the pulse (for flash
    units whose light follows it). Returns (phrases, the first as camera settings, the pulse)."""
    def pick(steps):        # [(factor, label)] -> the chosen one, or None
        fits = [s for s in steps if lo * 0.99 <= s[0] <= hi * 1.01 and abs(s[0] - 1) > 0.01]
        return (max(fits) if prefer_high else min(fits)) if fits else None

    phrases, apply = [], {}
    iso = _setting(settings, "iso", "isospeed")
    if iso:
        now = float(iso["value"])
        got = pick([(v / now, c) for v, c in _numbers(iso["choices"], float)])
        if got:
            phrases.append(f"ISO {iso['value']} → {got[1]}")
            apply = apply or {iso["name"]: got[1]}
    ap = _setting(settings, "aperture", "f-number", "fnumber")
    if ap:
        now = _f_number(str(ap["value"]))
        got = pick([((now / v) ** 2, c) for v, c in _numbers(ap["choices"], _f_number)])   # light goes as 1/N^2
        if got:
            phrases.append(f"aperture {ap['value']} → {got[1]} (the depth of field changes)")
            apply = apply or {ap["name"]: got[1]}
    target = hi if prefer_high else lo
    pulse = int(round(pulse_us * target))
    new_pulse = pulse if min_pulse_us <= pulse <= max_pulse_us and pulse != pulse_us else None
    if new_pulse:
        phrases.append(f"pulse {pulse_us} → {new_pulse} µs (flash units whose light follows the pulse)")
    return phrases, apply, new_pulse


def advise(lamps: list[LampExposure], settings: list[dict], *, pulse_us: int, min_pulse_us: int = 10,
           max_pulse_us: int = 10000) -> ExposureAdvice:
    """One recommendation for the whole check, from the range of exposure factors that would serve every lamp:
    at most 1 / lower_by of the lamp that clips most (or, none clipping, what keeps the brightest 99.9th
    percentile under HEADROOM), at least what lifts the darkest median to MIN_SNR noise floors (its SNR taken to
    follow the exposure in proportion, as where read noise dominates). Within it: the smallest change that does
    the job. An empty range: no single exposure serves the object, and the check says so."""
    clips = [r for r in lamps if r.verdict == "clips"]
    dark = [r for r in lamps if r.verdict == "dark"]
    measured = [r for r in lamps if r.noise_floor > 0]
    hi = (1.0 / max(r.lower_by for r in clips) if clips else
          HEADROOM / max(max(r.p999 for r in lamps), 1e-6))
    lo = MIN_SNR / min((r.snr for r in measured), default=MIN_SNR)
    if not clips and not dark:
        top = max(lamps, key=lambda r: r.p999)
        return ExposureAdvice(True, 1.0, f"exposure good: no lamp clips more than {100 * CLIP_LIMIT:g} % of the "
                                         f"object (brightest 99.9th percentile {top.p999:.2f} of full scale, lamp "
                                         f"{top.lamp}), every median at least {MIN_SNR:g}× the noise floor")
    worst_clip = max(clips, key=lambda r: r.lower_by) if clips else None
    worst_dark = min(measured, key=lambda r: r.snr) if measured else None
    said = []
    if worst_clip:
        said.append(f"lamp {worst_clip.lamp} ({worst_clip.elevation_deg:.0f}°) clips {100 * worst_clip.clipped:.1f} % "
                    f"of the object")
    if dark:
        said.append(f"lamp {worst_dark.lamp} ({worst_dark.elevation_deg:.0f}°) is dark (median "
                    f"{worst_dark.snr:.1f}× the noise floor, wanted {MIN_SNR:g}×)")
    what = " and ".join(said)
    if lo > hi:
        need = (f"{1 / hi:.0f}× less light for the highlights" if clips else "more light for the dark lamp")
        return ExposureAdvice(False, 1.0, f"{what}: it needs {need}, more than the other lamps allow (lamp "
                                          f"{worst_dark.lamp}'s median at {worst_dark.snr:.1f}× the noise floor): "
                                          "the object's range is wider than one exposure; keep this one: with "
                                          "[capture] hdr = \"auto\" (the default) the clipped lamps are shot again "
                                          "shorter and merged (HDR, docs/fitting.md)")
    lowering = bool(clips)
    phrases, apply, pulse = _options(lo, min(hi, 1.0) if lowering else hi, lowering, settings, pulse_us,
                                     min_pulse_us, max_pulse_us)
    factor = hi if lowering else lo
    if not phrases:
        how = ("no camera setting goes that far: stop the lens down or add an ND filter" if lowering else
               "no camera setting goes that far: open the lens up")
    else:
        how = ", or ".join(phrases)
    if worst_clip and worst_clip.clipped > HEAVY_CLIP:
        how += "; then check again (this much clipping hides how bright the object is)"
    return ExposureAdvice(False, factor, f"{what}: {how}", apply, pulse)


def marked(img: np.ndarray, mask: np.ndarray, noise: float, width: int = 480) -> np.ndarray:
    """(h, w, 3) uint8 sRGB picture of a linear frame, at most `width` wide: clipped pixels red, object pixels
    under 3 noise floors (`noise`, the frame's) blue, the rest as shot."""
    from .stack import linear_to_srgb

    step = max(1, -(-img.shape[1] // width))
    small = np.asarray(img, np.float32)[::step, ::step]
    out = (np.clip(linear_to_srgb(np.clip(small, 0, 1)), 0, 1) * 255 + 0.5).astype(np.uint8)
    clipped = clipped_pixels(small)
    dark = (luminance(small) < 3 * noise) & mask[::step, ::step]
    out[clipped] = (255, 0, 0)
    out[dark & ~clipped] = (0, 80, 255)
    return out


@dataclass
class ExposureCheck:
    """A whole check: the lamps' figures, the advice, and the settings it was shot with."""

    lamps: list[LampExposure]
    advice: ExposureAdvice
    settings: dict                       # {setting path: value} of the camera during the check
    pulse_us: int

    def as_dict(self) -> dict:
        return {"passed": self.advice.passed, "recommendation": self.advice.text, "factor": round(self.advice.factor, 4),
                "apply": self.advice.apply, "pulse_us_recommended": self.advice.pulse_us, "pulse_us": self.pulse_us,
                "lamps": [r.as_dict() for r in self.lamps], "settings": self.settings,
                "limits": {"clip_level": CLIP_LEVEL, "clip_limit": CLIP_LIMIT, "min_snr": MIN_SNR}}


def check_frames(frames: dict[int, np.ndarray], elevations: dict[int, float], settings: list[dict], *,
                 pulse_us: int, min_pulse_us: int = 10, max_pulse_us: int = 10000,
                 limit: float = CLIP_LIMIT) -> tuple[ExposureCheck, np.ndarray]:
    """The check of linear frames {lamp: (H, W, 3)}: (its outcome, the object mask (H, W))."""
    noise = {k: noise_floor(img) for k, img in frames.items()}        # (each frame's, once)
    mask = object_mask(list(frames.values()), min(noise.values()))
    lamps = [lamp_exposure(k, elevations[k], img, mask, noise[k], limit) for k, img in frames.items()]
    advice = advise(lamps, settings, pulse_us=pulse_us, min_pulse_us=min_pulse_us, max_pulse_us=max_pulse_us)
    return ExposureCheck(lamps, advice, {s["name"]: s["value"] for s in settings}, pulse_us), mask


def write_picture(path, frames: dict[int, np.ndarray], mask: np.ndarray, check: ExposureCheck):
    """PNG of every lamp's frame side by side, clipped pixels red, dark object pixels blue, each titled with its
    lamp, elevation, clipped share and verdict."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(frames)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.9), squeeze=False)
    for ax, (k, img), r in zip(axes[0], frames.items(), check.lamps):
        ax.imshow(marked(img, mask, r.noise_floor))
        ax.set_title(f"lamp {k} ({r.elevation_deg:.0f}°): {100 * r.clipped:.2f} % clipped, {r.verdict}", fontsize=9)
        ax.set_axis_off()
    fig.suptitle(("PASSED: " if check.advice.passed else "") + check.advice.text, fontsize=9, wrap=True)
    fig.text(0.5, 0.01, "red: clipped (a channel at full scale); blue: object under 3 noise floors", ha="center",
             fontsize=8)
    fig.tight_layout(rect=(0, 0.04, 1, 0.9))
    fig.savefig(path, dpi=100)
    plt.close(fig)
