"""A session's ambient frames ([capture] ambient_frames): the camera exposed with no lamp fired, first thing in the
session and last, so the room's light that reaches the object through the skirt is known and subtracted from
every frame (stack.json: each frame's weights of the two, by its time); too much of it is warned of."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import stack as st
from ..controller import FramePlan, FrameResult
from ..session import Session
from .outbox import Outbox
from .policy import CapturePolicy


@dataclass
class AmbientShot:
    """An ambient frame stored, for the verify thread."""
    result: FrameResult
    which: str                # "start" or "end"
    file: str                 # original/ambient-<which>.<ext>
    wall_s: float
    timestamps_us: dict


@dataclass
class CheckedAmbient:
    """An ambient frame decoded (image), or why it could not be (failure)."""
    shot: AmbientShot
    image: np.ndarray | None = None
    failure: str = ""


class Ambient:
    def __init__(self, session: Session, policy: CapturePolicy, out: Outbox):
        self.session, self.policy, self.out = session, policy, out
        self.tried: set[str] = set()     # "start", "end": shot (or tried) in this run, once each

    def due(self, which: str) -> bool:
        """Whether the session still needs its `which` ambient frame in this run; "end" only once nothing else is
        left to shoot (the caller's to know)."""
        return self.policy.ambient_frames and which not in self.session.ambient and which not in self.tried

    def unsupported(self):
        """The controller's firmware has no ambient frames (SEQ_AMBIENT is unknown to it): none are shot."""
        self.tried |= {"start", "end"}
        self.out.note("ambient_unsupported")
        self.out.emit("warning", what="ambient_unsupported", reason=(
            "the controller's firmware has no ambient frames (SEQ_AMBIENT): the room's light is neither measured "
            "nor subtracted — update the firmware (make firmware, then flash it)"))

    def plan(self, which: str) -> FramePlan:
        self.tried.add(which)
        return FramePlan.ambient(self.policy.xsync_timeout_ms, self.policy.confirm_us)

    def check(self, shot: AmbientShot) -> CheckedAmbient:
        """Verify thread: decode the frame."""
        try:
            return CheckedAmbient(shot, st.read_image(self.session.root / shot.file))
        except st.StackError as exc:
            return CheckedAmbient(shot, failure=f"the {shot.which} ambient frame could not be decoded ({exc})")

    def record(self, got: CheckedAmbient):
        """Record thread: its linear copy and journal line, and the event with its level."""
        shot = got.shot
        if got.failure:
            self.out.note("ambient_failed", which=shot.which, reason=got.failure)
            self.out.emit("warning", what="ambient_failed", reason=got.failure + ": the room's light is taken "
                          "from the other ambient frame, or not subtracted")
            return
        rec = self.session.add_ambient(which=shot.which, stored=shot.file, linear=got.image, wall_s=shot.wall_s,
                                       timestamps_us=shot.timestamps_us)
        self.out.emit("ambient_measured", which=shot.which, mean=rec.mean)

    def finish(self) -> float | None:
        """The session's end: the room's light over a lamp's, kept in session.json (`ambient_share`) and warned of
        when over [capture] ambient_limit. Returns it (None: no ambient frame)."""
        s = self.session
        share = s.ambient_share()
        if share is None:
            return None
        s.manifest["ambient_share"] = round(share, 6)
        s.save_manifest()
        if share > self.policy.ambient_limit:
            self.out.emit("warning", what="ambient_light", reason=(
                f"room light reaches the object: {100 * share:.1f} % of a lamp's light (limit "
                f"{100 * self.policy.ambient_limit:g} %) — close the dome's skirt or dim the room; it is subtracted "
                "from every frame, but it adds its noise and changes as the room does"))
        return share
