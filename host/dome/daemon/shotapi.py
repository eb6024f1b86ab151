"""The shot set-up methods of the socket API (docs/api.md): live view and focus figure, the camera's settings and
presets, the modelling light, the exposure check. Registered in api.METHODS like every method."""
from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

from .api import LAMP_COUNT, method
from .errors import BUSY, INTERNAL, INVALID_PARAMS, NOT_AVAILABLE, NOT_FOUND, RpcError
from .params import REQUIRED, Param, ParamError, boolean, lamp_list, list_of, number, text, whole

log = logging.getLogger("domed")

@method("camera.preview",
        box=Param(list_of(whole(0, 1 << 16), 4, 4, "box must be [x0, y0, x1, y1], pixels of the live view"), None),
        reset=Param(boolean, False))
def camera_preview(d, box, reset):
    """One live-view frame (JPEG, base64) and the focus figure of its box (default: the centre), with the best
    since the last reset. Refused while a session captures (the live view stops when one starts)."""
    import base64

    from ..camera import CameraError
    from ..focus import centre_box, sharpness
    from ..stack import read_image_bytes

    cam = _camera(d, "no live view until it has ended")
    try:
        data = cam.preview()
    except CameraError as exc:
        raise RpcError(NOT_AVAILABLE, str(exc)) from None
    img = read_image_bytes(data, ".jpg")
    H, W = img.shape[:2]
    region = tuple(box) if box else centre_box(W, H)
    try:
        figure = sharpness(img, region)
    except ValueError as exc:
        raise RpcError(INVALID_PARAMS, str(exc)) from None
    if reset:
        d.focus.reset()
    out = {"width": W, "height": H, "box": list(region), "sharpness": round(figure, 6),
           "best": round(d.focus.update(figure), 6)}
    d.publish(dict(out, ev="focus"))
    return dict(out, jpeg=base64.b64encode(data).decode())


def _camera(d, action: str):
    """The open camera; refused while a session captures (the camera is the session's then), saying `action`."""
    if d.current:
        raise RpcError(BUSY, f"session {d.current['session']} is capturing: {action}")
    if d.devices.camera is None:
        raise RpcError(NOT_AVAILABLE, "no camera is open")
    return d.devices.camera


def _camera_call(fn, *args):
    from ..camera import CameraError

    try:
        return fn(*args)
    except CameraError as exc:
        raise RpcError(INVALID_PARAMS, str(exc)) from None


def _setting_values(name, v):
    if not isinstance(v, dict) or not v or len(v) > 200 or not all(
            isinstance(k, str) and isinstance(x, (str, int, float)) and not isinstance(x, bool) for k, x in v.items()):
        raise ParamError(f"{name} must be an object of settings, {{name: value}} (text or numbers, 1 to 200)")
    return v


PRESETS_FILE = "camera-presets.json"        # in the sessions folder: the presets saved through the API


def _saved_presets(d) -> dict:
    import json

    path = Path(d.cfg.sessions_dir) / PRESETS_FILE
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as exc:
        raise RpcError(INTERNAL, f"{path}: cannot read the saved presets ({exc}): remove or fix it") from None


@method("camera.config.get")
def camera_config_get(d):
    """Every setting of the camera: [{name, label, kind, value, choices, range, readonly}]."""
    cam = _camera(d, "read the camera's settings when it has ended")
    return [s.as_dict() for s in _camera_call(cam.settings)]


@method("camera.config.set", values=Param(_setting_values, REQUIRED))
def camera_config_set(d, values):
    """Set {name or path: value}; every value checked against the camera's own widget first: a bad one is refused
    by name with what it allows, and nothing changes."""
    cam = _camera(d, "change the camera's settings when it has ended")
    return {"set": _camera_call(cam.apply_settings, values)}


@method("camera.presets")
def camera_presets(d):
    """The named presets: [camera.presets.NAME] of domed.toml, and those saved through the API."""
    saved = _saved_presets(d)
    return {**{k: {"settings": v, "source": "config"} for k, v in d.cfg.camera_presets.items()},
            **{k: {"settings": v, "source": "saved"} for k, v in saved.items()}}


PRESET = Param(text(64, non_empty=True, rule="preset must be a name of 1 to 64 characters"), REQUIRED)


@method("camera.preset.save", preset=PRESET)
def camera_preset_save(d, preset):
    """The camera's current choice and range settings (those it lets the host set) saved as preset `name`."""
    from ..atomic import atomic_write_json

    cam = _camera(d, "save a preset when it has ended")
    if preset in d.cfg.camera_presets:
        raise RpcError(INVALID_PARAMS, f"preset {preset!r} is defined in domed.toml: save under another name")
    settings = {s.name: s.value for s in _camera_call(cam.settings)
                if s.kind in ("choice", "range") and not s.readonly}
    saved = _saved_presets(d)
    saved[preset] = settings
    atomic_write_json(Path(d.cfg.sessions_dir) / PRESETS_FILE, saved)
    return {"saved": preset, "settings": len(settings)}


@method("camera.preset.apply", preset=PRESET)
def camera_preset_apply(d, preset):
    presets = {**_saved_presets(d), **d.cfg.camera_presets}
    if preset not in presets:
        raise RpcError(NOT_FOUND, f"no preset {preset!r}; presets: {', '.join(sorted(presets)) or 'none'}")
    return dict(camera_config_set(d, presets[preset]), preset=preset)




# ---------------------------------------------------------------------------------------------- live view stream
@method("camera.liveview.start",
        fps=Param(number(0.5, 30, "fps must be a number from 0.5 to 30"), 10.0),
        box=Param(list_of(whole(0, 1 << 16), 4, 4, "box must be [x0, y0, x1, y1], pixels of the live view"), None),
        seconds=Param(number(1, 3600, "seconds must be a number from 1 to 3600"), 600.0))
def camera_liveview_start(d, fps, box, seconds):
    """Live view as `preview` events to every subscriber (JPEG and focus figure), at most `fps` a second, until
    camera.liveview.stop, `seconds` have passed, no client is subscribed any more, or a session starts; then a
    `preview_stopped` event says why."""
    _camera(d, "no live view until it has ended")
    d.liveview.start(lambda: camera_preview(d, box, False), fps, seconds)
    return {"streaming": True, "fps": fps, "seconds": seconds}


@method("camera.liveview.stop")
def camera_liveview_stop(d):
    return {"stopped": d.liveview.stop("stopped by a client")}


class LiveView:
    """The live-view stream's thread: one at a time; frames published as `preview` events."""

    def __init__(self, publish, subscribed, busy):
        self._publish, self._subscribed, self._busy = publish, subscribed, busy
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._reason = ""

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self, grab, fps: float, seconds: float):
        with self._lock:
            if self.running:
                self._stop.set()
                self._thread.join(timeout=5)
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._run, args=(grab, fps, seconds, self._stop),
                                            name="liveview", daemon=True)
            self._thread.start()

    def stop(self, reason: str) -> bool:
        """Stop the stream (True if one ran); its thread publishes `preview_stopped` with `reason`."""
        with self._lock:
            if not self.running:
                return False
            self._reason = reason
            self._stop.set()
            self._thread.join(timeout=5)
            return True

    def _run(self, grab, fps, seconds, stop):
        end, frame, reason = time.monotonic() + seconds, 0, f"{seconds:g} s passed"
        while not stop.is_set():
            t0 = time.monotonic()
            if t0 > end:
                break
            if self._busy():
                reason = "a session started"
                break
            if not self._subscribed():
                reason = "no client is watching"
                break
            try:
                out = grab()
            except RpcError as exc:
                reason = exc.message
                break
            self._publish(dict(out, ev="preview", frame=frame))
            frame += 1
            stop.wait(max(0.0, 1.0 / fps - (time.monotonic() - t0)))
        if stop.is_set():
            reason = self._reason
        self._publish({"ev": "preview_stopped", "reason": reason, "frames": frame})


# ---------------------------------------------------------------------------------------------- modelling light
_REFUSED = {
    "BAD_STATE": "a sequence is running on the controller: the modelling light stays off until it has ended",
    "ALARM_ACTIVE": "the controller is in alarm: clear it (close the dome; `dome status` says why), then try again",
    "INTERLOCK_OPEN": "the dome is open: close it to turn the modelling light on (or set the controller's "
                      "MODLIGHT_INTERLOCK setting to 0 to allow it with the dome open)",
    "UNKNOWN_MSG": "the controller's firmware has no modelling light: update it (`make firmware`, docs/hardware.md)",
}


def _controller(d):
    from ..controller import Controller

    link = d.devices.link
    if link is None or link.closed:
        raise RpcError(NOT_AVAILABLE, "the controller is not connected: check its USB cable (`dome status`)")
    return Controller(link)


def _modlight_call(d, fn):
    from ..protocol import ControllerError, LinkError

    try:
        state = fn()
    except ControllerError as exc:
        raise RpcError(BUSY if exc.code == "BAD_STATE" else NOT_AVAILABLE,
                       _REFUSED.get(exc.code, f"the controller refused: {exc}")) from None
    except LinkError as exc:
        raise RpcError(NOT_AVAILABLE, f"the controller did not answer ({exc}): check its USB cable") from None
    out = {"level": state.level, "remaining_s": state.remaining_s, "cause": state.cause}
    if out != d.modlight:
        d.modlight = out
        d.publish(dict(out, ev="modlight"))
    return out


@method("modlight.set", level=Param(whole(0, 100, "level must be a whole number of percent, 0 (off) to 100"),
                                    REQUIRED))
def modlight_set(d, level):
    """The modelling light at `level` % (0 = off), to frame and focus by. The firmware turns it off by itself when a
    sequence starts, after its timeout (MODLIGHT_TIMEOUT_S, 5 min by default) and when the dome opens."""
    if d.current and level:
        raise RpcError(BUSY, f"session {d.current['session']} is capturing: the modelling light stays off until it "
                             "has ended")
    ctl = _controller(d)
    return _modlight_call(d, lambda: ctl.modlight(level))


def session_starting(d):
    """Before a session takes the camera and the controller: the live view stops, and the modelling light goes off
    (the firmware would turn it off at the sequence's start anyway; here the clients are told first)."""
    d.liveview.stop("a session started")
    if d.modlight and d.modlight["level"]:
        try:
            _modlight_call(d, lambda: _controller(d).modlight(0))
        except RpcError as exc:
            log.warning("modelling light not turned off before the session: %s", exc.message)


@method("modlight.get")
def modlight_get(d):
    """{level, remaining_s, cause}: cause is what last set it (HOST) or turned it off (TIMEOUT, SEQUENCE,
    TEST_FIRE, INTERLOCK, ALARM)."""
    ctl = _controller(d)
    return _modlight_call(d, ctl.modlight_state)


# ---------------------------------------------------------------------------------------------- exposure check
@method("exposure.check", lamps=Param(lamp_list(LAMP_COUNT)))
def exposure_check(d, lamps):
    """Shoot a few representative lamps as real frames (by default the lowest, the highest and the intensity
    calibration's brightest) into a session of their own, and measure them: the `exposure_checked` event (and
    SESSION/exposure.json, exposure.png) carries per lamp the clipped share of the object, the percentiles of its
    linear light and the noise floor, and one recommendation with the camera settings that carry it out."""
    from .. import exposure
    from .api import available_lamps, queued
    from .jobqueue import Job

    if d.current or d.queue.current or d.pending:
        raise RpcError(BUSY, "a session is running or queued: check the exposure when the dome is idle")
    if d.devices.camera is None:
        raise RpcError(NOT_AVAILABLE, "no camera is open")
    available, dirs, _, gains = d.devices.light_geometry(d.calibration)
    where = "the calibration in force" if d.calibration else "the simulated dome's stack"
    chosen = available_lamps(lamps, available, where) if lamps else exposure.choose_lamps(
        {k: dirs[k] for k in available}, gains)
    job, = d.queue.add([Job(kind="exposure_check", object="exposure check", lamps=chosen)])
    return dict(queued(d, job), lamps=chosen)
