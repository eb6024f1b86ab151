"""Check shots: a lamp fired again during a capture and compared with its verified frame. The lighting is the
same, so nothing but the camera's motion is left between the two pictures (registration.register_repeat); a check
shot not lit as its frame was is another lamp's picture: the camera's files are out of step with the lamps."""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .blas import on_one_blas_thread
from .registration import RepeatReference, binned_mono, register_repeat
from .verify import VerifyConfig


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


@on_one_blas_thread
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
    # The readings err by up to ~10x this ideal bound (JPEG noise is not white: docs/verification.md): beyond a
    # tenth of the limit the scene cannot tell.
    if se > config.check_shot_limit_px / 10:
        return RepeatCheck(lamp, "inconclusive", shift, dx, dy, corr,
                           f"check shot of lamp {lamp}: too little texture to register to "
                           f"{config.check_shot_limit_px} px (standard error {se:.3f} px); registration not measured")
    if shift >= config.check_shot_limit_px:
        return RepeatCheck(lamp, "moved", shift, dx, dy, corr,
                           f"camera moved {shift:.2f} px (dx {dx:+.2f}, dy {dy:+.2f}) since the first shot of "
                           f"lamp {lamp}, measured on it fired again")
    return RepeatCheck(lamp, "ok", shift, dx, dy, corr)
