"""The simulated dome's camera: turns every exposure record of the simulator into an image file by replaying a
recorded stack, and serves it through the Camera interface (file-added events, download).

An exposure lit by lamp k gives the stack's image for lamp k; two lamps give the sum; no lamp gives a dark frame;
a flash only partly inside the shutter window gives that fraction of its light. The room's light, when set
(RoomLight), is in every exposure, lit or not. A value the recorded stack has at full scale stays at full scale
whatever the flash's energy: how bright it really was is not in the recording, so a shorter flash (an HDR
bracket) does not make one up. Sensor noise (shot and read),
saturation and injected camera motion are applied, then the image is encoded as 16-bit linear TIFF (or 8-bit sRGB
JPEG, like a camera's JPEG).
"""
from __future__ import annotations

import json
import os
import queue
import select
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from ..stack import Stack, linear_to_srgb, write_image
from ..simtrace import TraceTail
from .base import Camera, CameraError, CameraEvent, CameraUnplugged, Setting, resolve

# The simulated camera's settings, as a DSLR's widget tree has them: (path, label, choices, default). The flash
# frame's brightness follows ISO and aperture (the flash is shorter than any shutter time); imageformat is the
# file format it writes.
FORMATS = {"TIFF": "tiff", "JPEG": "jpeg", "RAW": "dng"}
SIM_SETTINGS = (
    ("imgsettings/iso", "ISO Speed", ("100", "200", "400", "800", "1600", "3200", "6400"), "100"),
    ("capturesettings/shutterspeed", "Shutter Speed", ("1/30", "1/60", "1/125", "1/250"), "1/125"),
    ("capturesettings/aperture", "Aperture", ("f/4", "f/5.6", "f/8", "f/11", "f/16"), "f/8"),
    ("imgsettings/whitebalance", "WhiteBalance", ("Auto", "Daylight", "Flash", "Tungsten"), "Flash"),
    ("imgsettings/imageformat", "Image Format", ("TIFF", "JPEG", "RAW"), None),
    ("capturesettings/focusmode", "Focus Mode", ("Manual", "AF-S"), "Manual"),
)


# The live view's sRGB encoding, a table of 12-bit linear codes
_PREVIEW_CODES = 4096
_PREVIEW_SRGB = linear_to_srgb(np.arange(_PREVIEW_CODES, dtype=np.float32) / np.float32(_PREVIEW_CODES - 1))

# The camera's scratch folder for encoding its files: memory where the machine has it
_SCRATCH = "/dev/shm" if os.access("/dev/shm", os.W_OK) else None

SOURCE_FULL = 0.999    # a recorded value at or above this was clipped when it was recorded (at full scale)


@njit(nogil=True, cache=True)
def _add_noise(img, normal, inv_full_well, read_var):
    """Sensor noise and saturation, in place on the linear image (H, W, 3) float32, from `normal`, standard normal
    draws of the same shape: shot noise (variance signal / full well) and read noise in one Gaussian draw (the
    normal approximation of the Poisson count is exact to within a percent from about 20 electrons), then clipped
    to [0, 1].

    Compiled, and without the GIL: this runs beside the host's capture in the same process, and as a dozen numpy
    calls it took 18 ms instead of 5 there (each call waited for the GIL between the verifier's), so the fast
    profile's files came late for the 30 ms its camera takes to write them."""
    flat, z = img.reshape(-1), normal.reshape(-1)
    for i in range(flat.size):
        v = flat[i]
        v += np.float32(np.sqrt(max(v, np.float32(0.0)) * inv_full_well + read_var)) * z[i]
        flat[i] = min(max(v, np.float32(0.0)), np.float32(1.0))


@dataclass
class Drift:
    """Camera motion: from shot `frame` on, the image is displaced by (dx, dy) pixels (x right, y down)."""

    frame: int
    dx: float
    dy: float


@dataclass
class RoomLight:
    """The room's light reaching the object through the skirt, in every exposure: `share` of the mean lamp's light
    at shot 0, changing linearly to `end` at shot `shots` (a lamp switched on in the room; None: constant)."""

    share: float
    end: float | None = None
    shots: int = 64

    def at(self, shot: int) -> float:
        if self.end is None:
            return self.share
        return self.share + (self.end - self.share) * min(1.0, shot / max(1, self.shots))


@dataclass
class Unplug:
    """The camera is unplugged at shot `frame` and comes back `replug_s` seconds later (never, if None). Wedged:
    it stays on the bus but stops answering (every call fails with an I/O error) until its USB is reset."""

    frame: int
    replug_s: float | None = 2.0
    wedged: bool = False


def shift_image(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """Displace (H, W, C) by (dx, dy) pixels (x right, y down) with cubic-spline interpolation (closer to a real,
    band-limited image moving than bilinear); edges repeat, spline overshoot is clipped at 0."""
    if dx == 0 and dy == 0:
        return img
    from scipy import ndimage

    shifted = ndimage.shift(img, (dy, dx, 0), order=3, mode="nearest")
    return np.clip(shifted, 0, None).astype(np.float32)


class SimulatedCamera(Camera):
    """The camera of a running simulated dome, replaying `stack`.

    trace_path: the simulator's trace (exposure records arrive there); trigger: a callable that releases the
    shutter (host-triggered mode); profile: the camera profile name, for the record. Options: file_format "tiff",
    "jpeg" or "dng" (raw: a Bayer mosaic, decoded by LibRaw like a real camera's raw files); gain (linear scale of the stack's images), read_noise and full_well_e (sensor noise; 0 turns it
    off), seed; drift and unplug faults; notify_path: the simulator's --camera-notify FIFO, which wakes this
    camera when an exposure or a camera_ready is in the trace (without it the trace is polled); preload: decode the whole stack in open(), not image by image while the
    camera is idle during the session (for measurements of the host: this camera runs in the host's process, and
    its decoding took the GIL from the host's threads, most at a session's start, when the sequence loads).
    `attach(endpoint)` builds one from another process."""

    name = "simulated"

    def __init__(self, trace_path, trigger, stack: Stack, *, profile: str = "fast", file_format: str = "tiff",
                 gain: float = 1.0, read_noise: float = 0.002, full_well_e: float = 20000.0, seed: int = 0,
                 drift: Drift | None = None, unplug: Unplug | None = None, late_file: int | None = None,
                 room_light: RoomLight | None = None,
                 notify_path: str | Path | None = None, preload: bool = False):
        self.trace_path, self._trigger, self.profile = Path(trace_path), trigger, profile
        self.stack = stack
        self.file_format, self.gain = file_format, gain
        self.read_noise, self.full_well_e = read_noise, full_well_e
        self.seed, self.drift, self.unplug, self.room_light = seed, drift, unplug, room_light
        self._room: np.ndarray | None = None   # the room light's image at share 1: the mean lamp's
        self._saturated: dict[int, np.ndarray | None] = {}   # per lamp: its recorded values at full scale
        self.preload = preload
        self.notify_path = Path(notify_path) if notify_path else None
        self._notify: int | None = None       # the FIFO's descriptor, while open
        # late_file: the file of this shot is announced one shot late, and so is every file after it (a camera
        # whose files fall one behind its exposures: what a file held across a restart did to the host)
        self.late_file, self._skip_ready = late_file, False
        self._events: queue.Queue[CameraEvent] = queue.Queue()
        self._card: dict[str, bytes] = {}
        self._cache: dict[int, np.ndarray] = {}
        self._preview_base: tuple[np.ndarray, int] | None = None
        self._preview_noise: np.ndarray | None = None
        fmt = {v: k for k, v in FORMATS.items()}.get(file_format, "TIFF")
        self._settings = {path: default if default is not None else fmt for path, _, _, default in SIM_SETTINGS}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._unplugged_until: float | None = None
        # set once the host has been told of the current unplug by a failed call, so that the queued
        # "unplugged" event announcing the same unplug is not reported a second time after the replug
        self._unplug_reported = False
        self._shape = stack.shape()
        self.records: list[dict] = []   # every exposure record seen, with the file it became (or None)
        self._pending: list[CameraEvent] = []  # rendered, announced when the camera has finished writing
        self._delivered = 0.0                   # monotonic time the last file was announced

    # -------------------------------------------------------------- Camera
    def open(self):
        if self._thread is None:
            # compiled (or loaded from numba's cache) now, not at the first exposure: that took 0.3-1 s
            _add_noise(np.zeros((1, 1, 3), np.float32), np.zeros((1, 1, 3), np.float32), np.float32(0), np.float32(0))
            if self.preload:
                for lamp in self.stack.lamp_indices:
                    self._lamp_image(lamp)
            self._tail = TraceTail(self.trace_path)
            if self.notify_path is not None:
                # Read-write: a reader alone would see end-of-file, over and over, while the simulator is down
                # (a replugged controller), and opening it waits for no writer.
                self._notify = os.open(self.notify_path, os.O_RDWR | os.O_NONBLOCK)
            self._thread = threading.Thread(target=self._run, name="simcam", daemon=True)
            self._thread.start()

    def close(self):
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=5)
        if self._notify is not None:
            os.close(self._notify)
            self._notify = None
        if self._thread:
            self._tail.close()

    def _check_plugged(self):
        if self._unplugged_until is not None:
            if self._unplugged_until > time.monotonic():
                self._unplug_reported = True
                if self.unplug and self.unplug.wedged:
                    raise CameraError("I/O problem (simulated wedged camera: on the bus, not answering)")
                raise CameraUnplugged("the camera is not connected (simulated unplug)")
            self._unplugged_until = None

    def reset_usb(self) -> str | None:
        """A USB reset: a wedged camera answers again at once."""
        if self.unplug and self.unplug.wedged and self._unplugged_until is not None:
            self._unplugged_until = None
        return "simulated camera"

    def trigger(self):
        self._check_plugged()
        self._trigger()

    def wait_for_event(self, timeout: float) -> CameraEvent:
        deadline = time.monotonic() + timeout
        while True:
            self._check_plugged()
            try:
                ev = self._events.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                self._check_plugged()
                return CameraEvent("timeout")
            if ev.kind != "unplugged":
                return ev
            if self._unplug_reported:  # the host already learnt of this unplug from a failed call
                self._unplug_reported = False
                continue
            # the USB link dropped while we were waiting
            if self.unplug and self.unplug.wedged:
                raise CameraError("I/O problem (simulated wedged camera: on the bus, not answering)")
            raise CameraUnplugged("the camera was disconnected (simulated unplug)")

    def download(self, folder: str, name: str) -> bytes:
        self._check_plugged()
        try:
            return self._card[name]
        except KeyError:
            raise CameraError(f"no file {folder}/{name} on the camera") from None

    def delete(self, folder: str, name: str):
        self._card.pop(name, None)

    def config(self) -> dict:
        return {"model": "domesim simulated camera", "profile": self.profile, "format": self.file_format,
                "stack": str(self.stack.root), "gain": self.gain, "read_noise": self.read_noise}

    def settings(self) -> list[Setting]:
        return [Setting(path, label, "choice", self._settings[path], choices)
                for path, label, choices, _ in SIM_SETTINGS]

    def apply_settings(self, values: dict) -> dict[str, object]:
        self._check_plugged()
        wanted = resolve(self.settings(), values)
        self._settings.update(wanted)
        self.file_format = FORMATS[self._settings["imgsettings/imageformat"]]
        return {path: self._settings[path] for path in wanted}

    @property
    def exposure_gain(self) -> float:
        """A flash frame's brightness against ISO 100 at f/8: ISO / 100 times (8 / N)^2."""
        n = float(self._settings["capturesettings/aperture"][2:])
        return float(self._settings["imgsettings/iso"]) / 100.0 * (8.0 / n) ** 2

    def place(self, stack: Stack):
        """Another object in the dome: replay `stack` from the next exposure on."""
        shape = stack.shape()
        self._cache = {}
        self._preview_base = None
        self.stack, self._shape = stack, shape

    # -------------------------------------------------------------- live view
    PREVIEW_WIDTH = 1024          # live view's width at most, as a camera's is smaller than its photographs
    PREVIEW_LAMPS = 8             # lamps whose mean stands for the light to frame by

    ROOM_LIGHT = 0.02             # the live view's light with the modelling light off (the room's, through the skirt)

    defocus_px = 0.0              # the live view's blur (Gaussian sigma, pixels of the full frame): the focus ring
    modlight = 0                  # the modelling light's level, %: from the simulator's trace while the camera runs

    def preview(self) -> bytes:
        """A live-view frame: the object under the modelling light at its level (a diffuse light: the mean of a few
        lamps spread over the dome) plus the room's light, as bright as ISO and aperture make it, at most
        PREVIEW_WIDTH wide, blurred by defocus_px, with sensor noise; JPEG."""
        from scipy import ndimage

        self._check_plugged()
        base, factor = self._preview_image()
        light = (self.ROOM_LIGHT + (1 - self.ROOM_LIGHT) * self.modlight / 100.0) * self.exposure_gain
        img = base * np.float32(light)
        if self.defocus_px > 0:
            sigma = self.defocus_px / factor
            img = ndimage.gaussian_filter(img, (sigma, sigma, 0), mode="nearest")
        # read noise: one field drawn per object, moved by a random offset each frame (fresh draws took half a
        # frame's time at 1024 x 680)
        rng = np.random.default_rng()
        if self._preview_noise is None or self._preview_noise.shape != img.shape:
            self._preview_noise = rng.standard_normal(img.shape, dtype=np.float32) * np.float32(self.read_noise)
        dy, dx = rng.integers(0, img.shape[0]), rng.integers(0, img.shape[1])
        noisy = np.roll(self._preview_noise, (dy, dx), axis=(0, 1))
        noisy += img
        np.clip(noisy, 0, 1, out=noisy)
        noisy *= np.float32(_PREVIEW_CODES - 1)
        srgb = _PREVIEW_SRGB[noisy.astype(np.uint16)]          # (sRGB through a 12-bit table: 5x the power law)
        fd, path = tempfile.mkstemp(suffix=".jpg", dir=_SCRATCH)
        os.close(fd)
        try:
            write_image(Path(path), srgb, "uint8", {"Compression": "jpeg:90"}, durable=False)
            return Path(path).read_bytes()
        finally:
            Path(path).unlink(missing_ok=True)

    def _preview_image(self) -> tuple[np.ndarray, int]:
        """(the sharp live-view image, the factor it is reduced by), made once per object."""
        if self._preview_base is None:
            lamps = self.stack.lamp_indices
            pick = lamps[::max(1, len(lamps) // self.PREVIEW_LAMPS)][:self.PREVIEW_LAMPS]
            img = np.mean([self._lamp_image(lamp) for lamp in pick], axis=0).astype(np.float32)
            img *= np.float32(0.5 / max(float(np.percentile(img, 99)), 1e-6))      # (exposed for the live view)
            factor = max(1, -(-img.shape[1] // self.PREVIEW_WIDTH))
            h, w = img.shape[0] // factor * factor, img.shape[1] // factor * factor
            img = img[:h, :w].reshape(h // factor, factor, w // factor, factor, 3).mean(axis=(1, 3))
            self._preview_base = (np.ascontiguousarray(img, dtype=np.float32), factor)
        return self._preview_base

    # -------------------------------------------------------------- rendering
    def _lamp_image(self, lamp: int) -> np.ndarray | None:
        if lamp not in self._cache:
            try:
                i = self.stack.lamp_indices.index(lamp)
            except ValueError:
                return None
            self._cache[lamp] = self.stack.read(i)
            full = self._cache[lamp] >= SOURCE_FULL
            self._saturated[lamp] = full if full.any() else None
        return self._cache[lamp]

    def render(self, record: dict) -> np.ndarray:
        """The linear image (H, W, 3) for one exposure record."""
        h, w = self._shape
        img = np.zeros((h, w, 3), np.float32)
        full = None                       # the recording's values at full scale, in every lamp lit
        for lamp, fraction in record["lamps"].items():
            src = self._lamp_image(int(lamp))
            if src is not None:
                img += np.float32(fraction * self.gain * self.exposure_gain) * src
                sat = self._saturated.get(int(lamp))
                if sat is not None and fraction > 0:
                    full = sat if full is None else full | sat
        shot = record["shot"]
        img = self._finish(img, shot)
        if full is not None:
            if self.drift and shot >= self.drift.frame:
                full = shift_image(full.astype(np.float32), self.drift.dx, -self.drift.dy) > 0.5
            img[full] = 1.0
        return img

    def _finish(self, img: np.ndarray, shot: int) -> np.ndarray:
        """The room's light, camera motion, sensor noise and saturation on a frame's light."""
        if self.room_light is not None and self.room_light.at(shot) > 0:
            if self._room is None:
                self._room = np.mean([self._lamp_image(k) for k in self.stack.lamp_indices], axis=0, dtype=np.float32)
            img += np.float32(self.room_light.at(shot) * self.gain * self.exposure_gain) * self._room
        if self.drift and shot >= self.drift.frame:
            img = shift_image(img, self.drift.dx, -self.drift.dy)  # dy is toward image top (dome frame)
        if self.full_well_e > 0 or self.read_noise > 0:
            rng = np.random.default_rng(self.seed * 100003 + shot)
            normal = rng.standard_normal(img.shape, dtype=np.float32)   # (numpy draws them without the GIL)
            _add_noise(img, normal, np.float32(1.0 / self.full_well_e if self.full_well_e > 0 else 0.0),
                       np.float32(self.read_noise ** 2))
            return img
        return np.clip(img, 0.0, 1.0)  # saturation

    def _encode(self, img: np.ndarray, shot: int) -> tuple[str, bytes]:
        suffix = {"tiff": "tif", "dng": "dng"}.get(self.file_format, "jpg")
        name = f"IMG_{shot:04d}.{suffix}"
        # Encoded through a scratch file, not synced: an fsync here waited up to 150 ms on a disk busy with the
        # session's own writes, and a real camera's file does not wait for the host's disk.
        with tempfile.TemporaryDirectory(dir=_SCRATCH) as tmp:
            path = Path(tmp) / name
            if self.file_format == "tiff":
                write_image(path, img, "uint16", {"compression": "none"}, durable=False)  # as cameras write TIFF
            elif self.file_format == "dng":
                from .dng import write_dng

                write_dng(path, img)                                         # raw: a 12-bit Bayer mosaic
            else:
                write_image(path, linear_to_srgb(img), "uint8", {"Compression": "jpeg:95"}, durable=False)
            return name, path.read_bytes()

    def _pull_plug(self):
        """The unplug fault strikes: calls fail until the replug, and a waiting host is told by an event."""
        self._unplug_reported = False  # before the window opens, so that a call which sees the window reports it
        self._unplugged_until = (time.monotonic() + self.unplug.replug_s
                                 if self.unplug.replug_s is not None else float("inf"))
        self._events.put(CameraEvent("unplugged"))

    def _run(self):
        restarts = 0
        exposed = writing = None  # when the last exposure record was seen; how long its camera took to write it
        while not self._stop.is_set():
            try:
                events = self._tail.new_events()
            except (OSError, json.JSONDecodeError):
                events = []
            if self._tail.restarts != restarts:
                # The simulator restarted (a replugged controller) before its camera model said "written": a
                # real camera, which the controller does not power, finishes writing those files regardless.
                restarts = self._tail.restarts
                while self._pending:
                    self._events.put(self._pending.pop(0))
            for e in events:
                if e["ev"] == "modlight":
                    self.modlight = e["level"]
                    continue
                if e["ev"] == "camera_ready" and self._pending:
                    if self._skip_ready:      # late-file fault: this file waits for the next one's
                        self._skip_ready = False
                        continue
                    # the camera has written the file: now it exists for the host
                    self._events.put(self._pending.pop(0))
                    self._delivered = time.monotonic()
                    if exposed is not None:
                        writing = self._delivered - exposed
                    continue
                if e["ev"] != "exposure":
                    continue
                shot = e["shot"]
                if self.unplug and shot == self.unplug.frame:
                    self._pull_plug()
                if self._unplugged_until is not None and self._unplugged_until > time.monotonic():
                    self.records.append(dict(e, file=None))  # taken, but lost to the host
                    continue
                name, data = self._encode(self.render(e), shot)
                self._skip_ready = self._skip_ready or shot == self.late_file
                self._card[name] = data
                self.records.append(dict(e, file=name))
                self._pending.append(CameraEvent("file_added", "/sim", name))
                exposed = time.monotonic()
            now = time.monotonic()
            if not events and not self._pending and now - self._delivered > 0.003:
                self._prefetch()
            if self._notify is not None:
                self._wait_notified(0.002)
                continue
            # Without the simulator's wake-ups, a file waiting for its camera_ready is looked for often: the
            # host's wait for it is the camera's delivery time (at 2 ms, a millisecond a frame on average that a
            # real camera does not take; at 0.5 ms, a quarter). From a millisecond before it is due (as long after
            # its exposure as the last file came after its own), every 0.1 ms; before that, every 0.5 ms, which
            # costs the host's threads less of the GIL while they verify.
            due = writing is not None and exposed is not None and now > exposed + writing - 0.001
            time.sleep((0.0001 if due else 0.0005) if self._pending else 0.002)

    def _wait_notified(self, timeout: float):
        """Until the simulator writes to the notify FIFO (an exposure or camera_ready in the trace), at most
        `timeout` s (the trace is read then anyway: a restarted simulator, the idle prefetch); its bytes drained."""
        ready, _, _ = select.select([self._notify], [], [], timeout)
        if ready:
            try:
                while os.read(self._notify, 4096):
                    pass
            except BlockingIOError:
                pass

    def _prefetch(self):
        """Decode one more of the stack's images while the camera is idle (not between a file's delivery and the
        host's answer to it): read at the exposure, the decoding made the files of a 55 ms camera late."""
        for lamp in self.stack.lamp_indices:
            if lamp not in self._cache:
                self._lamp_image(lamp)
                return


def attach(endpoint: str | Path, stack: Stack | None = None, **options) -> SimulatedCamera:
    """The camera of a simulated dome started elsewhere (`dome sim`): endpoint is its folder (holding sim.json)."""
    from ..stack import open_stack

    desc = json.loads((Path(endpoint) / "sim.json").read_text())
    control = Path(desc["control"])

    def trigger():
        with open(control, "w") as fifo:
            fifo.write("trigger\n")

    if stack is None:
        if not desc.get("stack"):
            raise CameraError(f"the simulated dome at {endpoint} replays no stack: start it with --stack")
        stack = open_stack(desc["stack"])
    drift = Drift(**desc["drift"]) if desc.get("drift") else None
    unplug = Unplug(**desc["unplug"]) if desc.get("unplug") else None
    room = RoomLight(**desc["room_light"]) if desc.get("room_light") else None
    return SimulatedCamera(desc["trace"], trigger, stack, profile=desc["camera"], drift=drift, unplug=unplug,
                           late_file=desc.get("late_file"), room_light=room, notify_path=desc.get("camera_notify"),
                           **options)
