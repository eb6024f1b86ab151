"""What a capture session is allowed to do: the controller's timings, re-shoots, time-outs, check shots, the disk
reserve, and the verification's settings ([capture] and [verify] in domed.toml); and what a frame's controller
status tells the operator to check."""
from __future__ import annotations

from dataclasses import dataclass, field

from ..verify import VerifyConfig

STATUS_ADVICE = {
    "NO_FLASH": "did not fire — check the flash unit and its trigger cable",
    "DOUBLE_FLASH": "fired twice — check the flash unit's trigger",
    "NO_XSYNC": "got no X-sync from the camera — check the camera is awake and the X-sync cable",
    "DOUBLE_XSYNC": "saw two X-sync edges — check the X-sync cable",
}


@dataclass
class CapturePolicy:
    trigger: str = "CONTROLLER"          # or "HOST": the camera is fired by the host (e.g. over PTP)
    release_ms: int = 20
    pulse_us: int = 500
    xsync_timeout_ms: int = 2000
    confirm_us: int = 5000
    max_shots_per_lamp: int = 3          # the first shot and two re-shots
    camera_timeout_s: float = 10.0       # from a confirmed flash to the camera's file
    stray_file_s: float = 1.0            # after a failed frame, how long a stray file may still arrive
    replug_wait_s: float = 30.0          # how long an unplugged camera may take to come back
    max_controller_resets: int = 2
    check_shot_every: int = 16           # fire the first lamp again after this many frames (0: only once at the
                                         # end, when a frame's reading was left to it: _check_owed)
    camera_cycle_s: float | None = None  # the camera's release-to-ready time, when known: check shots are then
                                         # spaced so their lamp has recovered (the controller's MIN_REFIRE_MS)
    # Once the first frame is stored its size is known: when the disk holds less than the rest of the session
    # needs (frames, their linear copies, check shots) plus this much, the operator is warned (event "warning",
    # disk_space_low) while there is time to free space. The session goes on: a full disk stops it, resumably.
    reserve_bytes: int = 2 << 30         # (the fit's maps, the system's own needs)
    # HDR by flash pulse (brackets.py): "auto" fires again, at a shorter pulse, each lamp whose frame has more than
    # hdr_clip_share of its pixels at full scale, the most clipped first, up to hdr_budget of the session's lamps,
    # and merges the two; "always" every lamp; "off" none.
    hdr: str = "auto"
    hdr_clip_share: float = 0.002
    hdr_budget: float = 0.3
    flash_ratios_file: str | None = None  # the flash table (flashtable.py); domed: in the calibrations folder
    # Ambient frames (ambient.py): no lamp fired, at the session's start and end; their light is subtracted from
    # every frame, and a session whose room light is over ambient_limit of a lamp's is warned of.
    ambient_frames: bool = True
    ambient_limit: float = 0.01
    verify: VerifyConfig = field(default_factory=VerifyConfig)
