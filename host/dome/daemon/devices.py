"""The devices domed owns: the controller link (found by port or USB id, reopened when its port goes away), the
camera, the host's GPIO lines, and on the simulated dome the simulator and its stack."""
from __future__ import annotations

import logging

from .errors import NOT_AVAILABLE, RpcError

log = logging.getLogger("domed")


class Devices:
    """The controller link and the camera, opened once and kept."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.sim = None
        self.link = None
        self.camera = None
        self.identity: dict = {}
        self.port_spec = None
        self.port_path: str | None = None
        from ..gpio import HostLines

        self.lines = HostLines()           # the host's GPIO lines ([gpio]); none by default
        self.stack = None
        self.camera_file = None            # the configured camera file's model, read once at start
        self._camera_config: dict | None = None     # the camera's configuration as last read

    def open(self):
        from ..ports import PortError, PortSpec, open_controller

        if self.cfg.gpio:
            from ..gpio import GpioConfig, GpioError, GpiodLines

            try:
                self.lines = GpiodLines(GpioConfig.from_dict(self.cfg.gpio))
            except GpioError as exc:
                raise SystemExit(f"domed: [gpio]: {exc}") from None

        if self.cfg.camera_model_file:
            from ..calibration.camera import CameraCalibrationError, load_camera_file

            try:
                self.camera_file = load_camera_file(self.cfg.camera_model_file)
            except CameraCalibrationError as exc:
                raise SystemExit(f"domed: {exc} ([camera] model in the config)") from None

        port = self.cfg.controller_port
        if port == "sim":
            from ..sim import DomeSim
            from ..stack import open_stack

            self.stack = open_stack(self.cfg.sim_stack) if self.cfg.sim_stack else None
            self.sim = DomeSim(faults=self.cfg.sim_faults, stack=self.cfg.sim_stack).start()
            port = self.sim.port          # (its stable link, like /dev/dome: a restarted simulator keeps it)
        try:
            self.port_spec = PortSpec.parse(port, self.cfg.controller_board_id)
            self.link, self.identity, self.port_path = open_controller(self.port_spec)
        except PortError as exc:
            raise SystemExit(f"domed: {exc}") from None
        log.info("controller on %s: %s", self.port_path, self.identity)
        cam = self.cfg.camera
        if self.sim is not None and cam == "gphoto2":
            cam = f"sim:{self.sim.endpoint}"
        if cam.startswith("sim:"):
            from ..camera.simulated import attach

            self.camera = attach(cam[4:], self.stack)
        elif cam == "gphoto2":
            from ..camera.gphoto import GPhotoCamera

            self.camera = GPhotoCamera()
        else:
            raise RpcError(NOT_AVAILABLE, f"unknown camera backend {cam!r} (gphoto2, or sim:ENDPOINT)")
        self.camera.open()

    def read_camera_config(self) -> dict:
        """The camera's full configuration, read now (and kept for camera_status); CameraError when it cannot be."""
        self._camera_config = self.camera.config()      # (the backend lets one thread in at a time)
        return self._camera_config

    def camera_status(self, capturing: bool) -> dict | None:
        """The camera as `status` shows it: the summary of its configuration (camera.base.config_summary; the whole
        of it is camera.config.get's and the session record's). While a session captures, the one last read: the
        camera is the session's then, and a status poll must not talk to it between a trigger and its file. A
        camera that cannot be read is said ({"problem": why}), not raised: the rest of the status still answers."""
        from ..camera import CameraError
        from ..camera.base import config_summary

        if self.camera is None:
            return None
        if capturing:
            if self._camera_config is None:
                return {"problem": "not read yet: a session is capturing"}
            return config_summary(self._camera_config)
        try:
            return config_summary(self.read_camera_config())
        except CameraError as exc:
            return {"problem": str(exc)}

    def light_geometry(self, calibration: dict | None) -> tuple[list[int], dict, dict | None, dict | None]:
        """Lamps of the sequence with their directions, positions (mm) and (R, G, B) gains: from the calibration in
        force; without one, the simulated stack's geometry (the simulator's nominal dome)."""
        if calibration is not None:
            good = [r for r in calibration["lamps"] if r["ok"]]
            return ([r["lamp"] for r in good], {r["lamp"]: r["direction"] for r in good},
                    {r["lamp"]: r["position_mm"] for r in good},
                    {r["lamp"]: r["gain"] for r in good if r.get("gain")} or None)
        if self.stack is None:
            raise RpcError(NOT_AVAILABLE, "no lamp calibration is in force: calibrate the lamps first (`dome "
                                          "calibrate` with the sphere target in the dome; see calibration/README.md)")
        s = self.stack
        dirs = {im.lamp: s.lamp(im.lamp).direction.tolist() for im in s.images}
        pos = s.positions_mm()
        return s.lamp_indices, dirs, ({im.lamp: p.tolist() for im, p in zip(s.images, pos)} if pos is not None
                                      else None), None

    def nominal_geometry(self) -> tuple[list[int], dict, dict]:
        """Every lamp at its design position (the starting point of a first calibration)."""
        from ..nominal import DomeGeometry

        pos = DomeGeometry().nominal_positions()
        return (list(range(len(pos))), {k: (p / (p @ p) ** 0.5).tolist() for k, p in enumerate(pos)},
                {k: p.tolist() for k, p in enumerate(pos)})

    def camera_model(self, calibration: dict | None = None) -> dict | None:
        """Pinhole intrinsics, distortion and pose of the camera (for near-light fitting and calibration): the
        camera file if configured, else the simulated stack's camera, else the lamp calibration's."""
        if self.camera_file:
            return self.camera_file
        if self.stack is not None and self.stack.camera:
            return self.stack.camera
        return (calibration or {}).get("camera") or None

    def place(self, stack_path: str):
        """Simulated dome only: put another object in it (its camera replays that stack from now on)."""
        from ..stack import open_stack

        stack = open_stack(stack_path)
        self.camera.place(stack)
        self.stack = stack

    def reconnect(self, timeout: float):
        """Open the controller again after its port went away (unplugged, powered off, a USB reset): the port is
        found again from the configuration (a USB id may come back under another name) and re-identified."""
        from ..ports import PortError, reopen

        old = self.link
        if old is not None:
            old.close()
            try:
                old.port.close()
            except Exception:  # the port is gone already
                pass
        try:
            self.link, self.identity, self.port_path = reopen(self.port_spec, timeout=timeout / 2)
        except PortError:
            # Still nothing: a wedged board answers after a reset, if a host line is wired to its RESET pin.
            if not self.lines.reset_controller():
                raise
            log.warning("controller silent: pulsed its reset line")
            self.link, self.identity, self.port_path = reopen(self.port_spec, timeout=timeout / 2)
        log.warning("controller back on %s (boot %s, reset cause %s)", self.port_path, self.identity["boot_id"],
                    self.identity.get("reset_cause"))
        return self.link

    def close(self):
        for closer in (getattr(self.camera, "close", None), getattr(self.link, "close", None), self.lines.close):
            if closer:
                try:
                    closer()
                except Exception:  # closing what is already gone
                    pass
        if self.sim:
            self.sim.stop()
