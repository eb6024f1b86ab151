"""The plan of a sequence, as pure functions: which lamps the controller fires in what order (frames, with a check
shot every so many frames and at the end), how far apart check shots must be for their lamp to recover, and how
much disk the rest of a session needs."""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ShotList:
    lamps: list[int]          # what the controller fires, in order
    kinds: list[str]          # per shot: "frame" or "check"


def check_lamp(lamps: list[int], check_shot_every: int, owed: bool = False) -> int | None:
    """The lamp check shots fire: the session's first; None when there are none to fire (owed: one is owed with
    periodic check shots off). (Also for calibration targets, whose per-frame registration is off: a glint is the
    same in both shots.)"""
    if (check_shot_every <= 0 and not owed) or not lamps:
        return None
    return lamps[0]


def shot_list(lamps: list[int], check: int | None, every: int, spacing: int = 0) -> ShotList:
    """The lamps with a check shot after every `every` frames and at the end; no lamps: the check shot alone.

    spacing: frames between check shots for the check lamp to recover (check_spacing), 0 when not known. When it
    is over `every`, the check shots are spread evenly instead, as many as fit, the last still at the end (a
    camera quicker than the lamps would otherwise have each check shot held by the controller until its lamp has
    recovered)."""
    if check is None:
        return ShotList(list(lamps), ["frame"] * len(lamps))
    if not lamps:
        return ShotList([check], ["check"])
    ends = set(range(every, len(lamps), every)) | {len(lamps)}  # frames shot when each check shot comes
    if spacing > every:
        n = max(1, len(lamps) // spacing)
        ends = {round(len(lamps) * (j + 1) / n) for j in range(n)}
    shots, kinds = [], []
    for i, k in enumerate(lamps):
        shots.append(k)
        kinds.append("frame")
        if i + 1 in ends:
            shots.append(check)
            kinds.append("check")
    return ShotList(shots, kinds)


def check_spacing(refire_ms: int | None, camera_cycle_s: float | None) -> int:
    """Frames between check shots for the check lamp to recover from its last flash (the controller's
    MIN_REFIRE_MS), at the camera's cycle; 0 when either is unknown."""
    if not camera_cycle_s or refire_ms is None:
        return 0
    return math.ceil(refire_ms / 1000 / camera_cycle_s)


def space_needed(frame_bytes: int, original_bytes: int, frames_left: int, check_shot_every: int) -> int:
    """Bytes the rest of a session stores: frames_left frames of frame_bytes each (the original and its linear
    copy) and the check shots among them (an original each, every check_shot_every frames; 0: none)."""
    checks = frames_left // check_shot_every if check_shot_every > 0 else 0
    return frames_left * frame_bytes + checks * original_bytes
