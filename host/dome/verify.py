"""Per-frame verification of a capture, as each image arrives: decodable, the expected size and depth, not dark,
not the previous frame's picture again, lit from the expected side, and in pixel register with the frames already
verified; clipping is flagged. (Check shots, the camera against itself under the same light, are checkshot.py.)

Plain functions over arrays: images are float32 linear RGB (H, W, 3); light directions are unit 3-vectors in the
dome frame (x image right, y image top, z toward the camera).

The rules, in the order Verifier.check applies them:
- Dark below dark_floor or dark_fraction of the verified frames' median. Clipped past saturated_max: kept and
  flagged, not failed (the fit leaves clipped samples out; the session says so at its end).
- Lit as the frame before it (another lamp) to within same_light_max_change: the same picture again.
- Lit side (lamps below side_max_elevation_deg): by the shading against a Lambertian prediction from the verified
  frames once side_min_references of them span the directions (litside.shading_side_score < 0: the lamp across
  the dome matches better), before that by the brightness centroid past side_centroid_margin.
- Registration (binned to registration_size wide; the per-frame limits are in that image's pixels, so a frame
  binned by f is flagged from f times them): "nearest-lamp" (default) phase-correlates log-intensity gradients
  against the nearest verified lamp within reference_max_deg; "lighting-model" against the image its verified
  neighbours predict (registration.local_lighting_model), falling back to nearest-lamp where too few neighbours
  or too far an extrapolation. With a fiducial_box, only that matte target is registered, against the first
  frame. A nearest-lamp reading at the limit is measured again against confirm_references more lamps and the
  smallest stands (shading pulls differently against each reference; motion reads alike against all). Under
  knock_limit_px such a reading is left to a check shot, with a note (defer_to_check_shots, defer_unconfirmed);
  readings over it that no other agrees with are the estimator failing (`unreliable`), not a motion.

Why these rules and defaults, and what is measured of them (including what is not settled): docs/verification.md.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .blas import on_one_blas_thread
from .litside import SIDE_BLOCKS, lit_side_score, shading_side_score
from .registration import (apodisation, binned_mono, block_means, gradient_of_log, lighting_change,
                           local_lighting_model, log_of, phase_correlation, refine_shift, shift_between,
                           shift_spectrum)


@dataclass
class VerifyConfig:
    """The checks' settings; each default's reasoning and measurements are in docs/verification.md."""
    shape: tuple[int, int] | None = None     # expected (H, W); None: take the first frame's
    dark_fraction: float = 0.05              # dark if the mean is below this share of the verified frames' median
    dark_floor: float = 0.002                # ... or below this absolute level (linear, full scale 1)
    saturated_max: float = 0.10              # a frame with more of its pixels at full scale is flagged clipped
                                             # (kept: the fit leaves clipped samples out; told at the end)
    # Per-frame registration limits (shift, model, knock) are in pixels of the image registered (the frame binned
    # to at most registration_size wide); the check shots' and the fiducial's are the frame's own.
    shift_limit_px: float = 0.5              # nearest-lamp: flag a shift at or above this
    registration_method: str = "nearest-lamp"   # or "lighting-model" (REGISTRATION_METHODS)
    model_shift_limit_px: float = 0.12       # lighting-model: flag a shift at or above this
    model_lamps: int = 8                     # the model uses at most this many nearest verified lamps ...
    model_min_lamps: int = 4                 # ... and at least this many, all within reference_max_deg
    model_max_extrapolation: float = 2.5     # sum of |prediction weights| (1: the lamp lies among its neighbours)
    side_max_elevation_deg: float = 70.0     # only lamps lower than this have a clear "lit side"
    side_min_references: int = 6             # verified frames before the side is judged by shading ...
    side_centroid_margin: float = 0.1        # ... until then by the brightness centroid, from -this
    registration_size: int = 512             # frames are compared at most this wide (binned), for speed
    reference_max_deg: float = 35.0          # register only against a verified lamp at most this far away
    confirm_references: int = 2              # a reading at the limit is measured against this many more lamps
    # With check shots (the capture sets it) a nearest-lamp reading at the limit but under knock_limit_px passes
    # with a note, and the next check shot settles it; over the knock limit the session stops.
    defer_to_check_shots: bool = False
    knock_limit_px: float = 1.5
    # Without periodic check shots, only a reading no other lamp confirms (one verified lamp within reach, or
    # readings that disagree) is left, under the knock limit, to a check shot at the capture's end.
    defer_unconfirmed: bool = False
    # A matte fiducial target in view (x0, y0, x1, y1 in pixels): only that box is registered, against the first
    # verified frame, and flagged from fiducial_shift_limit_px.
    fiducial_box: tuple[int, int, int, int] | None = None
    fiducial_shift_limit_px: float = 0.15
    check_shot_limit_px: float = 0.10        # a check shot moved this far from its frame: the camera moved
    # Lighting change (registration.lighting_change): a frame changed less than same_light_max_change from the
    # frame before it (another lamp) is that picture again; a check shot changed more than check_shot_max_change
    # from its frame is another lamp's picture.
    same_light_max_change: float = 0.015
    check_shot_max_change: float = 0.05
    # Off for calibration targets: chrome balls on a bare plate show only glints and shadows that move with the
    # lamp, which registration would read as camera motion (the calibration checks its limb fit instead).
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
    clipped: bool = False                    # more than saturated_max of its pixels at full scale (kept, flagged)
    clipped_box: tuple | None = None         # where: (x0, y0, x1, y1) px from the top left round the clipped pixels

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
                "deferred": self.deferred, "clipped": self.clipped,
                "clipped_box": list(self.clipped_box) if self.clipped_box else None}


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


def clipped_box(img: np.ndarray, level: float = 0.999) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1), pixels from the top left, end exclusive: the box round an (H, W[, C]) linear image's pixels
    with a channel at `level` or over; None if there are none."""
    over = np.asarray(img) >= np.float32(level)
    if over.ndim == 3:
        over = over.any(axis=-1)
    rows, cols = np.flatnonzero(over.any(axis=1)), np.flatnonzero(over.any(axis=0))
    if not rows.size:
        return None
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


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

    @on_one_blas_thread
    def check(self, lamp: int, light: np.ndarray, img: np.ndarray) -> FrameCheck:
        """Check one frame, (H, W, 3) linear, of `lamp` lit from `light` (3,); a frame that passes becomes a
        reference for the frames after it."""
        cfg = self.config
        light = np.asarray(light, dtype=np.float64)
        if img.ndim != 3 or img.shape[2] != 3:
            return FrameCheck(lamp, False, f"lamp {lamp}: the image has shape {img.shape}, not (H, W, 3)")
        if cfg.shape is None:
            cfg.shape = img.shape[:2]
        if img.shape[:2] != tuple(cfg.shape):
            return FrameCheck(lamp, False, f"lamp {lamp}: the image is {img.shape[1]}x{img.shape[0]}, the session's "
                              f"are {cfg.shape[1]}x{cfg.shape[0]}: were camera settings changed?")
        r = FrameCheck(lamp, True, mean=float(img.mean()), saturated=saturated_share(img))
        if r.saturated > cfg.saturated_max:
            r.clipped, r.clipped_box = True, clipped_box(img)
        # (binned once: the same-picture check and registration both work on it)
        mono, factor = binned_mono(img, cfg.registration_size)
        blocks, previous = block_means(mono), self._previous
        self._previous = (lamp, blocks)
        direction = light / np.linalg.norm(light)
        if not (self._exposure_ok(r) and self._new_picture(r, previous, blocks) and self._side_ok(r, mono, light,
                                                                                                  direction)):
            return r
        if not cfg.registration:
            self._means.append(r.mean)
            return r
        if cfg.fiducial_box is not None:
            return self._check_fiducial(r, lamp, direction, img)
        log_img = log_of(mono)
        grad = gradient_of_log(log_img)
        spectrum = shift_spectrum(grad)
        if not self._register(r, direction, log_img, grad, spectrum, factor):
            return r
        keep = log_img.astype(np.float32) if cfg.registration_method == "lighting-model" else None
        if not r.unreliable:   # (a frame the estimator failed on would mislead the frames registered against it)
            self._refs.append(_Reference(lamp, direction, spectrum, keep))
        self._means.append(r.mean)
        return r

    def _exposure_ok(self, r: FrameCheck) -> bool:
        """Not dark (the flash lit it). A clipped frame passes, flagged (r.clipped): on a metal some clipping is the
        normal case, the fit leaves clipped samples out, and another shot at the same exposure would clip alike."""
        cfg, lamp, mean = self.config, r.lamp, r.mean
        typical = float(np.median(self._means)) if self._means else None
        if mean < cfg.dark_floor or (typical and mean < cfg.dark_fraction * typical):
            r.ok, r.reason = False, (f"lamp {lamp}: the image is dark (mean {mean:.4f}"
                                     + (f", typical {typical:.4f}" if typical else "") + ") — the flash did not "
                                     "light this exposure: check the flash unit and the X-sync cable")
            return False
        return True

    def _new_picture(self, r: FrameCheck, previous: tuple | None, blocks: np.ndarray) -> bool:
        """Not lit exactly as the frame checked before it (another lamp): that would be its picture again."""
        if previous is not None and previous[0] != r.lamp:
            change = lighting_change(previous[1], blocks)
            if change <= self.config.same_light_max_change:  # (NaN, nothing to compare, passes)
                r.ok, r.same_as = False, previous[0]
                r.reason = (f"lamp {r.lamp}: the image is lit exactly as lamp {previous[0]}'s was (lighting change "
                            f"{change:.4f}): the same picture again — the camera's files are out of step with the "
                            "lamps (a late file)")
                return False
        return True

    def _side_ok(self, r: FrameCheck, mono: np.ndarray, light: np.ndarray, direction: np.ndarray) -> bool:
        """Lit from its lamp's side (by the shading once enough frames are verified, by the centroid before)."""
        cfg, lamp = self.config, r.lamp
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
            return False
        if side_blocks.size:
            self._side.append((direction, side_blocks))
        return True

    def _register(self, r: FrameCheck, direction: np.ndarray, log_img: np.ndarray, grad: np.ndarray,
                  spectrum: np.ndarray, factor: float) -> bool:
        """Measure the frame's shift against the verified frames (nearest lamp or the lighting model); False when
        it fails as a camera motion. A frame with no verified lamp within reach is not registered and passes."""
        cfg, lamp = self.config, r.lamp
        angles = np.degrees(np.arccos(np.clip(np.array([ref.direction for ref in self._refs]).reshape(-1, 3)
                                              @ direction, -1, 1)))
        if not len(angles) or angles.min() > cfg.reference_max_deg:
            return True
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
        # A motion reads the same against every reference. Readings past the knock limit of which none agrees
        # with the smallest are the estimator failing on this frame (a dim, noisy frame); a motion there shows
        # on the frames that follow, and at the check shots.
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
            return False
        return True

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
