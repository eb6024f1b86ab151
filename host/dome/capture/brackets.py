"""A session's HDR brackets ([capture] hdr): once every frame is in, the lamps whose frames clip are fired again at
a shorter pulse; each such bracket is compared with its frame (the same light: a register check like a check
shot's), merged with it (hdr.merge, the ratio measured and checked against the lamp's history in the flash table)
and recorded, so the session's stack gives the fit the merged frame."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import hdr
from .. import stack as st
from ..checkshot import check_repeat
from ..controller import FramePlan, FrameResult
from ..flashtable import FlashTable
from ..protocol.table import TABLE
from ..session import Session
from .outbox import Outbox
from .policy import CapturePolicy

HDR_MODES = ("auto", "off", "always")


@dataclass
class BracketShot:
    """A bracket stored, for the verify thread."""
    result: FrameResult
    file: str                 # original/lampNN-short.<ext>
    timestamps_us: dict


@dataclass
class CheckedBracket:
    """A bracket as the verify thread found it: merged with its frame and compared with it, or why not."""
    shot: BracketShot
    long_pulse_us: int
    merged: hdr.Merged | None = None
    ratio: hdr.Ratio | None = None        # ratios only: measured, not merged
    check: dict | None = None
    failure: str = ""


class Brackets:
    def __init__(self, session: Session, policy: CapturePolicy, out: Outbox):
        self.session, self.policy, self.out = session, policy, out
        self.table = FlashTable.load(Path(policy.flash_ratios_file) if policy.flash_ratios_file else None)
        if self.table.problem:
            out.emit("warning", what="flash_ratios_unreadable", reason=self.table.problem)
        self.tried: set[int] = set()      # lamps bracketed (or tried) in this run: one bracket each
        self.pulses: dict[int, int] = {}  # frame of the bracket sequence -> its pulse, as planned
        self.ratios_only = policy.hdr == "ratios"   # (a white card's run: each lamp's ratios measured, not merged)
        self._room_image: tuple = (None, None)      # (the start ambient frame's checksum, its image): read once

    def due(self) -> list[int]:
        """Lamps still to bracket in this run (Session.brackets_due, less those tried)."""
        p = self.policy
        return [k for k in self.session.brackets_due(p.hdr, p.hdr_clip_share, p.hdr_budget) if k not in self.tried]

    def plan(self, lamps: list[int]) -> list[FramePlan]:
        """The bracket sequence: each lamp at a pulse shorter by hdr.step_for its clipped share (ratios only: at
        each of hdr.STEPS)."""
        p, out, least = self.policy, [], TABLE["protocol"]["min_pulse_us"]
        for k in lamps:
            share = self.session.frames[k].verification.get("saturated", 0.0)
            steps = hdr.STEPS if self.ratios_only else (hdr.step_for(share),)
            for step in steps:
                self.pulses[len(out)] = hdr.short_pulse(p.pulse_us, step, least)
                out.append(FramePlan(lamp=k, pulse_us=self.pulses[len(out)], xsync_timeout_ms=p.xsync_timeout_ms,
                                     confirm_us=p.confirm_us))
            self.tried.add(k)
        return out

    def _room(self) -> np.ndarray | None:
        """The room's light to take out of a frame and its bracket: the session's start ambient frame, when there
        is enough of it to subtract (Session.ambient_weights' rule)."""
        s = self.session
        share = s.ambient_share()
        if "start" not in s.ambient or share is None or share < s.AMBIENT_FLOOR:
            return None
        start = s.ambient["start"]
        if self._room_image[0] != start.linear_sha256:
            self._room_image = (start.linear_sha256, st.read_image(s.root / start.linear))
        return self._room_image[1]

    def check(self, shot: BracketShot) -> CheckedBracket:
        """Verify thread: decode the bracket, merge it with its frame's linear copy, compare the two."""
        s, lamp = self.session, shot.result.lamp
        rec = s.frames[lamp]
        got = CheckedBracket(shot, long_pulse_us=self.policy.pulse_us)   # (as planned: the measured one jitters)
        try:
            short = st.read_image(s.root / shot.file)
            long = st.read_image(s.root / rec.linear)
            room = self._room()
            if self.ratios_only:
                if room is not None:
                    long, short = st.subtract_ambient(long, room), st.subtract_ambient(short, room)
                got.ratio = hdr.measure_ratio(long, short)
                return got
            got.merged = hdr.merge(long, short, ambient=room)
        except (st.StackError, hdr.HdrError) as exc:
            got.failure = f"lamp {lamp}'s bracket could not be merged: {exc}"
            return got
        # The bracket as the frame would show it (its flash's light scaled, the room's as it is, clipped where the
        # frame is), so only motion is left between them.
        flash = short if room is None else st.subtract_ambient(short, room)
        like_long = flash * np.float32(got.merged.ratio.value) + (0 if room is None else room)
        like_long = np.minimum(like_long, np.float32(1.0))
        got.check = check_repeat(lamp, long, like_long, self.policy.verify).as_dict()
        return got

    def record(self, got: CheckedBracket):
        """Record thread: journal a merged bracket (or say why there is none) and learn its lamp's ratio."""
        lamp, pulse = got.shot.result.lamp, self.pulses.get(got.shot.result.frame, got.shot.result.pulse_us)
        if self.ratios_only and not got.failure:
            self.table.add(lamp, got.long_pulse_us, pulse, got.ratio.value)
            self.out.emit("flash_ratio_measured", lamp=lamp, pulse_us=pulse, ratio=round(got.ratio.value, 5))
            return
        if got.failure or got.check["status"] in ("moved", "mismatch"):
            reason = got.failure or (f"lamp {lamp}'s bracket does not match its frame ({got.check['reason']}): not "
                                     "merged, the frame is kept as shot")
            self.out.note("bracket_failed", lamp=lamp, reason=reason)
            self.out.emit("warning", what="bracket_failed", lamp=lamp, reason=reason)
            return
        m = got.merged
        off = self.table.check(lamp, got.long_pulse_us, pulse, m.ratio.value)
        rec = self.session.add_bracket(
            lamp=lamp, file=got.shot.file, merged=m.image, pulse_us=pulse, long_pulse_us=got.long_pulse_us,
            ratio=round(m.ratio.value, 5), ratio_spread=round(m.ratio.spread, 5), ratio_pixels=m.ratio.pixels,
            replaced=round(m.replaced, 6), still_clipped=round(m.still_clipped, 6), check=got.check,
            timestamps_us=got.shot.timestamps_us)
        self.table.add(lamp, got.long_pulse_us, pulse, m.ratio.value)
        self.out.emit("frame_bracketed", lamp=lamp, pulse_us=pulse, ratio=rec.ratio, replaced=rec.replaced,
                      still_clipped=rec.still_clipped, shift_px=got.check.get("shift_px"))
        if off:
            self.out.emit("warning", what="flash_ratio_changed", lamp=lamp, reason=off)

    def finish(self):
        """The run is over: the flash table learnt from it is kept (a table that cannot be written is said)."""
        if not self.tried:
            return
        try:
            self.table.save()
        except OSError as exc:
            self.out.emit("warning", what="flash_ratios_unsaved", reason=f"the flash ratios could not be saved to "
                          f"{self.table.path} ({exc}); the merges used the measured ratios all the same")
