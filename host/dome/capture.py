"""Run one capture session: the controller fires each lamp, the camera delivers, every frame is stored and
verified as it arrives, failed frames are re-shot (bounded), and the session ends done or with a plain reason.

Check shots: every `check_shot_every` frames and at the end of each sequence (and alone, before anything else, on
a resume), the session's first lamp is fired again and compared with its frame (verify.check_repeat). A camera
found to have moved stops the session: the frames shot since the last good check shot are marked failed (they may
be out of register), and `dome resume` begins with a check shot, so a camera not put back is caught before anything
is shot. A frame lit exactly as the one before it (verify: same_as) means the camera's files have fallen out of
step with the lamps: the session stops too. With check_shot_every 0 a check shot is fired only at the end, and
only when no other lamp confirmed a frame's reading (verify.py: defer_unconfirmed).

The hot path per frame is short: as soon as the camera announces the frame's file the controller is told NEXT;
the file is then downloaded, and stored (temp, fsync, rename) and journalled in a store thread, while the next frame
is released and exposed (a busy disk's fsync does not hold the next NEXT back). Decoding and verification, then
the linear 16-bit copy and the frame's record, run meanwhile in a worker thread ("verify"; a large frame's record
in a second one, "record", beside the next frame's decoding); a frame that fails verification, or whose file is
lost before it is stored, is shot again in the next pass over the remaining lamps.

Used by the daemon (in its worker thread) and by tests; it only needs an open protocol Link, a Camera and a
Session, so it runs the same against the simulated dome and a real one.
"""
from __future__ import annotations

import dataclasses
import math

import queue
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from . import events
from . import stack as st
from .camera import Camera, CameraError, CameraUnplugged
from .controller import Controller, ControllerReset, FrameResult
from .protocol import LinkError, PortLost
from .session import Session, lamp_ranges
from .verify import FrameCheck, Verifier, VerifyConfig, check_repeat, one_blas_thread, prepare_check_reference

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
    verify: VerifyConfig = field(default_factory=VerifyConfig)


def space_needed(frame_bytes: int, original_bytes: int, frames_left: int, check_shot_every: int) -> int:
    """Bytes the rest of a session stores: frames_left frames of frame_bytes each (the original and its linear
    copy) and the check shots among them (an original each, every check_shot_every frames; 0: none)."""
    checks = frames_left // check_shot_every if check_shot_every > 0 else 0
    return frames_left * frame_bytes + checks * original_bytes


class CaptureEngine:
    # Frames larger than this (pixels) are recorded in the worker's second thread, beside the next one's decoding;
    # smaller ones in its first, as soon as they are checked. A 512x384 frame takes 20-50 ms to check and record,
    # well inside any camera's cycle, and with every frame handed over the fast camera's session (55 ms a frame,
    # 320x240) read 1.029-1.030x the minimum against 1.027-1.028x before the split (medians of five runs,
    # interleaved); with small frames kept in one thread, 1.026-1.029x against 1.026-1.035x.
    pipeline_from_px = 4_000_000

    def __init__(self, link, camera: Camera, session: Session, policy: CapturePolicy | None = None,
                 on_event: Callable[[dict], None] | None = None, reconnect: Callable[[], object] | None = None):
        """reconnect(): opens the controller again after its port went away and returns the new Link (raises
        LinkError when it does not come back); without it a lost port stops the session."""
        self.link, self.camera, self.session = link, camera, session
        self.reconnect = reconnect
        self.policy = policy or CapturePolicy()
        self.on_event = on_event or (lambda e: None)
        self.controller = Controller(link)
        # A copy: the verifier learns the frame size from the session's first frame; the next session (another
        # camera mode, another object) starts afresh.
        # With check shots a per-frame reading under the knock limit is left to the next one (verify.py); without,
        # only one that no other lamp can confirm, and a check shot is fired for it at the end (_check_owed).
        self.verifier = Verifier(config=dataclasses.replace(
            self.policy.verify, defer_to_check_shots=self.policy.check_shot_every > 0, defer_unconfirmed=True))
        self._stop_reason: str | None = None
        self._abort_requested = False
        self._space_checked = False          # (the free space is weighed once, at the first frame stored)
        self._writer: threading.Thread | None = None  # journal writes going on beside the link (_write_beside)
        self._exports: bool | OSError | None = None  # what _write_exports_if_complete() gave the worker, once not None
        # The worker is two threads in a row: "verify" decodes a stored frame and checks it (Verifier.check), and
        # hands it on to "record", which writes its linear copy, journals it and acts on the verdict. For a 24 MP
        # frame those took 0.39 and 0.29 s, one after the other 0.66-0.70 s, beside a camera cycle of 0.67 s;
        # side by side, the next frame decoded while this one is written, 0.43-0.49 s between verdicts on this
        # two-core machine, busy on both, 0.62-0.81 s while its disk still wrote back the run before
        # (bench/session.py). The verdicts keep their order: everything that reads or changes the session's records
        # is in "record". One decoded frame at most waits between them (a 24 MP frame decoded is 0.29 GB).
        # A frame of at most pipeline_from_px pixels is recorded by "verify" itself (_verify_item).
        self._work: queue.Queue = queue.Queue()
        self._checked: queue.Queue = queue.Queue(maxsize=1)
        self._frames_queued = 0              # frames handed to the worker and not yet recorded (not check shots)
        self._frames_done = threading.Condition()
        self._worker = threading.Thread(target=self._serve, args=(self._work, self._verify_item), name="verify",
                                        daemon=True)
        self._worker.start()
        self._recorder = threading.Thread(target=self._serve, args=(self._checked, self._record_item),
                                          name="record", daemon=True)
        self._recorder.start()
        # Files downloaded, to be stored (atomic write, fsyncs, journal) in a thread of their own: on a busy disk a
        # store took up to 100 ms, and in this thread it held the next frame's NEXT back by as long.
        self._stores: queue.Queue = queue.Queue()
        self._storer = threading.Thread(target=self._serve, args=(self._stores, self._store_item), name="store",
                                        daemon=True)
        self._storer.start()
        # Per frame, monotonic seconds: frame event in, camera file announced, decision made (NEXT), frame stored.
        self.timings: list[dict] = []
        self._kinds: list[str] = []          # per frame of the running sequence: "frame" or "check"
        self._since_check: list[int] = []    # lamps verified since the last good check shot (worker's order)
        self._check_owed: list[int] = []     # without periodic check shots: lamps whose reading was left to one
        self._distrust: str | None = None    # why frames from now on cannot be trusted (camera moved, files out
                                             # of step): they are stored, and marked failed with this reason
        self._check_reference = None         # (sha256, prepared linear image) of the frame check shots are
                                             # compared with (verify.prepare_check_reference)
        self._stray_possible = False         # a camera file timed out: it may still arrive, late
        self._quiet_since: float | None = None  # run(): since when the camera's queued events wait to be drained
        self._refire_ms: int | None = None   # the controller's MIN_REFIRE_MS, read when check shots need it
        self._pending: tuple | None = None   # ("frame" | "check", result, camera event, shots | after): a file in,
                                             # to download and store once the controller is told to go on

    def request_abort(self):
        self._abort_requested = True

    # ------------------------------------------------------------------ events
    def _emit(self, ev: str, **fields):
        event = {"ev": ev, "session": self.session.id, **fields}
        if events.strict():
            events.check(event)          # (every event is declared in events.toml)
        self.on_event(event)

    # ------------------------------------------------------------------ the run
    def run(self) -> str:
        # BLAS on one thread for the run: the worker's two threads check frames and check shots at the same time
        # (verify.one_blas_thread says why this is held here, and not check by check).
        with one_blas_thread(), self.session.claimed():   # (SessionBusy when another process owns it)
            return self._run()

    def _run(self) -> str:
        s = self.session
        # A file from an exposure before this run may still be queued: taken for this run's first, it would put
        # every file one lamp out. It is taken off when the first frame event comes (see _on_frame): the camera's
        # quiet while the sequence loads and the first frame is released and exposed counts. (A run that stops
        # early waits for its own late files: see below.)
        self._quiet_since = time.monotonic()
        self._seed_verifier()
        # The state's journal line and manifest (three fsyncs, 3-5 ms, more on a busy disk) are written while the
        # sequence loads over the link.
        self._write_beside(lambda: s.set_state("capturing"))
        self._emit("state", state="capturing")
        resets = 0
        # A resume checks the register before it shoots anything: a camera not put back would spoil every frame.
        # So does one whose frames since the last good check shot were never checked (its daemon was killed before
        # the sequence's last check shot): the check shot vouches for them (_seed_verifier puts them in its covers).
        check = self._check_lamp()
        confirm_first = (check is not None and check in s.frames and s.frames[check].ok
                         and bool(s.remaining() or self._since_check))
        while ((s.remaining() or self._check_owed or confirm_first) and self._stop_reason is None
               and not self._abort_requested):
            self._stores.join()
            self._work.join()  # the last pass's check shot may still be compared: its verdict before shooting more
            self._checked.join()
            if self._stop_reason is not None:
                break
            # Without periodic check shots, a frame whose reading no other lamp could confirm (verify.py:
            # defer_unconfirmed) is settled by one check shot once every frame is in: a camera that moved is
            # still moved then.
            owed = list(self._check_owed) if not s.remaining() else []
            lamps = [] if confirm_first or owed else s.remaining()
            if owed:
                self._note("check_shot_owed", frames=owed)
            try:
                self._run_sequence(lamps, check_only=bool(owed))
                confirm_first = False
                if owed:
                    self._check_owed = []
            except PortLost as exc:
                resets += 1
                self._note("controller_lost", reason=str(exc))
                self._emit("fault", what="controller_lost", reason=str(exc))
                if self.reconnect is None or resets > self.policy.max_controller_resets:
                    self._stop_reason = f"{exc}; then `dome resume {s.id}`"
                    break
                try:
                    self.link = self.reconnect()
                except LinkError as again:
                    self._stop_reason = f"{again}: plug the controller in, then `dome resume {s.id}`"
                    break
                self.controller = Controller(self.link)
                self._note("controller_reconnected", port=str(getattr(self.link.port, "port", "")),
                          boot_id=self.link.boot_id)
                self._emit("controller_reconnected", boot_id=self.link.boot_id)
            except ControllerReset as exc:
                resets += 1
                self._note("controller_reset", cause=exc.reset_cause, frames=len(exc.frames))
                self._emit("fault", what="controller_reset", cause=exc.reset_cause)
                if resets > self.policy.max_controller_resets:
                    self._stop_reason = f"the controller restarted {resets} times ({', '.join(exc.reset_cause)}): " \
                                        "check its power supply, then `dome resume`"
                    break
                self.link.identify()  # re-sync, then shoot what is left
        self._writes_done()
        self._stores.put(None)
        self._storer.join()
        self._work.put(None)
        self._worker.join()
        self._checked.put(None)
        self._recorder.join()
        exports = self._exports if self._exports is not None else self._write_exports_if_complete()
        if exports is True and (self._abort_requested or self._stop_reason):
            s.remove_exports()    # the last check shot failed: the session is not done
        if self._abort_requested or self._stop_reason:
            self._drain_stray_files()  # the frame in flight when it stopped may still deliver its file
        if self._abort_requested:
            s.set_state("aborted", "aborted by request")
            self._emit("state", state="aborted")
            return s.state
        if self._stop_reason:
            s.set_state("needs_attention", self._stop_reason)
            self._emit("state", state="needs_attention", reason=self._stop_reason)
            return s.state
        if exports is not True:
            reason = (self._disk_reason("write the session's exports", exports) if exports is not None else
                      f"lamps {lamp_ranges(s.remaining())} are still to be shot: `dome resume {s.id}`")
            s.set_state("needs_attention", reason)
            self._emit("state", state="needs_attention", reason=reason)
            return s.state
        s.set_state("done")
        self._emit("state", state="done")
        return s.state

    def _write_exports_if_complete(self) -> bool | OSError | None:
        """Every frame shot and verified: the state "verifying" and the exports are written. True once written,
        the OSError that stopped them, None when the session is not complete.

        The worker calls this as soon as it has recorded the session's last frame (_record_item), which is while
        the camera exposes and delivers the last check shot: their 10-20 ms of disk were otherwise one of the
        costs after the last exposure, with the check shot's comparison. A check shot that then fails takes the
        exports away again (run())."""
        s = self.session
        if self._abort_requested or self._stop_reason or s.remaining():
            return None
        s.set_state("verifying")
        self._emit("state", state="verifying")
        try:
            s.write_exports()
        except OSError as exc:
            return exc
        return True

    def _write_beside(self, write: Callable[[], None]):
        """Run `write` (the run's state, a sequence's journal line: fsyncs, 3-20 ms) in a thread, after the one
        started before it, while this thread goes on over the link. Every other journal write of the run waits for
        them first (_writes_done: _note, _store_one), so the journal keeps its order, and nothing stored is
        journalled before the state and sequence it belongs to."""
        before = self._writer

        def in_turn():
            if before is not None:
                before.join()
            write()

        self._writer = threading.Thread(target=in_turn, name="journal", daemon=True)
        self._writer.start()

    def _writes_done(self):
        """Wait for the journal writes started beside the link (_write_beside)."""
        writer = self._writer
        if writer is not None:
            writer.join()
            self._writer = None

    def _frames_verified(self):
        """Wait until the worker has verified and recorded every frame handed to it (a check shot after them may
        still be compared)."""
        with self._frames_done:
            self._frames_done.wait_for(lambda: self._frames_queued == 0)

    def _seed_verifier(self):
        """On resume, the frames already verified are the registration references again. Without periodic check
        shots they are also the frames shot since the last (_since_check), and those whose reading was left to a
        check shot are still owed one (_check_owed)."""
        for k in self.session.manifest["lamps"]:
            rec = self.session.frames.get(k)
            if rec and rec.ok:
                self.verifier.check(k, self.session.light_direction(k), st.read_image(self.session.root / rec.linear))
                if self.policy.check_shot_every <= 0:
                    self._since_check.append(k)
                    if rec.verification.get("deferred"):
                        self._check_owed.append(k)
        if self.policy.check_shot_every > 0:   # verified since the last good check shot, which a resume's vouches for
            self._since_check = [k for k in self.session.unchecked if k in self.session.frames]

    def _check_lamp(self, owed: bool = False) -> int | None:
        """The lamp check shots fire (the session's first); None when there are none to fire (owed: one owed
        without periodic check shots, _check_owed)."""
        p = self.policy
        # (Also for calibration targets, whose per-frame registration is off: a glint is the same in both shots.)
        if (p.check_shot_every <= 0 and not owed) or not self.session.manifest["lamps"]:
            return None
        return self.session.manifest["lamps"][0]

    def _shot_list(self, lamps: list[int], check_only: bool = False) -> tuple[list[int], list[str]]:
        """The sequence to run: the lamps, with a check shot after every check_shot_every frames and at the end;
        no lamps: a check shot alone (check_only: one owed, with periodic check shots off).

        A camera quicker than the lamps (policy.camera_cycle_s x check_shot_every under the controller's re-fire
        interval) would make the controller hold each check shot until its lamp has recovered (a 55 ms camera:
        about 100 ms a check shot). Then the check shots are spread evenly, as many as fit with that many frames
        between them, the last still at the end."""
        if check_only:
            return [self._check_lamp(owed=True)], ["check"]
        check = self._check_lamp()
        if check is None:
            return list(lamps), ["frame"] * len(lamps)
        if not lamps:
            return [check], ["check"]
        every = self.policy.check_shot_every
        ends = set(range(every, len(lamps), every)) | {len(lamps)}  # frames shot when each check shot comes
        spacing = self._check_spacing()
        if spacing > every:
            n = max(1, len(lamps) // spacing)
            ends = {round(len(lamps) * (j + 1) / n) for j in range(n)}
        shots, kinds = [], []
        for i, k in enumerate(lamps):
            shots.append(k), kinds.append("frame")
            if i + 1 in ends:
                shots.append(check), kinds.append("check")
        return shots, kinds

    def _check_spacing(self) -> int:
        """Frames between check shots for the check lamp to recover: 0 when the camera's cycle is not known."""
        cycle = self.policy.camera_cycle_s
        if not cycle:
            return 0
        if self._refire_ms is None:
            try:
                self._refire_ms = int(self.link.call("GET_SETTING", key="MIN_REFIRE_MS")["value"])
            except LinkError:
                return 0     # (the controller waits, as it always does: only the speed is lost)
        return math.ceil(self._refire_ms / 1000 / cycle)

    def _run_sequence(self, lamps: list[int], check_only: bool = False):
        p = self.policy
        if self._stray_possible:  # a file that timed out may arrive now, before this sequence's first
            self._stray_possible = False
            self._drain_stray_files()
        shots, self._kinds = self._shot_list(lamps, check_only)
        plan = self.controller.plan(shots, pulse_us=p.pulse_us, xsync_timeout_ms=p.xsync_timeout_ms,
                                    confirm_us=p.confirm_us)
        seq = self.controller.load(plan, trigger=p.trigger, release_ms=p.release_ms)
        # Journalled beside the start and the first exposure (a busy disk's fsync took up to 20 ms before the
        # start): its first frame's file is stored only after it (_store_one).
        self._write_beside(lambda: self._journal("sequence", seq_id=seq, lamps=lamps, shots=shots))
        try:
            out = self.controller.run(seq, on_frame=self._on_frame, after_next=self._store_pending,
                                      on_armed=(lambda f: self.camera.trigger()) if p.trigger == "HOST" else None,
                                      timeout_s=max(30.0, p.camera_timeout_s * 2))
        finally:
            self._store_pending()  # a file that came in just before the sequence ended (or failed) is kept
        self._frames_verified()  # every stored frame verified before deciding what is left
        if out.state == "ALARM" and self._stop_reason is None:
            self._stop_reason = {"INTERLOCK": "the dome was opened during the capture: close it, then `dome resume`",
                                 "HOST_TIMEOUT": "the controller lost contact with this computer: `dome resume`",
                                 }.get(out.alarm, f"the controller raised alarm {out.alarm}")
            self.link.call("CLEAR_ALARM") if out.alarm != "INTERLOCK" else None

    def _on_frame(self, r: FrameResult) -> str:
        s, p = self.session, self.policy
        t_event = time.monotonic()
        if self._quiet_since is not None:
            # The run's first frame event: any file the camera announces until it has been quiet for 50 ms since
            # the run began is from before the run (this frame's own file comes only after its exposure and the
            # camera's writing it). Waiting for that quiet here, during the first exposure, rather than before
            # SEQ_START, takes it off the session's time. (A camera that exposed and wrote the first frame within
            # 50 ms of the run's start would see it discarded, and shot again.)
            self._drain_stray_files(quiet_s=0.05, since=self._quiet_since)
            self._quiet_since = None
        if self._abort_requested or self._stop_reason:
            return "abort"
        if r.frame < len(self._kinds) and self._kinds[r.frame] == "check":
            return self._on_check_shot(r)
        shots = s.attempts.get(r.lamp, 0) + 1
        s.attempts[r.lamp] = shots
        self._emit("frame_captured", lamp=r.lamp, frame=r.frame, status=r.status, attempt=r.attempt)
        if r.status != "OK":
            self._drain_stray_files()
            return self._retry_or_stop(r.lamp, shots, f"lamp {r.lamp} {STATUS_ADVICE.get(r.status, r.status)}")
        try:
            ev = self._wait_file()
        except CameraError as exc:      # unplugged, or on the bus but not answering (wedged)
            if not self._wait_replug(exc):
                how = "was disconnected" if isinstance(exc, CameraUnplugged) else "stopped answering"
                self._stop_reason = (f"the camera {how} at lamp {r.lamp} and did not come back: "
                                     "reconnect it, then `dome resume`")
                return "abort"
            return "repeat"  # the file was lost with the camera: shoot the frame again
        t_file = time.monotonic()
        if ev is None:
            # Its file may still come, late: taken for the next frame's it would put every file one lamp out.
            self._drain_stray_files()
            self._stray_possible = True
            return self._retry_or_stop(r.lamp, shots, f"lamp {r.lamp}: the camera delivered no image within "
                                                      f"{p.camera_timeout_s:.0f} s — check its card and USB cable")
        # The camera has its file: the controller goes on at once, and the file is downloaded and stored while
        # the next frame is released and exposed (_store_pending, after NEXT). A frame counts as taken only once
        # it is stored and journalled: one lost before that (a killed daemon, a camera gone mid-download) is
        # simply still missing, and shot again.
        self._pending = ("frame", r, ev, shots)
        self.timings.append({"lamp": r.lamp, "event": t_event, "file": t_file, "decided": time.monotonic()})
        return "advance"

    def _store_pending(self, _reported: FrameResult | None = None):
        """Download the frame (or check shot) whose file came in, and hand it to the store thread (_store_one),
        which stores it and then has the worker decode and verify it. (Controller.run's after_next passes the frame
        reported; the pending record already holds it.) The download stays in this thread: a camera is not to be
        called from two threads at once, and this one waits for its events."""
        if self._pending is None:
            return
        kind, r, ev, extra = self._pending
        self._pending = None
        try:
            data = self.camera.download(ev.folder, ev.name)
        except CameraError as exc:
            # The frame is shot again in the next pass (bounded). A camera that has gone away altogether is
            # found by the next frame's wait for its file, which waits for it to come back.
            self._note("download_failed", lamp=r.lamp, file=f"{ev.folder}/{ev.name}", reason=str(exc))
            self._emit("fault", what="download_failed", lamp=r.lamp, reason=str(exc))
            if kind == "frame":
                self._failed(r.lamp, extra, f"lamp {r.lamp}: its file could not be downloaded from the camera "
                                            f"({exc}) — check its USB cable")
            return
        if kind == "frame":
            with self._frames_done:     # (counted from here: _frames_verified waits for the store too)
                self._frames_queued += 1
        self._stores.put((kind, r, ev, extra, data))

    @staticmethod
    def _serve(items: queue.Queue, handle: Callable[[tuple], None]):
        """A thread's loop: handle(item) for every item put on `items`, until None (task_done for each, so that
        items.join() waits for them)."""
        while (item := items.get()) is not None:
            try:
                handle(item)
            finally:
                items.task_done()
        items.task_done()

    def _store_item(self, item: tuple):
        try:
            self._store_one(*item)
        except Exception as exc:  # a bug here must not hang the session
            self._stop_reason = self._stop_reason or f"storing a frame failed unexpectedly: {exc}"
            if item[0] == "frame":
                self._frame_done()   # (_store_one hands a frame to the worker only as its last step)

    def _frame_done(self):
        """A frame counted for verification (_store_pending) is no longer awaited: verified, or lost on the way."""
        with self._frames_done:
            self._frames_queued -= 1
            self._frames_done.notify_all()

    def _store_one(self, kind: str, r: FrameResult, ev, extra, data: bytes):
        """Store a downloaded file and journal it (a frame counts as taken only from then on), then queue it for
        the worker. A check shot goes to the worker first, with its bytes: it is compared while it is stored (the
        last one's store was 4-7 ms of the session's end), and recorded once stored (_check_one)."""
        self._writes_done()   # (the run's state and its sequence journalled first)
        s = self.session
        suffix = Path(ev.name).suffix or ".jpg"
        ts = {k: getattr(r, k) for k in ("t_release", "t_xsync", "t_fire", "t_confirm", "pulse_us")}
        if kind == "check":
            stored = _StoredName()
            self._work.put(("check", r, data, suffix, stored, ts, extra))
            try:
                stored.name = s.store_check_shot(r.lamp, data, suffix)
            except OSError as exc:
                self._stop_reason = self._stop_reason or self._disk_reason(f"store lamp {r.lamp}", exc)
            finally:
                stored.set()         # (None: not stored, not to be recorded; any other failure too)
            return
        try:
            name = s.store_original(r.lamp, data, suffix)
        except OSError as exc:
            self._stop_reason = self._stop_reason or self._disk_reason(f"store lamp {r.lamp}", exc)
            self._frame_done()
            return
        timing = next((t for t in reversed(self.timings) if t["lamp"] == r.lamp), None)
        if timing is not None:
            timing["stored"] = time.monotonic()
        self._work.put((r, extra, name, ts))

    def _on_check_shot(self, r: FrameResult) -> str:
        """A check shot: stored and compared in the worker; one that did not fire is only noted (the next tells)."""
        after = sum(1 for kind in self._kinds[:r.frame] if kind == "frame")
        self._emit("check_shot_captured", lamp=r.lamp, frame=r.frame, status=r.status)
        if r.status != "OK":
            self._drain_stray_files()
            self._note("check_shot_missed", lamp=r.lamp, status=r.status)
            return "advance"
        try:
            ev = self._wait_file()
        except CameraError as exc:
            if not self._wait_replug(exc):
                self._stop_reason = (f"the camera stopped answering at a check shot of lamp {r.lamp} and did not "
                                     "come back: reconnect it, then `dome resume`")
                return "abort"
            return "repeat"
        if ev is None:
            self._drain_stray_files()
            self._stray_possible = True
            self._note("check_shot_missed", lamp=r.lamp, status="NO_FILE")
            return "advance"
        self._pending = ("check", r, ev, after)  # stored after NEXT, as a frame is
        return "advance"

    def _check_one(self, r: FrameResult, data: bytes, suffix: str, stored: "_StoredName", ts: dict, after: int):
        """Compare a check shot (its file's bytes, as downloaded) with its lamp's frame, while the store thread
        stores it; record the result once it is stored (stored.name; None: it was not, and is not recorded)."""
        s = self.session
        rec = s.frames.get(r.lamp)
        if rec is None or not rec.ok:
            return  # its frame failed: nothing to compare with until it is shot again
        if self._check_reference is None or self._check_reference[0] != rec.linear_sha256:
            self._check_reference = (rec.linear_sha256, prepare_check_reference(st.read_image(s.root / rec.linear),
                                                                                self.verifier.config))
        try:
            img = st.read_image_bytes(data, suffix)
        except st.StackError as exc:
            stored.wait()
            if stored.name is not None:
                self._note("check_shot_missed", lamp=r.lamp, status=f"undecodable: {exc}")
            return
        check = check_repeat(r.lamp, self._check_reference[1], img, self.verifier.config)
        stored.wait()
        if stored.name is None:
            return   # (the store's failure stops the session, with its reason)
        covers = list(self._since_check)
        s.add_check_shot(file=stored.name, after_frames=after, covers=covers, timestamps_us=ts, check=check.as_dict())
        self._emit("check_shot_verified", lamp=r.lamp, status=check.status, covers=covers,
                   shift_px=None if check.shift_px is None else round(check.shift_px, 3), reason=check.reason)
        if not check.failed:
            if check.status == "ok":
                self._since_check = []
            return
        why = "out of register" if check.status == "moved" else "not its lamp's picture"
        self._distrust = f"{check.reason}: this frame may be {why}"
        what = "camera_moved" if check.status == "moved" else "check_shot_mismatch"
        self._fail_after_the_fact(covers, self._distrust, what, check.shift_px, dx=check.dx, dy=check.dy,
                                  correlation=check.correlation)
        since = (f"; the {len(covers)} frames shot since the last good check (lamps "
                 f"{lamp_ranges(covers)}) are marked failed" if covers else "")
        advice = (f"check the camera mount; `dome resume` checks the register first and goes on only if the camera "
                  f"is back within {self.verifier.config.check_shot_limit_px} px, otherwise capture the object again"
                  if check.status == "moved" else "check the object and the camera's files, then `dome resume`")
        self._stop_reason = self._stop_reason or f"{check.reason}{since}: {advice}"

    def _verify_item(self, item: tuple):
        """The "verify" thread: decode a stored frame and check it, then hand it (or what went wrong) to "record"
        (a frame of at most pipeline_from_px pixels is recorded here, once "record" has nothing left). A check shot
        passes through untouched: it is compared with its lamp's frame once that is recorded."""
        if item[0] == "check":
            self._checked.put(item)
            return
        r, shots, stored, ts = item
        outcome: tuple | str | Exception = RuntimeError("not verified")
        small = False
        try:
            img = st.read_image(self.session.root / stored)
            small = img.shape[0] * img.shape[1] <= self.pipeline_from_px
            outcome = (img, self.verifier.check(r.lamp, self.session.light_direction(r.lamp), img))
        except st.StackError as exc:
            outcome = f"lamp {r.lamp}: the image could not be decoded ({exc})"
        except Exception as exc:  # (raised again in "record", which stops the session with it)
            outcome = exc
        finally:
            checked = ("frame", r, shots, stored, ts, outcome)
            if small:
                self._checked.join()     # (what "record" holds comes first: a check shot, an earlier frame)
                self._record_item(checked)
            else:
                self._checked.put(checked)

    def _record_item(self, item: tuple):
        """The "record" thread (or "verify", for a small frame): compare a check shot, or record a checked frame
        (_record_one)."""
        try:
            if item[0] == "check":
                self._check_one(*item[1:])
            else:
                try:
                    self._record_one(*item[1:])
                    if self._exports is None:   # (before the count: run() waits for it, then reads _exports)
                        self._exports = self._write_exports_if_complete()
                finally:
                    self._frame_done()
        except OSError as exc:    # a full or failing disk (a check shot's record, an invalidated frame)
            self._stop_reason = self._stop_reason or self._disk_reason("write the session's journal", exc)
        except Exception as exc:  # a bug here must not hang the session
            self._stop_reason = self._stop_reason or f"verification failed unexpectedly: {exc}"

    def _record_one(self, r: FrameResult, shots: int, stored: str, ts: dict,
                    outcome: tuple[np.ndarray, FrameCheck] | str | Exception):
        """Record a frame as "verify" found it (outcome: the decoded image and its check, why it could not be
        decoded, or the error that stopped its check), and act on the verdict."""
        s = self.session
        if isinstance(outcome, Exception):
            raise outcome
        if isinstance(outcome, str):
            self._failed(r.lamp, shots, outcome)
            return
        img, check = outcome
        if self._distrust and check.ok:  # shot after the camera moved or its files fell out of step
            check.ok, check.reason = False, self._distrust
            check.reshoot = False           # (shot again on `dome resume`, once the camera is put right)
        verification = check.as_dict()
        try:
            rec = s.add_frame(lamp=r.lamp, stored=stored, linear=img, status=r.status, attempt=shots - 1,
                              timestamps_us=ts, verification=verification)
        except (OSError, st.StackError) as exc:
            self._stop_reason = self._stop_reason or self._disk_reason(f"store lamp {r.lamp}", exc)
            return
        if not self._space_checked:
            self._space_checked = True
            self._warn_if_space_short(rec)
        self._emit("frame_verified", lamp=r.lamp, ok=check.ok,
                   shift_px=None if verification["shift_px"] is None else round(verification["shift_px"], 3),
                   reason=check.reason, note=check.note,
                   done=len([k for k in s.manifest["lamps"] if k in s.frames and s.frames[k].ok]),
                   total=len(s.manifest["lamps"]))
        if check.same_as is not None and not self._distrust:
            # Files out of step: this and every later file belongs to another exposure, and the one before may too.
            self._distrust = f"{check.reason}: this frame may hold another lamp's picture"
            if check.same_as in s.frames and s.frames[check.same_as].ok:
                s.invalidate(check.same_as, self._distrust)
            self._note("files_out_of_step", lamp=r.lamp, same_as=check.same_as)
            self._emit("fault", what="files_out_of_step", lamp=r.lamp, same_as=check.same_as)
            self._stop_reason = self._stop_reason or (
                f"{check.reason}; lamps {check.same_as} and {r.lamp} will be shot again: check the camera's USB "
                "connection, then `dome resume`")
        if not check.ok:
            reason = check.reason
            if check.moved and self._check_owed:
                reason += self._distrust_since_doubt(r.lamp, check)
            self._failed(r.lamp, shots, reason, reshoot=check.reshoot)
        else:
            self._since_check.append(r.lamp)
            if check.deferred and self.policy.check_shot_every <= 0:
                self._check_owed.append(r.lamp)

    def _fail_after_the_fact(self, frames: list[int], why: str, what: str, shift_px: float, **reading):
        """Frames verified before, now found suspect (out of register, or not their lamp's picture): marked failed
        with `why`, journalled and reported as the fault `what`, with the reading that found it."""
        for k in frames:
            self.session.invalidate(k, why)
        self._note(what, shift_px=shift_px, frames=frames, **reading)
        self._emit("fault", what=what, shift_px=round(shift_px, 3), frames=frames)

    def _distrust_since_doubt(self, lamp: int, check: FrameCheck) -> str:
        """A frame found the camera moved (confirmed against several lamps) after a reading was left in doubt
        (_check_owed): the motion may have come there. The frames shot since are marked failed; returns the words
        that say so, for the session's reason."""
        first = self._check_owed[0]
        suspect = self._since_check[self._since_check.index(first):]
        why = (f"the camera moved by lamp {lamp} ({check.shift_px:.2f} px), and this frame was shot after lamp "
               f"{first}'s reading was left in doubt: it may be out of register")
        self._fail_after_the_fact(suspect, why, "camera_moved", check.shift_px, dx=check.dx, dy=check.dy)
        self._check_owed = []
        return f"; lamps {lamp_ranges(suspect)}, shot since lamp {first}'s reading was left in doubt, are marked failed"

    def _warn_if_space_short(self, rec) -> None:
        """Warn (event "warning", what disk_space_low) when the session's disk holds less than the rest of the
        session will store, from its first frame's size, plus CapturePolicy.reserve_bytes."""
        s = self.session
        try:
            original = (s.root / rec.file).stat().st_size
            frame = original + (s.root / rec.linear).stat().st_size
            free = shutil.disk_usage(s.root).free
        except OSError:
            return
        needed = space_needed(frame, original, len(s.remaining()), self.policy.check_shot_every)
        if free >= needed + self.policy.reserve_bytes:
            return
        reason = (f"{free / 1e9:.2f} GB free on the disk of {s.root}; the rest of this session needs about "
                  f"{needed / 1e9:.2f} GB ({frame / 1e6:.0f} MB a frame with its linear copy), and "
                  f"{self.policy.reserve_bytes / 1e9:.2f} GB should stay free for the fit: free space now, or the "
                  "session stops when the disk is full (every frame stored is kept; `dome resume` continues it)")
        self._emit("warning", what="disk_space_low", free_bytes=free, needed_bytes=needed, reason=reason)

    def _disk_reason(self, what: str, exc: Exception) -> str:
        """The operator's reason for a session stopped by a write that failed (`what`: "store lamp 12", ...)."""
        why = getattr(exc, "strerror", None) or str(exc)
        return (f"cannot {what} in {self.session.root}: {why} — free space on that disk (or check it), "
                "then `dome resume`; every frame stored before is intact")

    def _note(self, ev: str, **fields):
        """Journal what happened (a fault, a failed frame, a discarded file). A full or failing disk stops the
        session, saying so, rather than crashing it: what is journalled already stands, and a frame whose failure
        could not be written down is simply missing on resume, and shot again."""
        self._writes_done()  # (after the run's state line and its sequence's)
        self._journal(ev, **fields)

    def _journal(self, ev: str, **fields):
        """_note's write, alone (a full or failing disk stops the session)."""
        try:
            self.session.journal(ev, **fields)
        except OSError as exc:
            self._stop_reason = self._stop_reason or self._disk_reason("write the session's journal", exc)

    def _failed(self, lamp: int, shots: int, reason: str, reshoot: bool = True):
        """A stored frame that did not verify: shot again in the next pass, or the session stops (at once when
        another shot under the same settings would fail the same way: each flash is light on the object)."""
        self._note("frame_failed", lamp=lamp, shots=shots, reason=reason)
        if not reshoot:
            self._stop_reason = self._stop_reason or (f"{reason}, then `dome resume` (not shot again: the same "
                                                      "settings would give the same picture)")
        elif shots < self.policy.max_shots_per_lamp:
            self._emit("retry", lamp=lamp, reason=reason)
        else:
            times = {2: "twice", 3: "three times"}.get(shots, f"{shots} times")
            self._stop_reason = self._stop_reason or f"{reason} ({times})"

    def _retry_or_stop(self, lamp: int, shots: int, reason: str) -> str:
        self._note("frame_failed", lamp=lamp, shots=shots, reason=reason)
        if shots < self.policy.max_shots_per_lamp:
            self._emit("retry", lamp=lamp, reason=reason)
            return "repeat"
        times = {2: "twice", 3: "three times"}.get(shots, f"{shots} times")
        self._stop_reason = f"{reason} ({times})"
        return "abort"

    def _wait_file(self):
        deadline = time.monotonic() + self.policy.camera_timeout_s
        while time.monotonic() < deadline:
            ev = self.camera.wait_for_event(timeout=max(0.05, deadline - time.monotonic()))
            if ev.kind == "file_added":
                return ev
        return None

    def _drain_stray_files(self, quiet_s: float | None = None, since: float | None = None):
        """Take off the camera, unused, every file that arrives until none has for quiet_s (default stray_file_s):
        a failed frame may still have exposed (without flash), a timed-out file may come late.

        since: the monotonic time from which the camera's events have been left queued. Then the files announced
        until since + quiet_s are taken off, and no later one: this is the wait at a run's first frame event,
        whose own file may come soon after (with a quiet counted afresh after each file, a file from before the
        run found there would have pushed the wait past the first frame's own)."""
        quiet = self.policy.stray_file_s if quiet_s is None else quiet_s
        until = None if since is None else since + quiet
        stop_by = time.monotonic() + 10 * max(quiet, self.policy.stray_file_s)  # a camera chattering events
        try:
            while (now := time.monotonic()) < stop_by:
                # the quiet is counted afresh after each event; with `since`, after `until` only what is queued
                ev = self.camera.wait_for_event(timeout=quiet if until is None else max(0.0, until - now))
                if ev.kind == "timeout":
                    return
                if ev.kind == "file_added":
                    self.camera.delete(ev.folder, ev.name)
                    self._note("stray_file_discarded", file=f"{ev.folder}/{ev.name}")
        except CameraUnplugged:
            self._wait_replug()
        except CameraError:
            return  # on the bus but not answering: the next frame's own wait deals with that

    def _wait_replug(self, why: CameraError | None = None) -> bool:
        what = "camera_unplugged" if why is None or isinstance(why, CameraUnplugged) else "camera_not_answering"
        self._note(what, reason=str(why) if why else None)
        self._emit("fault", what=what, reason=str(why) if why else None)
        deadline = time.monotonic() + self.policy.replug_wait_s
        failures, reset = 0, False
        while time.monotonic() < deadline:
            try:
                self.camera.wait_for_event(timeout=0.2)
                self._note("camera_replugged")
                self._emit("fault", what="camera_replugged")
                return True
            except CameraUnplugged:
                time.sleep(0.2)
            except CameraError as exc:
                # On the bus but not answering (wedged): reset its USB connection once, then keep trying.
                failures += 1
                if failures >= 2 and not reset:
                    reset = True
                    try:
                        what = self.camera.reset_usb()
                    except CameraError as err:
                        what = None
                        self._note("camera_reset_failed", reason=str(err))
                        self._emit("fault", what="camera_reset_failed", reason=str(err))
                    if what:
                        self._note("camera_usb_reset", device=what, after=str(exc))
                        self._emit("fault", what="camera_usb_reset", device=what)
                time.sleep(0.2)
        return False


class _StoredName(threading.Event):
    """A check shot's store, awaited by its comparison: set once the store is over, `name` the file stored (None:
    it was not)."""

    name: str | None = None
