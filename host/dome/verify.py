"""Per-frame verification of a capture, as each image arrives: decodable, the expected size and depth, not dark,
not saturated, lit from the expected side, and in pixel register with the frames already verified.

Plain functions over arrays: images are float32 linear RGB (H, W, 3); light directions are unit 3-vectors in the
dome frame (x image right, y image top, z toward the camera).

Registration, two methods (VerifyConfig.registration_method; registration.py has the estimators):
- "nearest-lamp" (the default): phase correlation of log-intensity gradient images against the verified frame whose
  lamp is nearest in direction (phase correlation upsampled to 1/100 px: registration.phase_correlation).
- "lighting-model": against the log image predicted for this lamp by a linear-in-direction model of the 4-8
  verified lamps around it, refined by Lucas-Kanade with free gain, offset and direction terms. A frame with too
  few verified neighbours, or whose prediction would reach too far beyond them (the first ring, the first lamp of
  each new ring in a ring-by-ring order: about 22 of 64), falls back to nearest-lamp and its limit.

Check shots (the capture's `check_shot_every`, on by default): every so many frames the session's first lamp is
fired again and the shot compared with its first frame (check_repeat). The lighting is the same, so nothing but
the camera's motion is left between them: read to about 0.01 px on the real captures, flagged from
check_shot_limit_px (0.1). (Lucas-Kanade from no motion, the usual case; the coarse phase correlation too when that
reading does not correlate as two shots of one scene do, as after a knock of several pixels:
registration.register_repeat.) That catches slow drift and a knock to the camera at the 0.1 px goal, on any object,
at the cost of the extra shots and of knowing only which stretch of frames moved, not which frame. A check shot
not lit as its frame was is another lamp's picture, and a frame lit exactly as the frame before it (another lamp)
is that picture again: either way the camera's files are out of step with the lamps.

Lit from the expected side: once a few verified frames span the lamp directions (side_min_references), the
frame's 32x32 block means are compared with two Lambertian predictions from those frames (per block, least
squares over the verified lamps): for its own lamp and for the lamp mirrored through the dome's axis. A wrong
lamp across the dome matches the mirror better (shading_side_score < 0). On the real captures, every clean frame
from the seventh on scored >= 0.075 (item9) and >= 0.36 (item12), and the opposite lamp's picture <= -0.13 and
<= -0.43. Before that, the brightness centroid (lit_side_score) decides, and only past side_centroid_margin: on
item12 (a face filling the view) clean frames scored down to -0.29 with it, a false alarm at any threshold near 0.

A nearest-lamp reading at the limit is measured again against the next nearest verified lamps, and the smallest
reading stands (confirm_references): a camera motion shows against every earlier frame, while the shading pulls
the estimate differently against each. On item9 (lamps 20-25 deg apart) real frame pairs read 0.15 px RMS at
< 15 deg apart, 0.25 px at 15-22, 0.44 at 22-28 and 0.67 at 28-36 deg, and no set of frame positions explains
them (0.38 px RMS left over): that is bias, not motion. Even so, two references on the same side pull the same
way. So when the capture fires check shots, a reading under knock_limit_px (1.5) is left to the next one, with a
note on the frame (defer_to_check_shots); a frame over the limit is not shot again (the camera moved for the next
shot too): the session stops. Without periodic check shots only a reading with no second verified lamp to measure
against, or whose readings against the next lamps disagree, is left that way (defer_unconfirmed), to one check
shot at the end of the capture.

Frames wider than registration_size (a 24 MP camera's 6000 px are binned by 12) are registered binned, and the
lighting's pull on a reading is a share of the binned image's pixels, not of the frame's. Measured on the relief
rendered clean (lamps jittered 1 mm, energies +-5 %) at three sizes and binned to 512 px wide, nearest-lamp read
(median, p95, max, binned pixels, check shots on): 0.11, 0.51, 0.59 at 512x384; 0.14, 0.47, 0.65 at 1536x1152
(binned by 3); 0.13, 0.47, 0.66 at 3072x2304 (by 6). The lighting model read at most 0.072 binned px on its
35-37 frames at both of those sizes (0.22 and 0.43 of the frames' pixels), 0.071 of the 1536 px frame's pixels
registered unbinned (1.0 s a frame against 0.14). So the per-frame limits (shift, model, knock) are in the
binned image's pixels, and a frame binned by f is flagged from f times them. Taken as the frame's own pixels they
flagged 20 of the 64 clean frames at 3072 px, and with check shots on the session stopped at its second frame.
The check shots' and the fiducial's limits stay in the frame's pixels: a check shot of the relief at 3072 px read
clean at 0.0024 px, and motions of (0.1, 0.05), (-0.07, -0.12) and (0.25, -0.25) px to within 0.006 px. With a
camera of many megapixels the check shots therefore carry the sub-pixel goal, and each frame on its own is
flagged from 0.5 f of its pixels. Registering finer does not simply help: the relief at 1536 px registered
unbinned read a median 0.04 px but one frame at 3.0 px, binned by 2 a median 0.29 px, and a full-resolution
512x384 crop of its centre (the smooth boss) failed outright (median 2.8 px).

NOT FINISHED (issue 4), per frame: the 0.25 px goal holds on synthetic renders only. Measured on perfectly
registered synthetic stacks (64 lamps, 320x240, Lorentzian, GGX and jittered-lamp scenes): nearest-lamp reads
0.23 px p95, 0.36 px max (shading moves it, and phase normalisation pulls sub-pixel estimates toward whole
pixels: 0.3 px reads about 0.22), hence its 0.5 px default limit; lighting-model reads at most 0.065 px on the
37-41 frames it registers, and a 0.25 px shift reads 0.15-0.30 px (within 0.1 px), hence its 0.12 px limit. On
the real captures (item9, item12: 8-bit JPEG, 47-48 lamps ~20 deg apart) lighting-model reads up to 0.4 px (item9)
and 0.97 px (item12) on frames whose true registration is unknown: it would stop those sessions, so it is not the
default until it is validated on a capture with known registration (a fiducial in view gives one: fiducial_box).
What limits it there was measured frame by frame (only earlier frames as references, as in a capture): the phase
correlation against the prediction, before the Lucas-Kanade refinement, reads clean frames at most 0.19 px (item9,
289x279) and 0.14 px (item12, 500x500), the refinement up to 0.75 and 0.64 px; but a true 0.25 px shift of those
frames reads 0.04-0.45 px (median 0.20) by the phase correlation, 0.05-0.86 px refined. An estimator spread of
about 0.2 px on images this small and 8-bit leaves no threshold that flags 0.25 px without false alarms.
Nor are those two captures in register: read over every pair of nearby lamps (drift.py, `dome verify --drift`), the
camera creeps 0.70 px in y over item12's capture and 0.79 px over item9's, steadily and alike from the odd and the
even frames, so readings of several tenths of a pixel there may be true, and false alarms cannot be counted on them.
Some of them are: with each frame moved back by the position drift.py solves for it (cubic spline), the
lighting-model readings fall, item9 from a median of 0.17 px (max 0.75) to 0.11 (max 0.36), and they rise again
when the positions are undone 1.5 or 2 times over, or added instead (0.27); on item12 they fall from 0.23 (max
0.64) to 0.19 (0.55) and go on falling to 0.12 (0.47) at 2.5 times the positions, as drift.py reading sub-pixel
motion short would have it (measured 2026-12-21, 27-28 frames registered by the model). What is left, up to
0.36-0.47 px, is still over the model's 0.12 px limit. A capture with a matte target in view settles it:
regstudy.py (`dome verify --against-fiducial`) reads each frame's true position on the target and counts each
method's false alarms and misses against it.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from threadpoolctl import ThreadpoolController

from .registration import (RepeatReference, apodisation, binned_mono, block_means, channel_mean, gradient_of_log,
                           lighting_change, local_lighting_model, log_of, phase_correlation, refine_shift,
                           register_repeat, shift_between, shift_spectrum)


@dataclass
class VerifyConfig:
    shape: tuple[int, int] | None = None     # expected (H, W); None: take the first frame's
    dark_fraction: float = 0.05              # dark if the mean is below this share of the verified frames' median
    dark_floor: float = 0.002                # ... or below this absolute level (linear, full scale 1)
    saturated_max: float = 0.10              # largest share of pixels at full scale
    # The per-frame limits below (shift_limit_px, model_shift_limit_px, knock_limit_px) are in pixels of the image
    # registered, the frame binned to at most registration_size wide: a frame binned by f is flagged from f times
    # the limit in its own pixels. What limits those readings is the change of lighting, whose pull lives in the
    # binned image (module docstring: "Frames wider than registration_size"). The check shots' and the fiducial's
    # limits are the frame's own pixels.
    shift_limit_px: float = 0.5              # flag a shift at or above this (0.25 is the goal: see above)
    # "nearest-lamp": phase correlation against the nearest verified lamp (the default, see above);
    # "lighting-model": against the image predicted from the verified lamps around this one (registration.py),
    # flagged from model_shift_limit_px (figures above). Frames that have too few
    # verified neighbours around them, or whose prediction would extrapolate too far, fall back to nearest-lamp.
    registration_method: str = "nearest-lamp"
    model_shift_limit_px: float = 0.12
    model_lamps: int = 8                     # the model uses at most this many nearest verified lamps ...
    model_min_lamps: int = 4                 # ... and at least this many, all within reference_max_deg
    model_max_extrapolation: float = 2.5     # sum of |prediction weights| (1: the lamp lies among its neighbours)
    side_max_elevation_deg: float = 70.0     # only lamps lower than this have a clear "lit side"
    side_min_references: int = 6             # verified frames before the side is judged by shading (see above) ...
    side_centroid_margin: float = 0.1        # ... until then by the brightness centroid, from -this
    registration_size: int = 512             # frames are compared at most this wide (binned), for speed
    reference_max_deg: float = 35.0          # register only against a verified lamp at most this far away
    # A shift at the limit against the nearest lamp is measured against up to this many next-nearest verified lamps
    # too, and the smallest reading stands (Verifier._confirm; the figures behind it in the module docstring).
    confirm_references: int = 2
    # With check shots (the capture sets defer_to_check_shots) a nearest-lamp reading at the limit but under
    # knock_limit_px passes, with a note: the next check shot measures the camera against the same light to 0.01 px,
    # and a motion found there has the frames since the last good one shot again. Replayed through the simulator
    # with fresh noise, item9's lamp 2 read 0.51 and 1.18 px against lamps 1 and 0 (both on the same side along the
    # ring, so their pulls add), lamps 6 and 15 read 0.64-0.73 and 0.50-0.53 px against their one neighbour; the
    # check shots read the camera in register to 0.002 px. What it gives up: a knock under the knock limit that
    # comes back before the next check shot.
    defer_to_check_shots: bool = False
    knock_limit_px: float = 1.5
    # Without periodic check shots (defer_to_check_shots off), only a reading that no other lamp confirms is left,
    # under the knock limit, to a check shot the capture then fires at its end (CaptureEngine: check_shot_owed):
    # one verified lamp within reference_max_deg (a first ring's lamp has only the one before it), or readings
    # against the next lamps that disagree with it (Verifier._confirm). On the relief rendered clean at 512x384,
    # lamps 6, 10 and 16 read 0.51-0.59 px against their one lamp; item9 replayed, lamp 2 read 0.53 and 1.25 px
    # against lamps 1 and 0: each stopped the session. A reading that another lamp confirms still stops it there.
    defer_unconfirmed: bool = False
    # A matte fiducial target in view (x0, y0, x1, y1 in pixels): registration uses only that box, whose look does
    # not change with the light but for its brightness, against the first verified frame. Measured on synthetic
    # stacks: clean frames read <= 0.01 px, true shifts are read to within 0.11 px; hence the lower limit.
    fiducial_box: tuple[int, int, int, int] | None = None
    fiducial_shift_limit_px: float = 0.15
    # A check shot (the first lamp fired again) against that lamp's frame: flagged from this shift. Measured on the
    # real captures replayed with fresh noise: clean shots read <= 0.004 px, shifts within 0.01 px.
    check_shot_limit_px: float = 0.10
    # Lighting change (registration.lighting_change) between the same lamp's pictures: <= 0.007 measured, up to
    # 0.023 for a synthetic check shot after sub-pixel motion (the simulator's spline shift clipped in dark metal);
    # the nearest other lamp >= 0.03 (synthetic relief), >= 0.09 (white card), >= 0.11 (real captures). A frame that
    # differs less than same_light_max_change from the frame before it (another lamp) is that frame's picture again;
    # a check shot that differs more than check_shot_max_change from its frame is another lamp's picture. Either
    # way the camera's files are out of step with the lamps.
    same_light_max_change: float = 0.015
    check_shot_max_change: float = 0.05
    # Off for calibration targets: chrome balls on a bare plate show nothing but glints and cast shadows that move
    # with the lamp, which the gradient registration would read as camera motion. (A moved camera shows there as
    # a sphere limb that no longer fits a circle in the capture's mean image: the calibration's limb_rms_px.)
    registration: bool = True

    def __post_init__(self):
        self.validate()

    def validate(self):
        """Raise ValueError for a setting out of its choices (also after fields were set one by one)."""
        if self.registration_method not in REGISTRATION_METHODS:
            raise ValueError(f"registration_method {self.registration_method!r}: use one of "
                             f"{', '.join(REGISTRATION_METHODS)}")
        if self.side_min_references < 3 or self.side_centroid_margin < 0:
            raise ValueError("side_min_references: at least 3 (three unknowns per block); side_centroid_margin: >= 0")


REGISTRATION_METHODS = ("nearest-lamp", "lighting-model")


@dataclass
class RepeatCheck:
    """A check shot: `lamp` fired again, compared with its verified frame."""
    lamp: int
    status: str                 # "ok", "moved", "mismatch" (not that lamp's picture) or "inconclusive" (dark, or
    shift_px: float | None = None  # another size: nothing measured)
    dx: float = 0.0
    dy: float = 0.0
    correlation: float | None = None
    reason: str = ""

    @property
    def failed(self) -> bool:
        return self.status in ("moved", "mismatch")

    def as_dict(self) -> dict:
        return {"lamp": self.lamp, "status": self.status,
                "shift_px": None if self.shift_px is None else round(self.shift_px, 4),
                "dx": round(self.dx, 4), "dy": round(self.dy, 4),
                "correlation": None if self.correlation is None else round(self.correlation, 5), "reason": self.reason}


@functools.cache
def _blas() -> ThreadpoolController:
    """The BLAS libraries loaded (looked up once, at the first check: by then numpy's and scipy's are in)."""
    return ThreadpoolController()


def one_blas_thread():
    """A context: BLAS on one thread within it (threadpoolctl). Its matrices here are small (the upsampled DFT's,
    least squares over a few dozen lamps): OpenBLAS's second thread only spun, and doubled a check's CPU time
    (47 -> 96 ms per 512x384 frame) beside a capture that needs that core for the camera's files.

    OpenBLAS (without OpenMP) has one thread pool for the process, and threadpoolctl lets only one thread at a time
    set its size: the first to set it, until it leaves its last limit; the others' limits do nothing. Two threads
    checking at once (a capture's "verify" and "record") would each come and go, and the first to leave would lift
    the limit from under the other. So a capture holds the limit for its whole run, from its own thread
    (CaptureEngine.run), and the limits of the checks within do nothing."""
    return _blas().limit(limits=1, user_api="blas")


def _one_blas_thread(fn):
    """Run fn with BLAS on one thread (one_blas_thread)."""
    @functools.wraps(fn)
    def run(*args, **kwargs):
        with one_blas_thread():
            return fn(*args, **kwargs)
    return run


class CheckReference(NamedTuple):
    """The verified frame check shots of its lamp are compared with, prepared once (prepare_check_reference)."""
    shape: tuple                   # (H, W, 3) of the frame
    mean: float
    factor: int                    # binning factor of the comparison
    repeat: RepeatReference        # its binned monochrome image, prepared


def prepare_check_reference(reference: np.ndarray, config: VerifyConfig) -> CheckReference:
    """The verified frame (H, W, 3) linear, prepared for check_repeat: a session compares every check shot with
    the same frame (this is a third of a comparison's cost)."""
    mono, factor = binned_mono(reference, config.registration_size)
    return CheckReference(reference.shape, float(reference.mean()), factor, RepeatReference(mono))


@_one_blas_thread
def check_repeat(lamp: int, reference: np.ndarray | CheckReference, img: np.ndarray,
                 config: VerifyConfig) -> RepeatCheck:
    """Compare a check shot `img` with `reference`, the verified frame of the same lamp (both (H, W, 3) linear;
    the frame may come prepared by prepare_check_reference)."""
    if not isinstance(reference, CheckReference):
        reference = prepare_check_reference(reference, config)
    if img.shape != reference.shape:
        return RepeatCheck(lamp, "inconclusive", reason=f"check shot of lamp {lamp}: the image is {img.shape[1]}x"
                           f"{img.shape[0]}, the frame is {reference.shape[1]}x{reference.shape[0]}")
    mean, ref_mean = float(img.mean()), reference.mean
    if mean < config.dark_floor or mean < 0.5 * ref_mean:
        return RepeatCheck(lamp, "inconclusive", reason=f"check shot of lamp {lamp} is dark (mean {mean:.4f}, the "
                           f"frame's {ref_mean:.4f}): the flash did not light it; registration not measured")
    ref_mono, factor = reference.repeat, reference.factor
    mono, _ = binned_mono(img, config.registration_size)
    bdx, bdy, corr, se, change = register_repeat(ref_mono, mono)
    dx, dy, se = bdx * factor, bdy * factor, se * factor              # binned pixels -> the frame's
    shift = float(np.hypot(dx, dy))
    if change > config.check_shot_max_change:
        return RepeatCheck(lamp, "mismatch", shift, dx, dy, corr,
                           f"the check shot of lamp {lamp} is not lit as its frame is (lighting change {change:.3f}, "
                           f"the same lamp gives below {config.check_shot_max_change}): the camera's files are out "
                           "of step with the lamps (a late or lost file), or the object moved")
    # The readings err by up to ~10x this ideal bound (JPEG noise is not white; measured on the real captures and
    # a rendered white card): beyond a tenth of the limit the scene cannot tell.
    if se > config.check_shot_limit_px / 10:
        return RepeatCheck(lamp, "inconclusive", shift, dx, dy, corr,
                           f"check shot of lamp {lamp}: too little texture to register to "
                           f"{config.check_shot_limit_px} px (standard error {se:.3f} px); registration not measured")
    if shift >= config.check_shot_limit_px:
        return RepeatCheck(lamp, "moved", shift, dx, dy, corr,
                           f"camera moved {shift:.2f} px (dx {dx:+.2f}, dy {dy:+.2f}) since the first shot of "
                           f"lamp {lamp}, measured on it fired again")
    return RepeatCheck(lamp, "ok", shift, dx, dy, corr)


@dataclass
class FrameCheck:
    lamp: int
    ok: bool
    reason: str = ""                          # plain words for the operator when not ok
    shift_px: float = 0.0
    dx: float = 0.0                           # x toward image right
    dy: float = 0.0                           # y toward image top
    mean: float = 0.0
    saturated: float = 0.0
    side_score: float = 0.0
    side_method: str = ""              # "shading" or "centroid" (shading_side_score, lit_side_score)
    reference_lamp: int | None = None        # None: not registered (no verified lamp near enough yet)
    registration: str = ""                   # how: "nearest-lamp", "lighting-model" or "fiducial"
    model_lamps: tuple = ()                  # the lamps the lighting model was built from
    same_as: int | None = None               # lit exactly as this lamp's frame was: the same picture again
    unreliable: bool = False                 # the readings below disagree, far past any shading pull: the
                                             # estimator failed on this frame (not a motion; see check())
    limit_px: float | None = None            # the shift this frame was flagged from, its own pixels (registered)
    readings: tuple = ()                     # ((reference lamp, shift px), ...): a shift at the limit, measured
                                             # against the next nearest lamps too
    note: str = ""                           # for an ok frame: what was seen and left to a later check
    deferred: bool = False                   # a shift at the limit, left to a check shot (note says which)
    reshoot: bool = True                     # False: another shot under the same settings would fail the same way

    @property
    def moved(self) -> bool:
        """Failed as a camera motion: a registration reading at or over its limit."""
        return not self.ok and self.limit_px is not None and not self.unreliable and self.shift_px >= self.limit_px

    def as_dict(self) -> dict:
        shift = round(self.shift_px, 4) if self.reference_lamp is not None and not self.unreliable else None
        return {"lamp": self.lamp, "status": "ok" if self.ok else "failed", "shift_px": shift,
                "dx": round(self.dx, 4), "dy": round(self.dy, 4), "reason": self.reason,
                "mean": round(self.mean, 6), "saturated": round(self.saturated, 6),
                "side_score": round(self.side_score, 4), "side_method": self.side_method or None,
                "reference_lamp": self.reference_lamp, "limit_px": self.limit_px,
                "registration": self.registration or None, "model_lamps": list(self.model_lamps),
                "same_as": self.same_as, "readings": [list(x) for x in self.readings], "note": self.note,
                "deferred": self.deferred}


def saturated_share(img: np.ndarray, level: float = 0.999) -> float:
    """The share of an (H, W, C) linear image's pixels with a channel at `level` or over (full scale 1): each plane
    compared in turn, then the planes' flags or-ed (a third of the time of their maximum first, 0.14 s for 24 MP)."""
    over = np.asarray(img) >= np.float32(level)
    if over.ndim == 2:
        return float(over.mean())
    any_over = over[..., 0].copy()
    for c in range(1, over.shape[-1]):
        any_over |= over[..., c]
    return float(np.count_nonzero(any_over)) / any_over.size


def lit_side_score(img: np.ndarray, light: np.ndarray) -> float:
    """How far the image's brightness centroid lies toward the lamp's side, in [-1, 1]-ish units.

    Near light makes the half of the field nearer a lamp brighter, and shading does the same on a relief; a frame
    lit by the opposite lamp scores negative."""
    mono = np.asarray(img, dtype=np.float64)
    if mono.ndim == 3:
        mono = channel_mean(mono)
    h, w = mono.shape
    ys, xs = np.mgrid[0:h, 0:w]
    total = mono.sum()
    if total <= 0:
        return 0.0
    cx = ((mono * xs).sum() / total - (w - 1) / 2) / (w / 2)
    cy = -((mono * ys).sum() / total - (h - 1) / 2) / (h / 2)  # toward image top
    d = np.asarray(light[:2], dtype=np.float64)
    n = np.linalg.norm(d)
    return float((cx * d[0] + cy * d[1]) / n) if n > 0 else 0.0


def shading_side_score(ref_dirs: np.ndarray, ref_blocks: np.ndarray, blocks: np.ndarray,
                       light: np.ndarray) -> float | None:
    """How much better the frame's block means (B,) match the Lambertian prediction for its lamp `light` (3,) than
    for that lamp mirrored through the dome's axis (-x, -y, z): the difference of the two correlations, in [-2, 2].

    The prediction fits, per block, albedo x normal to the verified frames (ref_dirs (N, 3) unit, ref_blocks (N, B))
    by least squares. None when those directions do not span 3-D well enough or a prediction is flat."""
    L = np.asarray(ref_dirs, dtype=np.float64)
    if len(L) < 3 or np.linalg.svd(L, compute_uv=False)[-1] < 0.1 * np.sqrt(len(L)):
        return None
    X = np.linalg.lstsq(L, np.asarray(ref_blocks, dtype=np.float64), rcond=None)[0]      # (3, B)
    light = np.asarray(light, dtype=np.float64) / np.linalg.norm(light)
    own = np.maximum(light @ X, 0.0)
    mirrored = np.maximum((light * np.array([-1.0, -1.0, 1.0])) @ X, 0.0)
    b = np.asarray(blocks, dtype=np.float64)
    if min(own.std(), mirrored.std(), b.std()) <= 0.0:
        return None
    return float(np.corrcoef(b, own)[0, 1] - np.corrcoef(b, mirrored)[0, 1])


SIDE_BLOCKS = 32       # the side check's grid of block means


class _Reference(NamedTuple):
    """A verified frame, kept for registering the frames that follow."""
    lamp: int
    direction: np.ndarray          # (3,) unit
    compared: np.ndarray           # what later frames are compared with: the gradient image's shift_spectrum
                                   # (made once: a frame is compared with up to three references), or the
                                   # fiducial crop
    log_image: np.ndarray | None   # the binned log frame, float32 (lighting-model only)


@dataclass
class Verifier:
    """Checks frames one by one; frames that pass become references for the following ones."""

    config: VerifyConfig = field(default_factory=VerifyConfig)
    _refs: list = field(default_factory=list)      # [_Reference]
    _means: list = field(default_factory=list)
    _side: list = field(default_factory=list)      # [(direction, SIDE_BLOCKS**2 block means)] past the side check
    _previous: tuple | None = None                 # (lamp, block means) of the frame checked last

    @_one_blas_thread
    def check(self, lamp: int, light: np.ndarray, img: np.ndarray) -> FrameCheck:
        cfg = self.config
        light = np.asarray(light, dtype=np.float64)
        if img.ndim != 3 or img.shape[2] != 3:
            return FrameCheck(lamp, False, f"lamp {lamp}: the image has shape {img.shape}, not (H, W, 3)")
        if cfg.shape is None:
            cfg.shape = img.shape[:2]
        if img.shape[:2] != tuple(cfg.shape):
            return FrameCheck(lamp, False, f"lamp {lamp}: the image is {img.shape[1]}x{img.shape[0]}, the session's "
                              f"are {cfg.shape[1]}x{cfg.shape[0]}: were camera settings changed?")
        mean = float(img.mean())
        sat = saturated_share(img)
        r = FrameCheck(lamp, True, mean=mean, saturated=sat)
        # (binned once: the same-picture check and registration both work on it)
        mono, factor = binned_mono(img, cfg.registration_size)
        blocks, previous = block_means(mono), self._previous
        self._previous = (lamp, blocks)
        typical = float(np.median(self._means)) if self._means else None
        if mean < cfg.dark_floor or (typical and mean < cfg.dark_fraction * typical):
            r.ok, r.reason = False, (f"lamp {lamp}: the image is dark (mean {mean:.4f}"
                                     + (f", typical {typical:.4f}" if typical else "") + ") — the flash did not "
                                     "light this exposure: check the flash unit and the X-sync cable")
            return r
        if sat > cfg.saturated_max:
            r.ok, r.reshoot = False, False
            r.reason = (f"lamp {lamp}: {100 * sat:.1f} % of the pixels are saturated (limit "
                        f"{100 * cfg.saturated_max:.0f} %): reduce the exposure or flash power")
            return r
        if previous is not None and previous[0] != lamp:
            change = lighting_change(previous[1], blocks)
            if change <= cfg.same_light_max_change:  # (NaN, nothing to compare, passes)
                r.ok, r.same_as = False, previous[0]
                r.reason = (f"lamp {lamp}: the image is lit exactly as lamp {previous[0]}'s was (lighting change "
                            f"{change:.4f}): the same picture again — the camera's files are out of step with the "
                            "lamps (a late file)")
                return r
        direction = light / np.linalg.norm(light)
        elevation = np.degrees(np.arcsin(np.clip(direction[2], -1, 1)))
        side_blocks = block_means(mono, SIDE_BLOCKS).ravel() if cfg.registration else np.empty(0)
        shading = None
        if cfg.registration and len(self._side) >= cfg.side_min_references:
            shading = shading_side_score(np.array([d for d, _ in self._side]), np.array([b for _, b in self._side]),
                                         side_blocks, direction)
        if shading is not None:
            r.side_score, r.side_method = shading, "shading"
            wrong_side = r.side_score < 0
        else:
            r.side_score, r.side_method = lit_side_score(mono, light), "centroid"   # (binned: the same centroid)
            wrong_side = r.side_score < (-cfg.side_centroid_margin if cfg.registration else 0.0)
        if elevation < cfg.side_max_elevation_deg and wrong_side:
            how = ("its shading matches the lamp across the dome better than this one" if shading is not None
                   else "its brightness lies on the far side")
            r.ok, r.reason = False, (f"lamp {lamp}: the image is lit from the other side than lamp {lamp} is "
                                     f"({how}, score {r.side_score:.3f}): a wrong lamp fired, or the lamp map is "
                                     "wrong")
            return r
        if side_blocks.size:
            self._side.append((direction, side_blocks))
        if not cfg.registration:
            self._means.append(mean)
            return r
        if cfg.fiducial_box is not None:
            return self._check_fiducial(r, lamp, direction, img)
        log_img = log_of(mono)
        grad = gradient_of_log(log_img)
        spectrum = shift_spectrum(grad)
        angles = np.degrees(np.arccos(np.clip(np.array([ref.direction for ref in self._refs]).reshape(-1, 3)
                                              @ direction, -1, 1)))
        if len(angles) and angles.min() <= cfg.reference_max_deg:
            nearest = self._refs[int(np.argmin(angles))]
            r.reference_lamp, r.registration, limit = nearest.lamp, "nearest-lamp", cfg.shift_limit_px
            model = self._lighting_model(direction, angles) if cfg.registration_method == "lighting-model" else None
            fine = None
            if model is not None:
                predicted, derivatives, lamps = model
                coarse = shift_between(shift_spectrum(gradient_of_log(predicted)), spectrum, grad.shape)
                fine = refine_shift(log_img, predicted, derivatives, coarse)
                if np.hypot(fine[0] - coarse[0], fine[1] - coarse[1]) > 1.0:  # the refinement diverged
                    fine = None
            if fine is not None:
                r.dx, r.dy = fine
                r.registration, r.model_lamps, limit = "lighting-model", lamps, cfg.model_shift_limit_px
            else:
                r.dx, r.dy = shift_between(nearest.compared, spectrum, grad.shape)
            r.dx, r.dy = r.dx * factor, r.dy * factor
            r.shift_px = float(np.hypot(r.dx, r.dy))
            limit, knock = limit * factor, cfg.knock_limit_px * factor   # (binned pixels -> the frame's)
            r.limit_px = limit
            agreeing = True
            if r.shift_px >= limit and not r.model_lamps:
                agreeing = self._confirm(r, spectrum, grad.shape, factor, angles)
                unconfirmed = len(r.readings) == 1 or not agreeing
                r.deferred = r.shift_px < knock and (cfg.defer_to_check_shots or cfg.defer_unconfirmed and unconfirmed)
            # A motion reads the same against every reference. Readings past the knock limit of which none
            # agrees with the smallest are the estimator failing on this frame (a dim, noisy frame: item12's lamp
            # 10, a quarter of its neighbours' light, read 47 and 78 px against lamps 9 and 8 in the simulator,
            # 0.55 px without its noise); a motion there shows on the frames that follow, and at the check shots.
            r.unreliable = not agreeing and r.shift_px >= knock
            against = (f"the lighting predicted from lamps {', '.join(map(str, r.model_lamps))}" if r.model_lamps
                       else "lamp " + ", ".join(f"{ref} ({px:.2f} px)" for ref, px in r.readings)
                       if r.readings else f"lamp {r.reference_lamp}")
            if r.unreliable:
                r.note = (f"registration unreliable on this frame ({against} disagree): not a camera motion, which "
                          "reads the same against every frame; a motion shows on the following frames and check shots")
            elif r.deferred:
                r.note = (f"{r.shift_px:.2f} px against {against}: under the {knock:g} px knock limit, "
                          + ("left to the next check shot" if cfg.defer_to_check_shots else
                             f"with no other lamp within {cfg.reference_max_deg:g} deg to confirm it: left to a "
                             "check shot at the end" if len(r.readings) == 1 else
                             "no other lamp's reading confirms it: left to a check shot at the end"))
            elif r.shift_px >= limit:
                r.ok, r.reshoot = False, False     # (a camera that moved moves every shot after it too)
                r.reason = (f"camera moved {r.shift_px:.2f} px at lamp {lamp} (dx {r.dx:+.2f}, dy {r.dy:+.2f} "
                            f"against {against}): check the camera mount")
                return r
        keep = log_img.astype(np.float32) if cfg.registration_method == "lighting-model" else None
        if not r.unreliable:   # (a frame the estimator failed on would mislead the frames registered against it)
            self._refs.append(_Reference(lamp, direction, spectrum, keep))
        self._means.append(mean)
        return r

    def _confirm(self, r: FrameCheck, spectrum: np.ndarray, shape: tuple, factor: float, angles: np.ndarray) -> bool:
        """A shift at the limit against the nearest lamp, measured again against the next nearest verified lamps
        (up to confirm_references, within reference_max_deg; spectrum: the frame's shift_spectrum, of an image of
        `shape`); the smallest reading stands. A camera motion shows
        against every earlier frame; the shading's pull on the estimate differs from one reference to the next.
        Returns whether another reading agrees with the one that stands (True when there is no other)."""
        cfg = self.config
        readings = [(r.reference_lamp, r.shift_px, r.dx, r.dy)]
        for i in np.argsort(angles)[1:1 + cfg.confirm_references]:
            if angles[i] > cfg.reference_max_deg:
                break
            dx, dy = shift_between(self._refs[int(i)].compared, spectrum, shape)
            dx, dy = dx * factor, dy * factor
            readings.append((self._refs[int(i)].lamp, float(np.hypot(dx, dy)), dx, dy))
        r.readings = tuple((ref, round(px, 4)) for ref, px, _, _ in readings)
        r.reference_lamp, r.shift_px, r.dx, r.dy = min(readings, key=lambda x: x[1])
        # Does another reading agree with the one that stands (to half its length, or the limit)? True with no other.
        tol = max(0.5 * r.shift_px, cfg.shift_limit_px * factor)
        others = [(dx, dy) for ref, _, dx, dy in readings if ref != r.reference_lamp]
        return not others or any(np.hypot(dx - r.dx, dy - r.dy) <= tol for dx, dy in others)

    def _lighting_model(self, direction: np.ndarray, angles: np.ndarray):
        """(predicted log image, its two direction derivatives, the lamps used) for a lamp at `direction`, from
        the verified lamps around it (`angles`: degrees from each reference to it); None when too few lie near
        enough or the prediction would extrapolate."""
        cfg = self.config
        order = [int(i) for i in np.argsort(angles)[:cfg.model_lamps] if angles[i] <= cfg.reference_max_deg]
        if len(order) < max(cfg.model_min_lamps, 3):
            return None
        refs = [self._refs[i] for i in order]
        logs = np.stack([ref.log_image for ref in refs]).astype(np.float64)
        dirs = np.array([ref.direction for ref in refs])
        predicted, derivatives, extrapolation = local_lighting_model(dirs, logs, direction)
        if extrapolation > cfg.model_max_extrapolation:
            return None
        return predicted, derivatives, tuple(ref.lamp for ref in refs)

    def _check_fiducial(self, r: FrameCheck, lamp: int, direction: np.ndarray, img: np.ndarray) -> FrameCheck:
        x0, y0, x1, y1 = self.config.fiducial_box
        crop = img[y0:y1, x0:x1].mean(axis=-1).astype(np.float64)
        crop = crop / max(float(crop.mean()), 1e-12)
        if self._refs:
            ref_lamp, ref = self._refs[0].lamp, self._refs[0].compared
            win = apodisation(("tukey", 0.3), ref.shape)
            rows, cols = phase_correlation(ref * win, crop * win, 100, normalization=None)
            r.dx, r.dy = -cols, rows
            r.shift_px, r.reference_lamp = float(np.hypot(r.dx, r.dy)), ref_lamp
            r.registration, r.limit_px = "fiducial", self.config.fiducial_shift_limit_px
            if r.shift_px >= self.config.fiducial_shift_limit_px:
                r.ok, r.reason = False, (f"camera moved {r.shift_px:.2f} px at lamp {lamp} (dx {r.dx:+.2f}, "
                                         f"dy {r.dy:+.2f}, on the fiducial): check the camera mount")
                return r
        self._refs.append(_Reference(lamp, direction, crop, None))
        self._means.append(r.mean)
        return r
