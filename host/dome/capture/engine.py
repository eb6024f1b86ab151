"""Run one capture session: the controller fires each lamp, the camera delivers, every frame is stored and
verified as it arrives, failed frames are re-shot (bounded), and the session ends done or with a plain reason.

Check shots: every `check_shot_every` frames and at the end of each sequence (and alone, before anything else, on
a resume), the session's first lamp is fired again and compared with its frame (checkshot.check_repeat). A camera
found to have moved stops the session: the frames shot since the last good check shot are marked failed (they may
be out of register), and `dome resume` begins with a check shot, so a camera not put back is caught before anything
is shot. A frame lit exactly as the one before it (verify: same_as) means the camera's files have fallen out of
step with the lamps: the session stops too. With check_shot_every 0 a check shot is fired only at the end, and
only when no other lamp confirmed a frame's reading (verify.py: defer_unconfirmed).

The hot path per frame is short: as soon as the camera announces the frame's file the controller is told NEXT;
the file is then downloaded, and stored (temp, fsync, rename) and journalled in a store thread, while the next frame
is released and exposed (a busy disk's fsync does not hold the next NEXT back). Decoding and verification ("verify"),
then the linear 16-bit copy and the frame's record ("record", beside the next frame's decoding), run meanwhile in
threads of their own (pipeline.py); a frame that fails verification, or whose file is
lost before it is stored, is shot again in the next pass over the remaining lamps.

Used by the daemon (in its worker thread) and by tests; it only needs an open protocol Link, a Camera and a
Session, so it runs the same against the simulated dome and a real one.
"""
from __future__ import annotations

import dataclasses
import threading
import time
from typing import Callable

from .. import stack as st
from ..blas import one_blas_thread
from ..camera import Camera, CameraError, CameraUnplugged
from ..controller import NO_LAMP, Controller, ControllerReset, FrameResult
from ..protocol import ControllerError, LinkError, PortLost
from ..session import Session, lamp_ranges
from ..verify import Verifier
from . import plan
from .ambient import Ambient, AmbientShot, CheckedAmbient
from .brackets import BracketShot, Brackets, CheckedBracket
from .camera_watch import CameraWatch
from .items import CheckedFrame, CheckShot, Downloaded, Pending, StoredFrame, StoredName
from .outbox import Outbox
from .pipeline import Stage
from .policy import STATUS_ADVICE, CapturePolicy
from .recorder import Recorder
from .trust import Trust

STOPPED = "stopped"     # what run() returns when request_stop() ended it: no session state, the session is resumable


class CaptureEngine:
    def __init__(self, link, camera: Camera, session: Session, policy: CapturePolicy | None = None,
                 on_event: Callable[[dict], None] | None = None, reconnect: Callable[[], object] | None = None):
        """reconnect(): opens the controller again after its port went away and returns the new Link (raises
        LinkError when it does not come back); without it a lost port stops the session."""
        self.link, self.camera, self.session = link, camera, session
        self.reconnect = reconnect
        self.policy = policy or CapturePolicy()
        self.controller = Controller(link)
        self.trust = Trust()
        self.out = Outbox(session, on_event or (lambda e: None), self.trust)
        # A copy: the verifier learns the frame size from the session's first frame; the next session (another
        # camera mode, another object) starts afresh.
        # With check shots a per-frame reading under the knock limit is left to the next one (verify.py); without,
        # only one that no other lamp can confirm, and a check shot is fired for it at the end (trust.owed).
        self.verifier = Verifier(config=dataclasses.replace(
            self.policy.verify, defer_to_check_shots=self.policy.check_shot_every > 0, defer_unconfirmed=True))
        self._abort_requested = False
        self._stop_requested = False
        self.recorder = Recorder(session, self.verifier, self.policy, self.trust, self.out)
        self.watch = CameraWatch(camera, self.policy, self.out)
        self.brackets = Brackets(session, self.policy, self.out)
        self.ambient = Ambient(session, self.policy, self.out)
        self._exports: bool | OSError | None = None  # what _write_exports_if_complete() gave the worker, once not None
        # The threads after the camera (pipeline.py): "store" writes a downloaded file and journals it (on a busy
        # disk up to 100 ms: in the link's thread it held the next frame's NEXT back by as long); "verify" decodes
        # and checks it; "record" writes its linear copy, journals it and acts on the verdict, so the next frame is
        # decoded while this one is written. The verdicts keep their order: everything that reads or changes the
        # session's records is in "record". One checked frame at most waits for it (a 24 MP frame decoded is
        # 0.29 GB).
        self._frames_queued = 0              # frames handed to the worker and not yet recorded (not check shots)
        self._frames_done = threading.Condition()
        self._record = Stage("record", self._record_item, maxsize=1)
        self._verify = Stage("verify", self._verify_item)
        self._store = Stage("store", self._store_item)
        # Per frame, monotonic seconds: frame event in, camera file announced, decision made (NEXT), frame stored.
        self.timings: list[dict] = []
        self._kinds: list[str] = []          # per frame of the running sequence: "frame" or "check"
        self._stray_possible = False         # a camera file timed out: it may still arrive, late
        self._refire_ms: int | None = None   # the controller's MIN_REFIRE_MS, read when check shots need it
        self._pending: Pending | None = None  # a file in, to download and store once the controller goes on

    def request_abort(self):
        self._abort_requested = True

    def request_stop(self):
        """Stop at the next frame, the session left to be resumed (the daemon is stopping): the frames in are
        kept, the one in flight is shot again by the resume, and run() returns STOPPED."""
        self._stop_requested = True

    # ------------------------------------------------------------------ events
    def run(self) -> str:
        # BLAS on one thread for the run: the worker's two threads check frames and check shots at the same time
        # (blas.one_blas_thread says why this is held here, and not check by check).
        with one_blas_thread(), self.session.claimed():   # (SessionBusy when another process owns it)
            return self._run()

    def _run(self) -> str:
        s = self.session
        # A file from an exposure before this run may still be queued: taken for this run's first, it would put
        # every file one lamp out. It is taken off before anything is shot, once the camera has been quiet for
        # 50 ms: later, the first frame's own file may already be queued. (A run that stops early waits for its own
        # late files: see below.)
        self.watch.drain_stray_files(quiet_s=0.05)
        self._seed_verifier()
        # The state's journal line and manifest (three fsyncs, 3-5 ms, more on a busy disk) are written while the
        # sequence loads over the link.
        self.out.beside(lambda: s.set_state("capturing"))
        self.out.emit("state", state="capturing")
        resets = 0
        # A resume checks the register before it shoots anything: a camera not put back would spoil every frame.
        # So does one whose frames since the last good check shot were never checked (its daemon was killed before
        # the sequence's last check shot): the check shot vouches for them (_seed_verifier puts them in its covers).
        check = self._check_lamp()
        confirm_first = (check is not None and check in s.frames and s.frames[check].ok
                         and bool(s.remaining() or self.trust.since_check))
        # Once every frame is in (and its check shots), the clipped ones are bracketed ([capture] hdr); the last
        # shot is the ambient frame of the session's end.
        while ((s.remaining() or self.trust.owed or confirm_first or self.brackets.due() or self._ambient_end_due())
               and self.trust.stop_reason is None and not self._abort_requested and not self._stop_requested):
            for stage in (self._store, self._verify, self._record):   # the last pass's check shot may still be
                stage.join()                                            # compared: its verdict before shooting more
            if self.trust.stop_reason is not None:
                break
            # Without periodic check shots, a frame whose reading no other lamp could confirm (verify.py:
            # defer_unconfirmed) is settled by one check shot once every frame is in: a camera that moved is
            # still moved then.
            owed = list(self.trust.owed) if not s.remaining() else []
            lamps = [] if confirm_first or owed else s.remaining()
            brackets = [] if confirm_first or owed or lamps else self.brackets.due()
            if owed:
                self.out.note("check_shot_owed", frames=owed)
            try:
                if not (confirm_first or owed or lamps or brackets):
                    self._run_ambient_end()
                    continue
                self._run_sequence(brackets or lamps, check_only=bool(owed), brackets=bool(brackets))
                confirm_first = False
                if owed:
                    self.trust.owed = []
            except PortLost as exc:
                resets += 1
                self.out.note("controller_lost", reason=str(exc))
                self.out.emit("fault", what="controller_lost", reason=str(exc))
                if self.reconnect is None or resets > self.policy.max_controller_resets:
                    self.trust.stop(f"{exc}; then `dome resume {s.id}`")
                    break
                try:
                    self.link = self.reconnect()
                except LinkError as again:
                    self.trust.stop(f"{again}: plug the controller in, then `dome resume {s.id}`")
                    break
                self.controller = Controller(self.link)
                self.out.note("controller_reconnected", port=str(getattr(self.link.port, "port", "")),
                          boot_id=self.link.boot_id)
                self.out.emit("controller_reconnected", boot_id=self.link.boot_id)
            except ControllerReset as exc:
                resets += 1
                self.out.note("controller_reset", cause=exc.reset_cause, frames=len(exc.frames))
                self.out.emit("fault", what="controller_reset", cause=exc.reset_cause)
                if resets > self.policy.max_controller_resets:
                    self.trust.stop(f"the controller restarted {resets} times ({', '.join(exc.reset_cause)}): "
                                    "check its power supply, then `dome resume`")
                    break
                self.link.identify()  # re-sync, then shoot what is left
        return self._finish()

    def _finish(self) -> str:
        """The run is over: the threads drained, the exports kept only for a session that is done, the end state
        recorded with its reason."""
        s = self.session
        self.out.writes_done()
        for stage in (self._store, self._verify, self._record):
            stage.stop()
        self.brackets.finish()
        if self._stop_requested and not self._abort_requested:
            self.watch.drain_stray_files()  # (the frame in flight may still deliver its file)
            return STOPPED
        if not (self._abort_requested or self.trust.stop_reason):
            self.ambient.finish()
        exports = self._exports if self._exports is not None else self._write_exports_if_complete()
        if exports is True and (self._abort_requested or self.trust.stop_reason):
            s.remove_exports()    # the last check shot failed: the session is not done
        if self._abort_requested or self.trust.stop_reason:
            self.watch.drain_stray_files()  # the frame in flight when it stopped may still deliver its file
        if self._abort_requested:
            s.set_state("aborted", "aborted by request")
            self.out.emit("state", state="aborted")
            return s.state
        if self.trust.stop_reason:
            s.set_state("needs_attention", self.trust.stop_reason)
            self.out.emit("state", state="needs_attention", reason=self.trust.stop_reason)
            return s.state
        if exports is not True:
            reason = (self.out.disk_reason("write the session's exports", exports) if exports is not None else
                      f"lamps {lamp_ranges(s.remaining())} are still to be shot: `dome resume {s.id}`")
            s.set_state("needs_attention", reason)
            self.out.emit("state", state="needs_attention", reason=reason)
            return s.state
        self._tell_clipped()
        s.set_state("done")
        self.out.emit("state", state="done")
        return s.state

    def _tell_clipped(self):
        """The frames kept although clipped, in session.json (`clipped_frames`) and a warning with the remedy."""
        s = self.session
        clipped = s.clipped_frames()
        if not clipped:
            return
        s.manifest["clipped_frames"] = clipped
        s.save_manifest()
        lamps = [c["lamp"] for c in clipped]
        worst = max(clipped, key=lambda c: c["share"])
        limit = self.policy.verify.saturated_max
        which = (f"lamp {lamps[0]} clips {100 * worst['share']:.1f} % of its pixels (over {100 * limit:g} %)"
                 if len(lamps) == 1 else
                 f"{len(lamps)} frames clip more than {100 * limit:g} % of their pixels (lamps {lamp_ranges(lamps)}; "
                 f"lamp {worst['lamp']} most, {100 * worst['share']:.1f} %)")
        self.out.emit("warning", what="frames_clipped", lamps=lamps, reason=(
            f"{which}: kept, and the fit leaves the clipped samples out, so those highlights are fitted from their "
            "flanks. To measure them, " + ('set [capture] hdr = "auto" (brackets each clipped frame at a shorter '
                                           'pulse) or ' if self.policy.hdr == "off" else "")
            + "lower the exposure (`dome exposure-check` says by how much) and capture again"))

    def _write_exports_if_complete(self) -> bool | OSError | None:
        """Every frame shot and verified: the state "verifying" and the exports are written. True once written,
        the OSError that stopped them, None when the session is not complete.

        The worker calls this as soon as it has recorded the session's last frame (_record_item), which is while
        the camera exposes and delivers the last check shot: their 10-20 ms of disk were otherwise one of the
        costs after the last exposure, with the check shot's comparison. A check shot that then fails takes the
        exports away again (run())."""
        s = self.session
        if (self._abort_requested or self._stop_requested or self.trust.stop_reason or s.remaining() or self.brackets.due()
                or self._ambient_end_due()):
            return None
        s.set_state("verifying")
        self.out.emit("state", state="verifying")
        try:
            s.write_exports()
        except OSError as exc:
            return exc
        return True

    def _frames_verified(self):
        """Wait until the worker has verified and recorded every frame handed to it (a check shot after them may
        still be compared)."""
        with self._frames_done:
            self._frames_done.wait_for(lambda: self._frames_queued == 0)

    def _seed_verifier(self):
        """On resume, the frames already verified are the registration references again. Without periodic check
        shots they are also the frames shot since the last (trust.since_check), and those whose reading was left to a
        check shot are still owed one (trust.owed)."""
        for k in self.session.manifest["lamps"]:
            rec = self.session.frames.get(k)
            if rec and rec.ok:
                self.verifier.check(k, self.session.light_direction(k), st.read_image(self.session.root / rec.linear))
                if self.policy.check_shot_every <= 0:
                    self.trust.since_check.append(k)
                    if rec.verification.get("deferred"):
                        self.trust.owed.append(k)
        if self.policy.check_shot_every > 0:   # verified since the last good check shot, which a resume's vouches for
            self.trust.since_check = [k for k in self.session.unchecked if k in self.session.frames]

    def _check_lamp(self, owed: bool = False) -> int | None:
        return plan.check_lamp(self.session.manifest["lamps"], self.policy.check_shot_every, owed)

    def _shot_list(self, lamps: list[int], check_only: bool = False) -> plan.ShotList:
        """The sequence to run (plan.shot_list); check_only: a check shot alone, one owed with periodic check shots
        off."""
        if check_only:
            return plan.ShotList([self._check_lamp(owed=True)], ["check"])
        return plan.shot_list(lamps, self._check_lamp(), self.policy.check_shot_every, self._check_spacing())

    def _check_spacing(self) -> int:
        """Frames between check shots for the check lamp to recover: 0 when the camera's cycle is not known."""
        if not self.policy.camera_cycle_s:
            return 0
        if self._refire_ms is None:
            try:
                self._refire_ms = int(self.link.call("GET_SETTING", key="MIN_REFIRE_MS")["value"])
            except LinkError:
                return 0     # (the controller waits, as it always does: only the speed is lost)
        return plan.check_spacing(self._refire_ms, self.policy.camera_cycle_s)

    def _ambient_end_due(self) -> bool:
        s = self.session
        return not (s.remaining() or self.trust.owed or self.brackets.due()) and self.ambient.due("end")

    def _run_ambient_end(self):
        """The session's last shot: its ambient frame, a sequence of its own."""
        self._kinds, self._ambient_which = ["ambient"], {0: "end"}
        self._shoot([NO_LAMP], [self.ambient.plan("end")], [])

    def _run_sequence(self, lamps: list[int], check_only: bool = False, brackets: bool = False):
        """Shoot `lamps` (with their check shots); brackets: the lamps' brackets, at their shorter pulses. A
        session's first sequence begins with its start's ambient frame."""
        p = self.policy
        if self._stray_possible:  # a file that timed out may arrive now, before this sequence's first
            self._stray_possible = False
            self.watch.drain_stray_files()
        if brackets:
            plan = self.brackets.plan(lamps)
            shots, self._kinds = [f.lamp for f in plan], ["bracket"] * len(plan)
        else:
            planned = self._shot_list(lamps, check_only)
            shots, self._kinds = planned.lamps, planned.kinds
            plan = self.controller.plan(shots, pulse_us=p.pulse_us, xsync_timeout_ms=p.xsync_timeout_ms,
                                        confirm_us=p.confirm_us)
        self._ambient_which = {}
        if not brackets and self.ambient.due("start"):
            shots, self._kinds, plan = [NO_LAMP] + shots, ["ambient"] + self._kinds, [self.ambient.plan("start")] + plan
            self._ambient_which = {0: "start"}
        self._shoot(shots, plan, lamps)

    def _shoot(self, shots: list[int], plan: list, lamps: list[int]):
        """Load and run one sequence (self._kinds says what each shot is), then wait for its frames' verdicts."""
        p = self.policy
        try:
            seq = self.controller.load(plan, trigger=p.trigger, release_ms=p.release_ms)
        except ControllerError as exc:
            if exc.code != "UNKNOWN_MSG" or "ambient" not in self._kinds:
                raise
            self.ambient.unsupported()       # a firmware from before SEQ_AMBIENT: the sequence without them
            keep = [i for i, kind in enumerate(self._kinds) if kind != "ambient"]
            if not keep:
                return
            shots, plan, self._kinds = [shots[i] for i in keep], [plan[i] for i in keep], [self._kinds[i] for i in keep]
            self._ambient_which = {}
            seq = self.controller.load(plan, trigger=p.trigger, release_ms=p.release_ms)
        # Journalled beside the start and the first exposure (a busy disk's fsync took up to 20 ms before the
        # start): its first frame's file is stored only after it (_store_one).
        self.out.beside(lambda: self.out.journal("sequence", seq_id=seq, lamps=lamps, shots=shots))
        try:
            out = self.controller.run(seq, on_frame=self._on_frame, after_next=self._store_pending,
                                      on_armed=(lambda f: self.camera.trigger()) if p.trigger == "HOST" else None,
                                      timeout_s=max(30.0, p.camera_timeout_s * 2))
        finally:
            self._store_pending()  # a file that came in just before the sequence ended (or failed) is kept
        self._frames_verified()  # every stored frame verified before deciding what is left
        if out.state == "ALARM" and self.trust.stop_reason is None:
            self.trust.stop({"INTERLOCK": "the dome was opened during the capture: close it, then `dome resume`",
                             "HOST_TIMEOUT": "the controller lost contact with this computer: `dome resume`",
                             }.get(out.alarm, f"the controller raised alarm {out.alarm}"))
            self.link.call("CLEAR_ALARM") if out.alarm != "INTERLOCK" else None

    def _on_frame(self, r: FrameResult) -> str:
        s, p = self.session, self.policy
        t_event, wall_s = time.monotonic(), time.time()
        if self._abort_requested or self._stop_requested or self.trust.stop_reason:
            return "abort"
        if r.frame < len(self._kinds) and self._kinds[r.frame] == "check":
            return self._on_check_shot(r)
        if r.frame < len(self._kinds) and self._kinds[r.frame] == "bracket":
            return self._on_bracket(r)
        if r.frame < len(self._kinds) and self._kinds[r.frame] == "ambient":
            return self._on_ambient(r)
        shots = s.attempts.get(r.lamp, 0) + 1
        s.attempts[r.lamp] = shots
        self.out.emit("frame_captured", lamp=r.lamp, frame=r.frame, status=r.status, attempt=r.attempt)
        if r.status != "OK":
            self.watch.drain_stray_files()
            return self._retry_or_stop(r.lamp, shots, f"lamp {r.lamp} {STATUS_ADVICE.get(r.status, r.status)}")
        try:
            ev = self.watch.wait_file()
        except CameraError as exc:      # unplugged, or on the bus but not answering (wedged)
            if not self.watch.wait_replug(exc):
                how = "was disconnected" if isinstance(exc, CameraUnplugged) else "stopped answering"
                self.trust.stop(f"the camera {how} at lamp {r.lamp} and did not come back: reconnect it, then "
                                "`dome resume`")
                return "abort"
            return "repeat"  # the file was lost with the camera: shoot the frame again
        t_file = time.monotonic()
        if ev is None:
            # Its file may still come, late: taken for the next frame's it would put every file one lamp out.
            self.watch.drain_stray_files()
            self._stray_possible = True
            return self._retry_or_stop(r.lamp, shots, f"lamp {r.lamp}: the camera delivered no image within "
                                                      f"{p.camera_timeout_s:.0f} s — check its card and USB cable")
        # The camera has its file: the controller goes on at once, and the file is downloaded and stored while
        # the next frame is released and exposed (_store_pending, after NEXT). A frame counts as taken only once
        # it is stored and journalled: one lost before that (a killed daemon, a camera gone mid-download) is
        # simply still missing, and shot again.
        self._pending = Pending("frame", r, ev.folder, ev.name, shots=shots, wall_s=wall_s)
        self.timings.append({"lamp": r.lamp, "event": t_event, "file": t_file, "decided": time.monotonic()})
        return "advance"

    def _store_pending(self, _reported: FrameResult | None = None):
        """Download the frame (or check shot) whose file came in, and hand it to the store thread (_store_one),
        which stores it and then has the worker decode and verify it. (Controller.run's after_next passes the frame
        reported; the pending record already holds it.) The download stays in this thread: a camera is not to be
        called from two threads at once, and this one waits for its events."""
        p = self._pending
        if p is None:
            return
        self._pending = None
        try:
            data = self.camera.download(p.folder, p.name)
        except CameraError as exc:
            # The frame is shot again in the next pass (bounded). A camera that has gone away altogether is
            # found by the next frame's wait for its file, which waits for it to come back.
            r = p.result
            self.out.note("download_failed", lamp=r.lamp, file=f"{p.folder}/{p.name}", reason=str(exc))
            self.out.emit("fault", what="download_failed", lamp=r.lamp, reason=str(exc))
            if p.kind == "frame":
                self.recorder.failed(r.lamp, p.shots, f"lamp {r.lamp}: its file could not be downloaded from the camera "
                                              f"({exc}) — check its USB cable")
            return
        if p.kind in ("frame", "bracket", "ambient"):
            with self._frames_done:     # (counted from here: _frames_verified waits for the store too)
                self._frames_queued += 1
        self._store.put(Downloaded(p, data))

    def _store_item(self, item: Downloaded):
        try:
            self._store_one(item)
        except Exception as exc:  # a bug here must not hang the session
            self.trust.stop(f"storing a frame failed unexpectedly: {exc}")
            if item.pending.kind in ("frame", "bracket", "ambient"):
                self._frame_done()   # (_store_one hands a frame to the worker only as its last step)

    def _frame_done(self):
        """A frame counted for verification (_store_pending) is no longer awaited: verified, or lost on the way."""
        with self._frames_done:
            self._frames_queued -= 1
            self._frames_done.notify_all()

    def _store_one(self, item: Downloaded):
        """Store a downloaded file and journal it (a frame counts as taken only from then on), then queue it for
        the worker. A check shot goes to the worker first, with its bytes: it is compared while it is stored (the
        last one's store was 4-7 ms of the session's end), and recorded once stored (_check_one)."""
        self.out.writes_done()   # (the run's state and its sequence journalled first)
        s, p, r = self.session, item.pending, item.pending.result
        ts = {k: getattr(r, k) for k in ("t_release", "t_xsync", "t_fire", "t_confirm", "pulse_us")}
        if p.wall_s:
            ts["wall_s"] = round(p.wall_s, 3)
        if p.kind == "check":
            stored = StoredName()
            self._verify.put(CheckShot(r, item.data, item.suffix, stored, ts, p.after))
            try:
                stored.name = s.store_check_shot(r.lamp, item.data, item.suffix)
            except OSError as exc:
                self.trust.stop(self.out.disk_reason(f"store lamp {r.lamp}", exc))
            finally:
                stored.set()         # (None: not stored, not to be recorded; any other failure too)
            return
        if p.kind == "ambient":
            try:
                name = s.store_ambient(p.which, item.data, item.suffix)
                self._verify.put(AmbientShot(r, p.which, name, p.wall_s, ts))
            except OSError as exc:
                self.trust.stop(self.out.disk_reason(f"store the {p.which} ambient frame", exc))
                self._frame_done()
            return
        if p.kind == "bracket":
            try:
                self._verify.put(BracketShot(r, s.store_bracket(r.lamp, item.data, item.suffix), ts))
            except OSError as exc:
                self.trust.stop(self.out.disk_reason(f"store lamp {r.lamp}'s bracket", exc))
                self._frame_done()
            return
        try:
            name = s.store_original(r.lamp, item.data, item.suffix)
        except OSError as exc:
            self.trust.stop(self.out.disk_reason(f"store lamp {r.lamp}", exc))
            self._frame_done()
            return
        timing = next((t for t in reversed(self.timings) if t["lamp"] == r.lamp), None)
        if timing is not None:
            timing["stored"] = time.monotonic()
        self._verify.put(StoredFrame(r, p.shots, name, ts))

    def _on_check_shot(self, r: FrameResult) -> str:
        """A check shot: stored and compared in the worker; one that did not fire is only noted (the next tells)."""
        after = sum(1 for kind in self._kinds[:r.frame] if kind == "frame")
        self.out.emit("check_shot_captured", lamp=r.lamp, frame=r.frame, status=r.status)
        if r.status != "OK":
            self.watch.drain_stray_files()
            self.out.note("check_shot_missed", lamp=r.lamp, status=r.status)
            return "advance"
        try:
            ev = self.watch.wait_file()
        except CameraError as exc:
            if not self.watch.wait_replug(exc):
                self.trust.stop(f"the camera stopped answering at a check shot of lamp {r.lamp} and did not come "
                                "back: reconnect it, then `dome resume`")
                return "abort"
            return "repeat"
        if ev is None:
            self.watch.drain_stray_files()
            self._stray_possible = True
            self.out.note("check_shot_missed", lamp=r.lamp, status="NO_FILE")
            return "advance"
        self._pending = Pending("check", r, ev.folder, ev.name, after=after)  # stored after NEXT, as a frame is
        return "advance"

    def _extra_file(self, expected: bool, what: str):
        """A bracket's or ambient frame's file, when one is expected: the camera's event, None when none came (or
        the camera came back without it), "abort" when the camera went and did not come back (the session stops)."""
        if not expected:
            return None
        try:
            return self.watch.wait_file()
        except CameraError as exc:
            if not self.watch.wait_replug(exc):
                self.trust.stop(f"the camera stopped answering at {what} and did not come back: reconnect it, then "
                                "`dome resume`")
                return "abort"
            return None

    def _on_bracket(self, r: FrameResult) -> str:
        """A bracket: stored, merged and compared with its frame in the worker; one that did not fire or whose file
        did not come is only noted (the frame stays as shot)."""
        self.out.emit("bracket_captured", lamp=r.lamp, frame=r.frame, status=r.status,
                      pulse_us=self.brackets.pulses.get(r.frame))
        ev = self._extra_file(r.status == "OK", f"lamp {r.lamp}'s bracket")
        if ev == "abort":
            return "abort"
        if ev is None:
            self.watch.drain_stray_files()
            self._stray_possible = r.status == "OK"
            self.out.note("bracket_missed", lamp=r.lamp, status=r.status if r.status != "OK" else "NO_FILE")
            return "advance"
        self._pending = Pending("bracket", r, ev.folder, ev.name)  # stored after NEXT, as a frame is
        return "advance"

    def _on_ambient(self, r: FrameResult) -> str:
        """An ambient frame: stored and decoded in the worker. One whose X-sync did not come is shot once more; a
        flash seen in it is a lamp firing uncommanded (warned of); either way the session goes on."""
        which = self._ambient_which.get(r.frame, "start")
        self.out.emit("ambient_captured", which=which, frame=r.frame, status=r.status)
        if r.status == "STRAY_FLASH":
            self.out.emit("warning", what="stray_flash", reason=(
                f"a flash lit the {which} ambient frame, where no lamp was to fire: a flash unit that fires on its "
                "own, or another flash in the room — check the units' trigger wiring; the frame is not used"))
        if r.status in ("NO_XSYNC", "DOUBLE_XSYNC") and r.attempt == 0:
            self.watch.drain_stray_files()
            return "repeat"
        ev = self._extra_file(r.status in ("OK", "STRAY_FLASH"), f"the {which} ambient frame")
        if ev == "abort":
            return "abort"
        if ev is not None and r.status != "OK":
            self.watch.drain_stray_files()      # (its file is taken off the camera's queue, not kept)
            ev = None
        if ev is None:
            self.watch.drain_stray_files()
            self.out.note("ambient_missed", which=which, status=r.status)
            return "advance"
        self._pending = Pending("ambient", r, ev.folder, ev.name, wall_s=time.time(), which=which)
        return "advance"

    def _verify_item(self, item: StoredFrame | CheckShot | BracketShot | AmbientShot):
        """The "verify" thread: decode a stored frame and check it, then hand it (or what went wrong) to "record". A
        check shot passes through untouched: it is compared with its lamp's frame once that is recorded. A bracket
        is merged with its frame and compared with it."""
        if isinstance(item, CheckShot):
            self._record.put(item)
            return
        if isinstance(item, AmbientShot):
            self._record.put(self.ambient.check(item))
            return
        if isinstance(item, BracketShot):
            try:
                checked = self.brackets.check(item)
            except Exception as exc:  # (said in "record", which goes on without the bracket)
                checked = CheckedBracket(item, 0, failure=f"lamp {item.result.lamp}'s bracket: {exc}")
            self._record.put(checked)
            return
        checked = CheckedFrame(item)
        try:
            img = st.read_image(self.session.root / item.file)
            checked.image = img
            checked.check = self.verifier.check(item.result.lamp, self.session.light_direction(item.result.lamp), img)
        except st.StackError as exc:
            checked.failure = f"lamp {item.result.lamp}: the image could not be decoded ({exc})"
        except Exception as exc:  # (raised again in "record", which stops the session with it)
            checked.error = exc
        finally:
            self._record.put(checked)

    def _record_item(self, item: CheckedFrame | CheckShot | CheckedBracket | CheckedAmbient):
        """The "record" thread: compare a check shot, or record a checked frame (_record_one)."""
        try:
            if isinstance(item, CheckShot):
                self.recorder.check_one(item)
            elif isinstance(item, CheckedAmbient):
                try:
                    self.ambient.record(item)
                finally:
                    self._frame_done()
            elif isinstance(item, CheckedBracket):
                try:              # (the exports wait for every bracket: _finish writes them)
                    self.brackets.record(item)
                finally:
                    self._frame_done()
            else:
                try:
                    self.recorder.record_one(item)
                    if self._exports is None:   # (before the count: run() waits for it, then reads _exports)
                        self._exports = self._write_exports_if_complete()
                finally:
                    self._frame_done()
        except OSError as exc:    # a full or failing disk (a check shot's record, an invalidated frame)
            self.trust.stop(self.out.disk_reason("write the session's journal", exc))
        except Exception as exc:  # a bug here must not hang the session
            self.trust.stop(f"verification failed unexpectedly: {exc}")

    def _retry_or_stop(self, lamp: int, shots: int, reason: str) -> str:
        self.out.note("frame_failed", lamp=lamp, shots=shots, reason=reason)
        if shots < self.policy.max_shots_per_lamp:
            self.out.emit("retry", lamp=lamp, reason=reason)
            return "repeat"
        times = {2: "twice", 3: "three times"}.get(shots, f"{shots} times")
        self.trust.stop(f"{reason} ({times})")
        return "abort"

