"""What a capture waits for from the camera besides its frames: a frame's file (within the time-out), the stray
files a failed or late exposure leaves (taken off, unused, so no file is taken for another lamp's), and a camera
that went away (unplugged, or wedged: its USB is reset once) coming back."""
from __future__ import annotations

import time

from ..camera import Camera, CameraError, CameraUnplugged
from .outbox import Outbox
from .policy import CapturePolicy


class CameraWatch:
    def __init__(self, camera: Camera, policy: CapturePolicy, out: Outbox):
        self.camera, self.policy, self.out = camera, policy, out

    def wait_file(self):
        deadline = time.monotonic() + self.policy.camera_timeout_s
        while time.monotonic() < deadline:
            ev = self.camera.wait_for_event(timeout=max(0.05, deadline - time.monotonic()))
            if ev.kind == "file_added":
                return ev
        return None

    def drain_stray_files(self, quiet_s: float | None = None):
        """Take off the camera, unused, every file that arrives until none has for quiet_s (default stray_file_s):
        a failed frame may still have exposed (without flash), a timed-out file may come late, a file from before
        the run may be queued."""
        quiet = self.policy.stray_file_s if quiet_s is None else quiet_s
        stop_by = time.monotonic() + 10 * max(quiet, self.policy.stray_file_s)  # a camera chattering events
        try:
            while time.monotonic() < stop_by:
                ev = self.camera.wait_for_event(timeout=quiet)   # the quiet is counted afresh after each event
                if ev.kind == "timeout":
                    return
                if ev.kind == "file_added":
                    self.camera.delete(ev.folder, ev.name)
                    self.out.note("stray_file_discarded", file=f"{ev.folder}/{ev.name}")
        except CameraUnplugged:
            self.wait_replug()
        except CameraError:
            return  # on the bus but not answering: the next frame's own wait deals with that

    def wait_replug(self, why: CameraError | None = None) -> bool:
        what = "camera_unplugged" if why is None or isinstance(why, CameraUnplugged) else "camera_not_answering"
        self.out.note(what, reason=str(why) if why else None)
        self.out.emit("fault", what=what, reason=str(why) if why else None)
        deadline = time.monotonic() + self.policy.replug_wait_s
        failures, reset = 0, False
        while time.monotonic() < deadline:
            try:
                self.camera.wait_for_event(timeout=0.2)
                self.out.note("camera_replugged")
                self.out.emit("fault", what="camera_replugged")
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
                        self.out.note("camera_reset_failed", reason=str(err))
                        self.out.emit("fault", what="camera_reset_failed", reason=str(err))
                    if what:
                        self.out.note("camera_usb_reset", device=what, after=str(exc))
                        self.out.emit("fault", what="camera_usb_reset", device=what)
                time.sleep(0.2)
        return False
