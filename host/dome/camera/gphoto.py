"""Real cameras through python-gphoto2 (libgphoto2): event-driven, bounded retries on "busy", re-init after an
unplug, capture target set and checked, full configuration dumped for the session record.

Tested against libgphoto2's own virtual PTP camera (the `vusb` port driver shipped in the python-gphoto2 wheel:
`IOLIBS=<wheel>/libgphoto2/vusb`, `VCAMERADIR=<folder with DCIM/>`), which behaves like a PTP camera on USB.
"""
from __future__ import annotations

import functools
import threading
import time

from .base import Camera, CameraError, CameraEvent, CameraUnplugged, Setting, resolve

# libgphoto2 error codes that mean "the camera is not there any more"
_GONE = {-52, -7, -53, -105, -1}   # USB find failed, I/O, USB claim, unknown model (re-enumerated), generic
_BUSY = -110                       # GP_ERROR_CAMERA_BUSY ("PTP Device Busy")


def _one_at_a_time(method):
    """The method holds the camera's lock: libgphoto2 must not be entered for one camera from two threads (the
    capture thread, a live-view stream and the socket's workers all reach it)."""
    @functools.wraps(method)
    def locked(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)
    return locked


class GPhotoCamera(Camera):
    name = "gphoto2"

    def __init__(self, *, capture_target: str | None = "Memory card", busy_retries: int = 10,
                 busy_wait_s: float = 0.1, usb_reset=None):
        """usb_reset(port): resets the USB device at a libgphoto2 port ("usb:001,005"); by default pyusb's
        (dome.camera.usbreset.reset_port)."""
        import gphoto2 as gp

        from .usbreset import reset_port

        self.gp = gp
        self.usb_reset = usb_reset or reset_port
        self.port_path: str | None = None      # where the camera was last opened (libgphoto2's port name)
        self.capture_target = capture_target
        self.busy_retries, self.busy_wait_s = busy_retries, busy_wait_s
        self.camera = None
        self._lock = threading.RLock()

    # ------------------------------------------------------------------ helpers
    def _retry(self, what: str, fn, *args):
        """Run a gphoto2 call, retrying while the camera says it is busy; map "gone" to CameraUnplugged."""
        for attempt in range(self.busy_retries + 1):
            try:
                return fn(*args)
            except self.gp.GPhoto2Error as exc:
                if exc.code == _BUSY and attempt < self.busy_retries:
                    time.sleep(self.busy_wait_s * (attempt + 1))
                    continue
                if exc.code in _GONE:
                    self.camera = None
                    raise CameraUnplugged(f"the camera went away during {what} ({exc}): check its USB cable "
                                          "and power; it will be re-opened when it is back") from None
                raise CameraError(f"camera {what} failed: {exc}") from None
        raise CameraError(f"camera {what}: still busy after {self.busy_retries} retries")

    def _ensure(self):
        if self.camera is None:
            self.open()

    # ------------------------------------------------------------------ Camera
    @_one_at_a_time
    def open(self):
        gp = self.gp
        cam = gp.Camera()
        try:
            cam.init()
        except gp.GPhoto2Error as exc:
            if exc.code in _GONE or exc.code == -105:
                raise CameraUnplugged(f"no camera found ({exc}): connect it by USB and switch it on") from None
            raise CameraError(f"the camera could not be opened: {exc}") from None
        self.camera = cam
        try:
            self.port_path = cam.get_port_info().get_path()
        except gp.GPhoto2Error:
            pass
        if self.capture_target:
            self._set_config("capturetarget", self.capture_target)

    def _set_config(self, name: str, value: str):
        cfg = self._retry("reading its configuration", self.camera.get_config)
        try:
            widget = cfg.get_child_by_name(name)
        except self.gp.GPhoto2Error:
            return  # this camera has no such setting
        choices = [widget.get_choice(i) for i in range(widget.count_choices())]
        if value not in choices:
            raise CameraError(f"the camera's {name} cannot be {value!r}; it offers {choices}")
        widget.set_value(value)
        self._retry(f"setting {name}", self.camera.set_config, cfg)
        back = self._retry("reading its configuration", self.camera.get_config).get_child_by_name(name).get_value()
        if back != value:
            raise CameraError(f"the camera did not take {name} = {value!r} (it reports {back!r})")

    @_one_at_a_time
    def close(self):
        if self.camera is not None:
            try:
                self.camera.exit()
            except self.gp.GPhoto2Error:
                pass
            self.camera = None

    @_one_at_a_time
    def reset_usb(self) -> str | None:
        """Close the camera and reset its USB device (the port it was last opened on); the next call opens it."""
        from .usbreset import UsbResetError

        if not self.port_path or not self.port_path.startswith("usb:"):
            return None
        self.close()
        try:
            return self.usb_reset(self.port_path)
        except UsbResetError as exc:
            raise CameraError(f"the camera could not be reset: {exc}") from None

    @_one_at_a_time
    def trigger(self):
        self._ensure()
        self._retry("release", self.camera.trigger_capture)

    @_one_at_a_time
    def wait_for_event(self, timeout: float) -> CameraEvent:
        self._ensure()
        gp = self.gp
        deadline = time.monotonic() + timeout
        while True:
            left = max(0, int(1000 * (deadline - time.monotonic())))
            kind, data = self._retry("waiting for an event", self.camera.wait_for_event, left)
            if kind == gp.GP_EVENT_FILE_ADDED:
                return CameraEvent("file_added", data.folder, data.name)
            if kind == gp.GP_EVENT_CAPTURE_COMPLETE:
                return CameraEvent("capture_complete")
            if kind == gp.GP_EVENT_TIMEOUT or time.monotonic() >= deadline:
                return CameraEvent("timeout")

    @_one_at_a_time
    def download(self, folder: str, name: str) -> bytes:
        self._ensure()
        f = self._retry(f"download of {name}", self.camera.file_get, folder, name, self.gp.GP_FILE_TYPE_NORMAL)
        return bytes(f.get_data_and_size())

    @_one_at_a_time
    def preview(self) -> bytes:
        """A live-view frame (libgphoto2's capture_preview), JPEG as the camera sends it."""
        self._ensure()
        try:
            f = self.camera.capture_preview()
        except self.gp.GPhoto2Error as exc:
            if exc.code == self.gp.GP_ERROR_NOT_SUPPORTED:
                raise CameraError(f"this camera (or its libgphoto2 driver) has no live view: {exc}") from None
            raise CameraError(f"live view failed: {exc}") from None
        return bytes(f.get_data_and_size())

    @_one_at_a_time
    def delete(self, folder: str, name: str):
        self._ensure()
        self._retry(f"deletion of {name}", self.camera.file_delete, folder, name)

    def _widgets(self, cfg) -> list:
        """[(path, widget)] of every leaf of the configuration tree cfg."""
        out = []

        def walk(widget, prefix=""):
            for i in range(widget.count_children()):
                child = widget.get_child(i)
                path = f"{prefix}{child.get_name()}"
                if child.count_children():
                    walk(child, path + "/")
                else:
                    out.append((path, child))
        walk(cfg)
        return out

    def _setting(self, path: str, w) -> Setting | None:
        gp = self.gp
        kind = {gp.GP_WIDGET_TEXT: "text", gp.GP_WIDGET_RANGE: "range", gp.GP_WIDGET_TOGGLE: "toggle",
                gp.GP_WIDGET_RADIO: "choice", gp.GP_WIDGET_MENU: "choice", gp.GP_WIDGET_DATE: "date"}.get(w.get_type())
        if kind is None:                                # (buttons, windows: nothing to read or set)
            return None
        try:
            value = w.get_value()
        except gp.GPhoto2Error:
            return None
        choices = tuple(w.get_choice(i) for i in range(w.count_choices())) if kind == "choice" else ()
        return Setting(path, w.get_label(), kind, value, choices, tuple(w.get_range()) if kind == "range" else None,
                       bool(w.get_readonly()))

    @_one_at_a_time
    def settings(self) -> list[Setting]:
        self._ensure()
        cfg = self._retry("reading its configuration", self.camera.get_config)
        return [s for s in (self._setting(p, w) for p, w in self._widgets(cfg)) if s is not None]

    @_one_at_a_time
    def apply_settings(self, values: dict) -> dict[str, object]:
        """Every value checked against its widget first (resolve), then all set in one set_config, then read back:
        a value the camera did not take is an error naming it."""
        self._ensure()
        cfg = self._retry("reading its configuration", self.camera.get_config)
        widgets = dict(self._widgets(cfg))
        settings = [s for s in (self._setting(p, w) for p, w in widgets.items()) if s is not None]
        wanted = resolve(settings, values)
        for path, value in wanted.items():
            widgets[path].set_value(value)
        self._retry("setting " + ", ".join(wanted), self.camera.set_config, cfg)
        now = {s.name: s.value for s in self.settings()}
        for path, value in wanted.items():
            if str(now.get(path)) != str(value):
                raise CameraError(f"the camera did not take {path} = {value!r} (it reports {now.get(path)!r})")
        return {path: now[path] for path in wanted}

    @_one_at_a_time
    def config(self) -> dict:
        """Every setting the camera reports, as {"section/name": value}, plus its summary."""
        self._ensure()
        out = {}
        for path, widget in self._widgets(self._retry("reading its configuration", self.camera.get_config)):
            try:
                out[path] = widget.get_value()
            except self.gp.GPhoto2Error:
                pass
        out["summary"] = str(self._retry("reading its summary", self.camera.get_summary).text)
        return out
