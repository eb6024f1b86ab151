"""The "record" thread's work in a capture: a checked frame's linear copy and record, and the verdict acted on
(re-shoot, stop, distrust what follows); a check shot compared with its lamp's frame and the frames it vouches for
failed when the camera moved. Everything that reads or changes the session's frame records happens here, in the
order shot."""
from __future__ import annotations

import shutil

from .. import stack as st
from ..checkshot import check_repeat, prepare_check_reference
from ..session import Session, lamp_ranges
from ..verify import FrameCheck, Verifier
from . import plan
from .items import CheckedFrame, CheckShot
from .outbox import Outbox
from .policy import CapturePolicy
from .trust import Trust


class Recorder:
    def __init__(self, session: Session, verifier: Verifier, policy: CapturePolicy, trust: Trust, out: Outbox):
        self.session, self.verifier, self.policy, self.trust, self.out = session, verifier, policy, trust, out
        self.space_checked = False           # (the free space is weighed once, at the first frame stored)
        self.check_reference = None          # (sha256, prepared linear image) of the frame check shots are
                                             # compared with (checkshot.prepare_check_reference)

    def check_one(self, shot: CheckShot):
        """Compare a check shot (its file's bytes, as downloaded) with its lamp's frame, while the store thread
        stores it; record the result once it is stored (stored.name; None: it was not, and is not recorded)."""
        s, r, stored = self.session, shot.result, shot.stored
        rec = s.frames.get(r.lamp)
        if rec is None or not rec.ok:
            return  # its frame failed: nothing to compare with until it is shot again
        if self.check_reference is None or self.check_reference[0] != rec.linear_sha256:
            self.check_reference = (rec.linear_sha256, prepare_check_reference(st.read_image(s.root / rec.linear),
                                                                                self.verifier.config))
        try:
            img = st.read_image_bytes(shot.data, shot.suffix)
        except st.StackError as exc:
            stored.wait()
            if stored.name is not None:
                self.out.note("check_shot_missed", lamp=r.lamp, status=f"undecodable: {exc}")
            return
        check = check_repeat(r.lamp, self.check_reference[1], img, self.verifier.config)
        stored.wait()
        if stored.name is None:
            return   # (the store's failure stops the session, with its reason)
        covers = list(self.trust.since_check)
        s.add_check_shot(file=stored.name, after_frames=shot.after, covers=covers, timestamps_us=shot.timestamps_us,
                         check=check.as_dict())
        self.out.emit("check_shot_verified", lamp=r.lamp, status=check.status, covers=covers,
                   shift_px=None if check.shift_px is None else round(check.shift_px, 3), reason=check.reason)
        if not check.failed:
            if check.status == "ok":
                self.trust.check_passed()
            return
        why = "out of register" if check.status == "moved" else "not its lamp's picture"
        self.trust.distrust = f"{check.reason}: this frame may be {why}"
        what = "camera_moved" if check.status == "moved" else "check_shot_mismatch"
        self.fail_after_the_fact(covers, self.trust.distrust, what, check.shift_px, dx=check.dx, dy=check.dy,
                                  correlation=check.correlation)
        since = (f"; the {len(covers)} frames shot since the last good check (lamps "
                 f"{lamp_ranges(covers)}) are marked failed" if covers else "")
        advice = (f"check the camera mount; `dome resume` checks the register first and goes on only if the camera "
                  f"is back within {self.verifier.config.check_shot_limit_px} px, otherwise capture the object again"
                  if check.status == "moved" else "check the object and the camera's files, then `dome resume`")
        self.trust.stop(f"{check.reason}{since}: {advice}")

    def record_one(self, item: CheckedFrame):
        """Record a frame as "verify" found it (its decoded image and check, why it could not be decoded, or the
        error that stopped its check), and act on the verdict."""
        s, r, shots = self.session, item.frame.result, item.frame.shots
        if item.error is not None:
            raise item.error
        if item.failure is not None:
            self.failed(r.lamp, shots, item.failure)
            return
        img, check = item.image, item.check
        if self.trust.distrust and check.ok:  # shot after the camera moved or its files fell out of step
            check.ok, check.reason = False, self.trust.distrust
            check.reshoot = False           # (shot again on `dome resume`, once the camera is put right)
        verification = check.as_dict()
        try:
            rec = s.add_frame(lamp=r.lamp, stored=item.frame.file, linear=img, status=r.status, attempt=shots - 1,
                              timestamps_us=item.frame.timestamps_us, verification=verification)
        except (OSError, st.StackError) as exc:
            self.trust.stop(self.out.disk_reason(f"store lamp {r.lamp}", exc))
            return
        if not self.space_checked:
            self.space_checked = True
            self.warn_if_space_short(rec)
        self.out.emit("frame_verified", lamp=r.lamp, ok=check.ok,
                   shift_px=None if verification["shift_px"] is None else round(verification["shift_px"], 3),
                   reason=check.reason, note=check.note, clipped=round(check.saturated, 4) if check.clipped else None,
                   done=len([k for k in s.manifest["lamps"] if k in s.frames and s.frames[k].ok]),
                   total=len(s.manifest["lamps"]))
        if check.same_as is not None and not self.trust.distrust:
            # Files out of step: this and every later file belongs to another exposure, and the one before may too.
            self.trust.distrust = f"{check.reason}: this frame may hold another lamp's picture"
            if check.same_as in s.frames and s.frames[check.same_as].ok:
                s.invalidate(check.same_as, self.trust.distrust)
            self.out.note("files_out_of_step", lamp=r.lamp, same_as=check.same_as)
            self.out.emit("fault", what="files_out_of_step", lamp=r.lamp, same_as=check.same_as)
            self.trust.stop(
                f"{check.reason}; lamps {check.same_as} and {r.lamp} will be shot again: check the camera's USB "
                "connection, then `dome resume`")
        if not check.ok:
            reason = check.reason
            if check.moved and self.trust.owed:
                reason += self.distrust_since_doubt(r.lamp, check)
            self.failed(r.lamp, shots, reason, reshoot=check.reshoot)
        else:
            self.trust.verified(r.lamp, bool(check.deferred), self.policy.check_shot_every > 0)

    def fail_after_the_fact(self, frames: list[int], why: str, what: str, shift_px: float, **reading):
        """Frames verified before, now found suspect (out of register, or not their lamp's picture): marked failed
        with `why`, journalled and reported as the fault `what`, with the reading that found it."""
        for k in frames:
            self.session.invalidate(k, why)
        self.out.note(what, shift_px=shift_px, frames=frames, **reading)
        self.out.emit("fault", what=what, shift_px=round(shift_px, 3), frames=frames)

    def distrust_since_doubt(self, lamp: int, check: FrameCheck) -> str:
        """A frame found the camera moved (confirmed against several lamps) after a reading was left in doubt
        (trust.owed): the motion may have come there. The frames shot since are marked failed; returns the words
        that say so, for the session's reason."""
        first, suspect = self.trust.since_doubt()
        why = (f"the camera moved by lamp {lamp} ({check.shift_px:.2f} px), and this frame was shot after lamp "
               f"{first}'s reading was left in doubt: it may be out of register")
        self.fail_after_the_fact(suspect, why, "camera_moved", check.shift_px, dx=check.dx, dy=check.dy)
        return f"; lamps {lamp_ranges(suspect)}, shot since lamp {first}'s reading was left in doubt, are marked failed"

    def warn_if_space_short(self, rec) -> None:
        """Warn (event "warning", what disk_space_low) when the session's disk holds less than the rest of the
        session will store, from its first frame's size, plus CapturePolicy.reserve_bytes."""
        s = self.session
        try:
            original = (s.root / rec.file).stat().st_size
            frame = original + (s.root / rec.linear).stat().st_size
            free = shutil.disk_usage(s.root).free
        except OSError:
            return
        needed = plan.space_needed(frame, original, len(s.remaining()), self.policy.check_shot_every)
        if free >= needed + self.policy.reserve_bytes:
            return
        reason = (f"{free / 1e9:.2f} GB free on the disk of {s.root}; the rest of this session needs about "
                  f"{needed / 1e9:.2f} GB ({frame / 1e6:.0f} MB a frame with its linear copy), and "
                  f"{self.policy.reserve_bytes / 1e9:.2f} GB should stay free for the fit: free space now, or the "
                  "session stops when the disk is full (every frame stored is kept; `dome resume` continues it)")
        self.out.emit("warning", what="disk_space_low", free_bytes=free, needed_bytes=needed, reason=reason)

    def failed(self, lamp: int, shots: int, reason: str, reshoot: bool = True):
        """A stored frame that did not verify: shot again in the next pass, or the session stops (at once when
        another shot under the same settings would fail the same way: each flash is light on the object)."""
        self.out.note("frame_failed", lamp=lamp, shots=shots, reason=reason)
        if not reshoot:
            self.trust.stop(f"{reason}, then `dome resume` (not shot again: the same "
                                                      "settings would give the same picture)")
        elif shots < self.policy.max_shots_per_lamp:
            self.out.emit("retry", lamp=lamp, reason=reason)
        else:
            times = {2: "twice", 3: "three times"}.get(shots, f"{shots} times")
            self.trust.stop(f"{reason} ({times})")
