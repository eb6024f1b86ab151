"""Capture sequences on the dome controller: load, start, pace and collect per-frame results over a Link."""
from __future__ import annotations

import itertools
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable

from .protocol import ControllerError, Link, LinkError
from .protocol.digest import sequence_digest
from .protocol.messages import ENUMS, TABLE, flag_names

FRAME_STATUS = {v: k for k, v in ENUMS["frame_status"].items()}
STATE = {v: k for k, v in ENUMS["state"].items()}
ALARM = {v: k for k, v in ENUMS["alarm"].items()}
MODLIGHT_CAUSE = {v: k for k, v in ENUMS["modlight_cause"].items()}
NO_LAMP = TABLE["protocol"]["no_lamp"]      # an ambient frame's lamp: no lamp fires (SEQ_AMBIENT)
SEQ_LAMPS_MAX = next(f["repeat"] for m in TABLE["messages"] if m["name"] == "SEQ_LAMPS" for f in m["fields"]
                     if f.get("group") == "lamp")  # frames one SEQ_LAMPS loads at most


@dataclass
class FramePlan:
    """One frame of a sequence: which lamp, and the limits for it."""

    lamp: int
    pulse_us: int = 500
    xsync_timeout_ms: int = 2000
    confirm_us: int = 5000

    @classmethod
    def ambient(cls, xsync_timeout_ms: int = 2000, confirm_us: int = 5000) -> "FramePlan":
        """A frame exposed with no lamp fired: the room's light (SEQ_AMBIENT; confirm_us: its dark window)."""
        return cls(lamp=NO_LAMP, pulse_us=0, xsync_timeout_ms=xsync_timeout_ms, confirm_us=confirm_us)

    @property
    def is_ambient(self) -> bool:
        return self.lamp == NO_LAMP

    def as_tuple(self) -> tuple[int, int, int, int]:
        """(lamp, pulse_us, xsync_timeout_ms, confirm_us): a frame as SEQ_FRAME carries it (an ambient frame as
        the controller holds it), without its index."""
        return self.lamp, self.pulse_us, self.xsync_timeout_ms, self.confirm_us


@dataclass(frozen=True)
class ModlightState:
    """The modelling light as the controller reports it: level (%, 0 = off), seconds until its automatic off, and
    what last set it (HOST) or turned it off (TIMEOUT, SEQUENCE, TEST_FIRE, INTERLOCK, ALARM)."""

    level: int
    remaining_s: int
    cause: str

    @classmethod
    def from_reply(cls, f: dict) -> "ModlightState":
        return cls(f["level"], f["remaining_s"], MODLIGHT_CAUSE.get(f["cause"], str(f["cause"])))


@dataclass
class FrameResult:
    frame: int
    lamp: int
    status: str
    attempt: int
    t_release: int
    t_xsync: int
    t_fire: int
    t_confirm: int
    pulse_us: int
    xsync_count: int

    @property
    def ok(self) -> bool:
        return self.status == "OK"


@dataclass
class SequenceOutcome:
    state: str
    alarm: str
    frames: list[FrameResult] = field(default_factory=list)


class SequenceError(LinkError):
    pass


class ControllerReset(SequenceError):
    """The controller restarted during a sequence (its BOOT event arrived): the sequence is gone.

    `frames` holds the frames reported before the reset; `reset_cause` the cause names (e.g. ["BROWN_OUT"])."""

    def __init__(self, seq_id: int, reset_cause: list[str], frames: list):
        self.seq_id, self.reset_cause, self.frames = seq_id, reset_cause, frames
        super().__init__(f"the controller restarted ({', '.join(reset_cause) or 'unknown cause'}) during sequence "
                         f"{seq_id} after {len(frames)} reported frames: check its power supply, then resume")


# Sequence ids come from one counter per process: the controller runs a SEQ_START naming the sequence that has just
# finished never again (PROTOCOL.md section 4), so two Controller objects made in the same second (a session, then
# its resume) must not hand out the same id. Seeded from the clock so a restarted daemon is unlikely to repeat one.
_SEQUENCE_IDS = itertools.count(int(time.time() * 10) % 60000)
_SEQUENCE_IDS_LOCK = threading.Lock()


class Controller:
    """High-level use of one controller. `link` must be open (Link.open() done)."""

    def __init__(self, link: Link):
        self.link = link
        self._pacing: dict[int, str] = {}
        self._seq_lamps = True  # until the firmware says it does not know SEQ_LAMPS

    def new_sequence_id(self) -> int:
        with _SEQUENCE_IDS_LOCK:
            return next(_SEQUENCE_IDS) % 65535 + 1

    def load(self, plan: list[FramePlan], *, trigger: str = "CONTROLLER", pacing: str = "HOST_ACK",
             focus_lead_ms: int = 0, release_ms: int = 50, interval_ms: int = 0, verify: bool = True) -> int:
        """Send a sequence; with verify, check what the controller holds against it (its digest: one round trip; a
        frame-by-frame read-back when the digests differ, to name the frame, or when the firmware has no digest).
        Returns its id for start()."""
        if not plan:
            raise ValueError("a sequence needs at least one frame")
        seq_id = self.new_sequence_id()
        self._pacing[seq_id] = pacing
        config = dict(trigger=trigger, pacing=pacing, focus_lead_ms=focus_lead_ms, release_ms=release_ms,
                      interval_ms=interval_ms)
        self.link.call("SEQ_CONFIG", seq_id=seq_id, frame_count=len(plan), **config)
        self._load_frames(plan)
        if verify:
            self.verify(seq_id, plan, **config)
        return seq_id

    def _load_frames(self, plan: list[FramePlan]):
        """Every frame of the plan: runs of frames with the same limits as SEQ_LAMPS (up to 40 frames a round trip;
        a session's 68 took 130 ms one SEQ_FRAME at a time), the rest one by one; a firmware without SEQ_LAMPS
        is loaded frame by frame."""
        per_message = SEQ_LAMPS_MAX if self._seq_lamps else 1
        i = 0
        while i < len(plan):
            if plan[i].is_ambient:
                self.link.call("SEQ_AMBIENT", index=i, xsync_timeout_ms=plan[i].xsync_timeout_ms,
                               confirm_us=plan[i].confirm_us)
                i += 1
                continue
            limits = plan[i].as_tuple()[1:]
            n = 1
            while (n < per_message and i + n < len(plan) and not plan[i + n].is_ambient
                   and plan[i + n].as_tuple()[1:] == limits):
                n += 1
            if n > 1:
                lamps = {f"lamp_{k}": plan[i + k].lamp if k < n else 0 for k in range(SEQ_LAMPS_MAX)}
                try:
                    self.link.call("SEQ_LAMPS", index=i, count=n, pulse_us=limits[0], xsync_timeout_ms=limits[1],
                                   confirm_us=limits[2], **lamps)
                except ControllerError as exc:
                    if exc.code != "UNKNOWN_MSG":
                        raise
                    self._seq_lamps, per_message = False, 1  # firmware older than SEQ_LAMPS
                    continue
                i += n
                continue
            f = plan[i]
            self.link.call("SEQ_FRAME", index=i, lamp=f.lamp, pulse_us=f.pulse_us,
                           xsync_timeout_ms=f.xsync_timeout_ms, confirm_us=f.confirm_us)
            i += 1

    def verify(self, seq_id: int, plan: list[FramePlan], **config):
        """Check that the controller holds this sequence, configured as config (SEQ_CONFIG's trigger, pacing,
        focus_lead_ms, release_ms, interval_ms): its digest (one round trip), and when that differs, or the
        firmware has none, every frame read back. Raises SequenceError naming what differs."""
        want = sequence_digest(seq_id=seq_id, frames=[f.as_tuple() for f in plan], **config)
        try:
            back = self.link.call("GET_SEQ_DIGEST")
        except ControllerError as exc:
            if exc.code != "UNKNOWN_MSG":
                raise
            self._read_back(plan)              # firmware older than the digest: frame by frame
            return
        if (back["seq_id"], back["frame_count"], back["crc"]) != (seq_id, len(plan), want):
            self._read_back(plan)
            raise SequenceError(f"the controller holds sequence {back['seq_id']} of {back['frame_count']} frames "
                                f"configured otherwise than sent (digest {back['crc']:04X}, expected {want:04X}): "
                                "load it again")

    def _read_back(self, plan: list[FramePlan]):
        """Every frame read back and compared; raises SequenceError naming the first that differs."""
        for i, f in enumerate(plan):
            back = self.link.call("GET_FRAME", index=i)
            held = (back["lamp"], back["pulse_us"], back["xsync_timeout_ms"], back["confirm_us"])
            if held != f.as_tuple():
                raise SequenceError(f"controller holds lamp {held[0]} (pulse {held[1]} us, X-sync timeout {held[2]} "
                                    f"ms, confirm {held[3]} us) for frame {i}, not lamp {f.lamp} (pulse {f.pulse_us} "
                                    f"us, {f.xsync_timeout_ms} ms, {f.confirm_us} us)")

    def run(self, seq_id: int, *, on_frame: Callable[[FrameResult], str] | None = None,
            on_armed: Callable[[dict], None] | None = None, after_next: Callable[[FrameResult], None] | None = None,
            timeout_s: float = 60.0) -> SequenceOutcome:
        """Start seq_id and see it through.

        on_frame(result) is called for every reported frame and returns "advance", "repeat" or "abort" (host-ack
        pacing: it is where the caller waits for the image). after_next(result) is called once the controller has
        been told (NEXT answered, or at once with free-running pacing), whatever on_frame returned, unless it
        aborted: the caller's slower work on the frame (download, store) then overlaps the next frame's release,
        shutter lag and exposure instead of delaying them. on_armed(fields) is called in host-trigger mode when the
        lamp is ready and the camera should be fired.
        """
        boot_id = self.link.boot_id
        self.link.call("SEQ_START", seq_id=seq_id)
        out = SequenceOutcome(state="RUNNING", alarm="NONE")
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            ev = self.link.next_event(timeout=0.2)
            if ev is None:
                if self.link.closed and self.link.lost:
                    raise self.link.port_lost(f"sequence {seq_id}")
                continue
            deadline = time.monotonic() + timeout_s  # progress: the timeout is for silence
            f = ev.fields
            if ev.name == "BOOT" and f["boot_id"] != boot_id:
                causes = flag_names("reset_cause", f["reset_cause"])
                raise ControllerReset(seq_id, causes, out.frames)
            if ev.name == "ARMED" and f["seq_id"] == seq_id and on_armed:
                on_armed(f)
            elif ev.name == "FRAME" and f["seq_id"] == seq_id:
                r = FrameResult(f["frame"], f["lamp"], FRAME_STATUS.get(f["status"], str(f["status"])),
                                f["attempt"], f["t_release"], f["t_xsync"], f["t_fire"], f["t_confirm"],
                                f["pulse_us"], f["xsync_count"])
                out.frames.append(r)
                action = on_frame(r) if on_frame else "advance"
                if r.status in ("ABORTED", "INTERLOCK", "HOST_TIMEOUT"):
                    continue
                if action == "abort":
                    self.link.call("ABORT")  # its STATE event ends the loop
                    continue
                if self._pacing.get(seq_id, "HOST_ACK") == "HOST_ACK":
                    try:
                        self.link.call("NEXT", frame=r.frame, action="REPEAT" if action == "repeat" else "ADVANCE")
                    except ControllerError as exc:
                        if exc.code not in ("ALARM_ACTIVE", "BAD_STATE"):
                            raise
                        # the sequence ended meanwhile (alarm, abort); its STATE event says how
                if after_next:
                    after_next(r)
            elif ev.name == "STATE" and f["seq_id"] == seq_id and f["state"] != ENUMS["state"]["RUNNING"]:
                out.state, out.alarm = STATE[f["state"]], ALARM.get(f["alarm"], str(f["alarm"]))
                return out
        raise SequenceError(f"no word from the controller for {timeout_s:.0f} s during sequence {seq_id}")

    def modlight(self, level: int) -> ModlightState:
        """Set the modelling light to level % (0 = off); ControllerError (BAD_STATE, ALARM_ACTIVE, INTERLOCK_OPEN)
        when the firmware refuses it."""
        return ModlightState.from_reply(self.link.call("MODLIGHT", level=level))

    def modlight_state(self) -> ModlightState:
        return ModlightState.from_reply(self.link.call("GET_MODLIGHT"))

    def plan(self, lamps: Iterable[int], **limits) -> list[FramePlan]:
        return [FramePlan(lamp=k, **limits) for k in lamps]
