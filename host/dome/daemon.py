"""domed: the dome daemon. Owns the controller and the camera, runs capture sessions one at a time from a queue,
and serves JSON-RPC 2.0 over a Unix domain socket (access by file permission), one JSON message per line.
Methods are documented in docs/api.md.
"""
from __future__ import annotations

import argparse
import asyncio
import logging
import os
import socket as socketlib
import stat
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from .capture import CaptureEngine, CapturePolicy
from .jobqueue import Job, JobQueue
from .ownership import OwnedElsewhere, OwnerLock
from .protocol.table import TABLE
from .session import Session, SessionBusy, SessionError, lamp_ranges, slug
from .transport import Limits, RpcServer, error as _error, quiet_accept_errors

log = logging.getLogger("domed")

LAMP_COUNT = TABLE["protocol"]["lamp_count"]     # lamps a controller drives (protocol/messages.toml)
MAX_ID = 200                   # characters of a session id (a folder name: 15 of date, then the object's slug)
ON_RESTART = ("hold", "resume")
FOLDER_LOCK = ".domed.lock"    # in the sessions folder: held by the one daemon that works there
PARSE_ERROR, INVALID_REQUEST, METHOD_NOT_FOUND, INVALID_PARAMS, INTERNAL = -32700, -32600, -32601, -32602, -32603
BUSY, NOT_FOUND, DEVICE, UNAUTHORIZED, NOT_AVAILABLE = -32000, -32001, -32002, -32003, -32004
LOCAL_HOSTS = ("127.0.0.1", "::1", "localhost")


class RpcError(Exception):
    def __init__(self, code: int, message: str, data=None):
        super().__init__(message)
        self.code, self.message, self.data = code, message, data


@dataclass
class DaemonConfig:
    socket: str = "/run/dome/domed.sock"
    tcp: str | None = None                # "127.0.0.1:PORT": also serve TCP on localhost, token required
    token_file: str | None = None         # the token for TCP clients (one line)
    sessions_dir: str = "/var/lib/dome/sessions"
    controller_port: str = "/dev/dome"    # a path, "usb" (a known board's USB id), "usb:VID:PID[:SERIAL]", "sim"
    controller_board_id: int | None = None  # with several domes on one computer: the controller's BOARD_ID
    reconnect_s: float = 30.0             # how long to wait for a controller whose port went away to come back
    camera: str = "gphoto2"               # or "sim:ENDPOINT" (a simulated dome's camera)
    sim_stack: str | None = None          # with controller_port = "sim": start a simulated dome replaying this
    sim_faults: list = field(default_factory=list)
    calibration_file: str | None = None    # the lamp calibration in force (default: the calibrations folder's)
    calibrations_dir: str = "/var/lib/dome/calibrations"
    camera_model_file: str | None = None   # camera intrinsics and pose (dome camera-calibrate)
    policy: CapturePolicy = field(default_factory=CapturePolicy)
    fit_after_capture: bool = True        # fit every completed session into SESSION/fit (maps, previews, report)
    modbus: str | None = None             # "HOST:PORT": serve the Modbus TCP register map there (docs/modbus.md)
    gpio: dict | None = None              # [gpio]: host lines (dome.gpio.GpioConfig), on an SBC host
    fit_params: dict = field(default_factory=dict)
    on_restart: str = "hold"              # a session interrupted by a crash: "hold" the queue for the operator,
                                          # or "resume" it first thing
    modbus_allow_remote: bool = False     # Modbus has no authentication: non-local addresses only if set
    notify: dict = field(default_factory=dict)   # [notify] (dome.notify.NotifyConfig)

    @classmethod
    def load(cls, path: str | Path) -> "DaemonConfig":
        """A TOML file; see docs/domed.toml for every key with its default."""
        with open(path, "rb") as f:
            t = tomllib.load(f)
        cfg = cls()
        cfg.socket = t.get("daemon", {}).get("socket", cfg.socket)
        cfg.tcp = t.get("daemon", {}).get("tcp") or cfg.tcp
        cfg.modbus = t.get("modbus", {}).get("listen") or cfg.modbus
        cfg.modbus_allow_remote = t.get("modbus", {}).get("allow_remote", False)
        if not isinstance(cfg.modbus_allow_remote, bool):
            raise ValueError(f"{path}: [modbus] allow_remote = {cfg.modbus_allow_remote!r}: true or false")
        cfg.on_restart = t.get("daemon", {}).get("on_restart", cfg.on_restart)
        if cfg.on_restart not in ON_RESTART:
            raise ValueError(f"{path}: [daemon] on_restart = {cfg.on_restart!r}: \"hold\" (the queue waits for the "
                             "operator after a crash) or \"resume\" (the interrupted session goes on first)")
        if t.get("notify"):
            from .notify import NotifyConfig
            try:
                NotifyConfig.from_dict(t["notify"])
            except (ValueError, TypeError) as exc:
                raise ValueError(f"{path}: [notify]: {exc}") from None
            cfg.notify = dict(t["notify"])
        if t.get("gpio"):
            from .gpio import GpioConfig
            try:
                GpioConfig.from_dict(t["gpio"])
            except (ValueError, TypeError) as exc:
                raise ValueError(f"{path}: {exc}") from None
            cfg.gpio = dict(t["gpio"])
        cfg.token_file = t.get("daemon", {}).get("token_file") or cfg.token_file
        cfg.sessions_dir = t.get("sessions", {}).get("dir", cfg.sessions_dir)
        cfg.controller_port = t.get("controller", {}).get("port", cfg.controller_port)
        cfg.controller_board_id = t.get("controller", {}).get("board_id", cfg.controller_board_id)
        cfg.reconnect_s = float(t.get("controller", {}).get("reconnect_s", cfg.reconnect_s))
        cfg.camera = t.get("camera", {}).get("backend", cfg.camera)
        cfg.sim_stack = t.get("sim", {}).get("stack", cfg.sim_stack)
        cfg.sim_faults = t.get("sim", {}).get("faults", cfg.sim_faults)
        cfg.calibration_file = t.get("calibration", {}).get("file") or cfg.calibration_file
        cfg.calibrations_dir = t.get("calibration", {}).get("dir", cfg.calibrations_dir)
        cfg.camera_model_file = t.get("camera", {}).get("model") or cfg.camera_model_file
        for k, v in t.get("capture", {}).items():
            if not hasattr(cfg.policy, k) or k == "verify":
                raise ValueError(f"{path}: unknown [capture] key {k!r}")
            setattr(cfg.policy, k, v)
        if not isinstance(cfg.policy.check_shot_every, int) or cfg.policy.check_shot_every < 0:
            raise ValueError(f"{path}: [capture] check_shot_every = {cfg.policy.check_shot_every!r}: a whole number "
                             "of frames, 0 for none but one at the end when a frame's reading is in doubt")
        reserve = cfg.policy.reserve_bytes
        if isinstance(reserve, bool) or not isinstance(reserve, int) or reserve < 0:
            raise ValueError(f"{path}: [capture] reserve_bytes = {reserve!r}: bytes to keep free beyond what a "
                             "session needs (a whole number, 0 or more)")
        cycle = cfg.policy.camera_cycle_s
        if cycle is not None and (isinstance(cycle, bool) or not isinstance(cycle, (int, float)) or cycle <= 0):
            raise ValueError(f"{path}: [capture] camera_cycle_s = {cycle!r}: the camera's release-to-ready time in "
                             "seconds (a positive number), or leave it out")
        fit = dict(t.get("fit", {}))
        cfg.fit_after_capture = bool(fit.pop("after_capture", cfg.fit_after_capture))
        from .fit.params import FitParams
        try:
            FitParams.from_dict(fit)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{path}: [fit]: {exc}") from None
        cfg.fit_params = fit
        for k, v in t.get("verify", {}).items():
            if not hasattr(cfg.policy.verify, k):
                raise ValueError(f"{path}: unknown [verify] key {k!r}")
            setattr(cfg.policy.verify, k, tuple(v) if k == "fiducial_box" else v)
        try:
            cfg.policy.verify.validate()
        except ValueError as exc:
            raise ValueError(f"{path}: [verify]: {exc}") from None
        return cfg


class Devices:
    """The controller link and the camera, opened once and kept."""

    def __init__(self, cfg: DaemonConfig):
        self.cfg = cfg
        self.sim = None
        self.link = None
        self.camera = None
        self.identity: dict = {}
        self.port_spec = None
        self.port_path: str | None = None
        from .gpio import HostLines

        self.lines = HostLines()           # the host's GPIO lines ([gpio]); none by default
        self.stack = None
        self.camera_file = None            # the configured camera file's model, read once at start

    def open(self):
        from .ports import PortError, PortSpec, open_controller

        if self.cfg.gpio:
            from .gpio import GpioConfig, GpioError, GpiodLines

            try:
                self.lines = GpiodLines(GpioConfig.from_dict(self.cfg.gpio))
            except GpioError as exc:
                raise SystemExit(f"domed: [gpio]: {exc}") from None

        if self.cfg.camera_model_file:
            from .calibration.camera import CameraCalibrationError, load_camera_file

            try:
                self.camera_file = load_camera_file(self.cfg.camera_model_file)
            except CameraCalibrationError as exc:
                raise SystemExit(f"domed: {exc} ([camera] model in the config)") from None

        port = self.cfg.controller_port
        if port == "sim":
            from .sim import DomeSim
            from .stack import open_stack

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
            from .camera.simulated import attach

            self.camera = attach(cam[4:], self.stack)
        elif cam == "gphoto2":
            from .camera.gphoto import GPhotoCamera

            self.camera = GPhotoCamera()
        else:
            raise RpcError(NOT_AVAILABLE, f"unknown camera backend {cam!r} (gphoto2, or sim:ENDPOINT)")
        self.camera.open()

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
        from .nominal import DomeGeometry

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
        from .stack import open_stack

        stack = open_stack(stack_path)
        self.camera.place(stack)
        self.stack = stack

    def reconnect(self, timeout: float):
        """Open the controller again after its port went away (unplugged, powered off, a USB reset): the port is
        found again from the configuration (a USB id may come back under another name) and re-identified."""
        from .ports import PortError, reopen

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


class Daemon:
    def __init__(self, cfg: DaemonConfig):
        self.cfg = cfg
        self.devices = Devices(cfg)
        Path(cfg.sessions_dir).mkdir(parents=True, exist_ok=True)
        try:
            self.queue = JobQueue(Path(cfg.sessions_dir))   # what was queued (and running) before a restart
        except ValueError as exc:
            raise SystemExit(f"domed: {exc}") from None
        self.current: dict | None = None       # {"session": id, "object": ..., "engine": ...}
        self.interrupted: list[str] = []       # sessions a crash left, not resumed yet (held for the operator)
        self.subscribers: set[asyncio.Queue] = set()
        self.loop: asyncio.AbstractEventLoop | None = None
        self._stop = threading.Event()
        self._folder_lock = OwnerLock(Path(cfg.sessions_dir) / FOLDER_LOCK)
        self.modbus = None                     # the Modbus TCP view ([modbus] listen), when configured
        from .notify import Notifier, NotifyConfig

        self.notifier = Notifier(NotifyConfig.from_dict(cfg.notify))
        from .calibration.store import CalibrationStore

        self.store = CalibrationStore(cfg.calibrations_dir)
        self.calibration, self.calibration_file = self._load_calibration()

    @property
    def pending(self) -> list[Job]:
        return self.queue.pending()

    def _load_calibration(self) -> tuple[dict | None, str | None]:
        """The calibration in force: the configured file, else the calibrations folder's active one."""
        from .calibration.calibrate import load_calibration

        path = self.cfg.calibration_file or self.store.active_path()
        if not path:
            return None, None
        try:
            return load_calibration(path), str(path)
        except ValueError as exc:
            raise SystemExit(f"domed: {exc} — fix or remove it ([calibration] file in the config, or the "
                             f"'active' pointer in {self.store.folder})") from None

    @property
    def calibration_id(self) -> str | None:
        return self.calibration["id"] if self.calibration else None

    # ------------------------------------------------------------------ events
    def publish(self, event: dict):
        """Called from any thread; fans the event out to every subscriber, and to the notifications."""
        self.notifier.event(event)
        if self.loop is None:
            return
        msg = {"jsonrpc": "2.0", "method": "event", "params": dict(event, time=round(time.time(), 3))}
        for q in list(self.subscribers):
            self.loop.call_soon_threadsafe(q.put_nowait, msg)

    # ------------------------------------------------------------------ worker
    def worker(self):
        while not self._stop.is_set():
            job = self.queue.take(timeout=0.2)
            if job is None:
                continue
            try:
                self._run_job(job)
            except Exception as exc:  # a device fault: report it, keep the daemon up
                if isinstance(exc, SessionBusy):
                    log.warning("job %d: %s", job.job, exc)
                else:
                    log.exception("job failed")
                self.publish({"ev": "fault", "what": "job_failed", "job": job.job, "session": job.session,
                              "reason": str(exc)})
            finally:
                self.current = None
                self.queue.finish(job)

    def _run_job(self, job: Job):
        if job.kind == "calibration_solve":          # from sessions already captured: nothing to shoot
            self.current = {"session": None, "object": job.object, "engine": None}
            roots = [Path(self.cfg.sessions_dir) / sid for sid in job.sessions]
            self._calibrate(roots, job, job.calibration)
            return
        if self.devices.lines.dome_closed() is False:
            line = self.devices.lines.describe().get("interlock_line")
            raise RuntimeError(f"the dome is open (host interlock, GPIO line {line}): close it, then start the "
                               "session again")
        if job.kind == "resume":
            session = Session.open(Path(self.cfg.sessions_dir) / job.session)
            session.claim()                          # (SessionBusy: another process has it)
        else:
            gains = None
            if job.kind == "calibration" and self.calibration is None:
                if self.devices.stack is not None:   # the simulator's dome: its stack knows the nominal lamps
                    lamps, dirs, pos, _ = self.devices.light_geometry(None)
                else:
                    lamps, dirs, pos = self.devices.nominal_geometry()
            else:
                lamps, dirs, pos, gains = self.devices.light_geometry(self.calibration)
            if job.lamps and job.kind != "calibration":   # (a calibration always shoots every lamp)
                lamps = [k for k in job.lamps if k in dirs]
            session = Session.create(self.cfg.sessions_dir, object_name=job.object, lamps=lamps,
                                     light_dirs=dirs, positions_mm=pos, gains=gains, operator=job.operator,
                                     notes=job.notes, calibration_id=self.calibration_id,
                                     controller=self.devices.identity, camera=self.devices.camera.config(),
                                     camera_model=self.devices.camera_model(self.calibration),
                                     settings={"calibration_run": job.calibration} if job.kind ==
                                     "calibration" else None, own=True)
        try:
            job.session = session.id
            self.queue.started(job)
            self._capture(job, session)
        finally:
            session.release()

    def _capture(self, job: Job, session: Session):
        """Shoot what the session still needs, then fit it or solve its calibration."""
        self.publish({"ev": "session_started", "job": job.job, "session": session.id,
                      "object": session.manifest["object"],
                      "lamps": len(session.manifest["lamps"]), "remaining": len(session.remaining())})
        policy = self.cfg.policy
        run = (session.manifest.get("settings") or {}).get("calibration_run")
        if run:
            import dataclasses

            policy = dataclasses.replace(policy, verify=dataclasses.replace(policy.verify, registration=False))
        if self.devices.link.closed:           # lost since the last session: open it again before shooting
            self.devices.reconnect(self.cfg.reconnect_s)
        engine = CaptureEngine(self.devices.link, self.devices.camera, session, policy, on_event=self.publish,
                               reconnect=lambda: self.devices.reconnect(self.cfg.reconnect_s))
        self.current = {"session": session.id, "object": session.manifest["object"], "engine": engine}
        state = engine.run()
        if run and run.get("capture_only"):
            pass                                        # solved later, with other captures (calibration.run sessions)
        elif run:
            if state == "done":
                self._calibrate([session.root], job, run, session)
            else:
                self.publish({"ev": "calibration_failed", "job": job.job, "session": session.id,
                              "reason": f"the capture did not complete ({state}: {session.manifest.get('reason')}); "
                                        "the calibration in force stays", "lamps": []})
        elif state == "done" and self.cfg.fit_after_capture:
            self._fit(session, job)
        self.current = None     # before the event: a client acting on it (sim.place, activate) finds the dome idle
        self.publish({"ev": "session_finished", "job": job.job, "session": session.id, "state": session.state,
                      "reason": session.manifest.get("reason", ""), "folder": str(session.root),
                      "object": session.manifest["object"]})

    def _fit(self, session, job):
        """The photometric fit of a completed session into SESSION/fit. A failed fit leaves the capture done
        (every frame is safe) with the reason and the command to retry."""
        from .fit import fit_stack
        from .fit.params import FitParams
        from .fit.report import write_report

        session.set_state("fitting")
        self.publish({"ev": "state", "session": session.id, "state": "fitting"})
        last = [-1]

        def progress(done, total):
            pct = 100 * done // total
            if pct // 10 != last[0] // 10:
                last[0] = pct
                self.publish({"ev": "fit_progress", "job": job.job, "session": session.id, "percent": pct})
        try:
            res = fit_stack(session.root, session.root / "fit", FitParams.from_dict(self.cfg.fit_params),
                            progress=progress)
            write_report(session.root / "fit")
            session.set_state("done")
            self.publish({"ev": "fit_finished", "job": job.job, "session": session.id,
                          "folder": str(session.root / "fit"), "seconds": round(res.seconds, 2)})
        except Exception as exc:                    # the capture stands; say what failed and how to retry
            log.exception("fit of %s failed", session.id)
            session.set_state("done", f"captured; the fit failed ({exc}) — run `dome fit {session.root}`")
            self.publish({"ev": "fit_failed", "job": job.job, "session": session.id, "reason": str(exc)})

    def _calibrate(self, roots: list, job, run: dict, session=None):
        """Solve the calibration from the captured target(s) (session folders); store it (and activate it) only if
        every measured lamp succeeded (or allow_missing). Never touches the calibration in force otherwise."""
        import numpy as np

        from .calibration.calibrate import Calibration, add_outputs, calibrate, merge

        if session is not None:
            session.set_state("calibrating")
            self.publish({"ev": "state", "session": session.id, "state": "calibrating"})
        base = {"job": job.job, "session": session.id if session else None}

        def finish(reason=""):
            if session is not None:
                session.set_state("done", reason)
            else:       # a solve-only job ends with its calibration event: the dome is idle for whoever acts on it
                self.current = None
        try:
            # each capture's own camera model (recorded when it was shot) unless a camera file is configured
            camera = self.devices.camera_file
            if run["target"] == "spheres":
                reference = ({r["lamp"]: np.array(r["position_mm"]) for r in self.calibration["lamps"] if r["ok"]}
                             if self.calibration else None)
                cal = calibrate(roots, run["sphere_diameter_mm"] / 2, spheres=run.get("spheres"),
                                lamps=run.get("lamps"), reference=reference, tolerance_mm=run["tolerance_mm"],
                                camera=camera, reference_label="previous" if self.calibration else "nominal")
                if run.get("lamps"):
                    cal = merge(self.calibration, cal)
                measured = [r for r in cal.lamps if not run.get("lamps") or r.lamp in run["lamps"]]
                problems = [r.message if r.message.startswith("lamp") else f"lamp {r.lamp}: {r.message}"
                            for r in measured if r.message]
                failed = [r.lamp for r in measured if not r.ok]
            else:
                cal = Calibration.from_dict(self.calibration)
                cal.method = dict(cal.method, previous=self.calibration["id"],
                                  history=cal.method.get("history", []) + [self.calibration["id"]])
                bad = add_outputs(cal, roots[0], target_height_mm=run["target_height_mm"],
                                  grid=tuple(run["grid"]) if run.get("grid") else None, camera=camera)
                problems = [o.message for o in bad]
                failed = [o.lamp for o in bad]
        except Exception as exc:      # a target not found, unreadable images...: say so, keep the one in force
            log.exception("calibration from %s failed", [str(r) for r in roots])
            finish(f"captured; the calibration failed ({exc})")
            self.publish(dict(base, ev="calibration_failed", reason=str(exc), lamps=[]))
            return
        if failed and not run["allow_missing"]:
            reason = (f"{len(failed)} lamp(s) could not be calibrated; the calibration in force stays "
                      "(re-shoot, or allow_missing)")
            finish(f"captured; {reason}")
            self.publish(dict(base, ev="calibration_failed", reason=reason, lamps=failed, problems=problems))
            return
        if self.devices.identity:
            cal.controller = dict(self.devices.identity)
        path = self.store.save(cal)
        if session is not None:
            session.journal("calibration", id=cal.id, file=str(path))
        if run["activate"]:
            self.store.activate(cal.id)
            self.calibration, self.calibration_file = cal.as_dict(), str(path)
        finish()
        self.publish(dict(base, ev="calibration_finished", id=cal.id, file=str(path),
                          report=str(path.with_suffix(".html")), active=run["activate"], problems=problems,
                          lamps=len([r for r in cal.lamps if r.ok])))

    # ------------------------------------------------------------------ methods
    def _session_dir(self, sid) -> Path:
        if not isinstance(sid, str) or not sid or len(sid) > MAX_ID or "/" in sid or sid.startswith("."):
            raise RpcError(INVALID_PARAMS, f"session_id must be a session folder's name (at most {MAX_ID} "
                                           "characters, no '/')")
        path = Path(self.cfg.sessions_dir) / sid
        if not (path / "session.json").exists():
            raise RpcError(NOT_FOUND, f"no session {sid!r}")
        return path

    def m_status(self):
        cur = self.current
        return {"state": "capturing" if cur else "idle",
                "session": cur and {"id": cur["session"], "object": cur["object"]},
                "queue": [{"kind": j.kind, "object": j.object, "session": j.session, "job": j.job}
                          for j in self.pending],
                "queue_held": self.queue.held, "interrupted": list(self.interrupted),
                "controller": self.devices.identity, "calibration_id": self.calibration_id,
                "host_lines": dict(self.devices.lines.describe(), dome_closed=self.devices.lines.dome_closed()),
                "calibration": self._calibration_summary(),
                "camera": self.devices.camera.config() if self.devices.camera else None,
                "sessions_dir": str(Path(self.cfg.sessions_dir).resolve())}

    def _lamps(self, value, available: list[int], where: str) -> list[int]:
        """A request's list of lamps, checked: whole numbers on the dome, each once, all among `available` (the
        lamps of `where`: the calibration in force, or the simulated stack). RpcError naming the problem."""
        n = LAMP_COUNT
        if not isinstance(value, list) or not value:
            raise RpcError(INVALID_PARAMS, f"lamps must be a non-empty list of lamp numbers 0..{n - 1}")
        if len(value) > n:
            raise RpcError(INVALID_PARAMS, f"lamps: {len(value)} entries, but the dome has {n} lamps (each may be "
                                           "listed once)")
        bad = [k for k in value if isinstance(k, bool) or not isinstance(k, int)]
        if bad:
            bad = bad[0]
            raise RpcError(INVALID_PARAMS, f"lamps: {repr(bad)[:40]} is not a lamp number (whole numbers "
                                           f"0..{n - 1})")
        off = sorted({k for k in value if not 0 <= k < n})
        if off:
            raise RpcError(INVALID_PARAMS, f"lamps: {', '.join(map(str, off[:8]))} not on the dome (lamps 0..{n - 1})")
        twice = sorted({k for k in value if value.count(k) > 1})
        if twice:
            raise RpcError(INVALID_PARAMS, f"lamps: {lamp_ranges(twice)} listed more than once (each lamp is shot "
                                           "once a session)")
        missing = sorted(set(value) - set(available))
        if missing:
            raise RpcError(INVALID_PARAMS, f"lamps: {lamp_ranges(missing)} not among the {len(available)} lamps of "
                                           f"{where}")
        return value

    def _job(self, params: dict) -> Job:
        obj = params.get("object")
        if not isinstance(obj, str) or not obj.strip() or len(obj) > 200:
            raise RpcError(INVALID_PARAMS, "object must be a non-empty name (at most 200 characters)")
        unknown = set(params) - {"object", "operator", "notes", "lamps"}
        if unknown:
            raise RpcError(INVALID_PARAMS, f"unknown parameters: {sorted(unknown)[:10]}")
        job = Job(kind="capture", object=obj)
        for key in ("operator", "notes"):
            if key in params:
                if not isinstance(params[key], str) or len(params[key]) > 10000:
                    raise RpcError(INVALID_PARAMS, f"{key} must be text (at most 10000 characters)")
                setattr(job, key, params[key])
        # The lamps the session will have, now: no calibration on a real dome is refused here, not in the queue.
        available, _, _, _ = self.devices.light_geometry(self.calibration)
        if "lamps" in params:
            where = "the calibration in force" if self.calibration else "the simulated dome's stack"
            job.lamps = self._lamps(params["lamps"], available, where)
        return job

    def _queued(self, job: Job) -> dict:
        """What a queued job's reply says of the queue."""
        out = {"queued": True, "job": job.job, "position": len(self.pending)}
        if self.queue.held:
            out["held"] = self.queue.held
        return out

    def m_session_start(self, **params):
        job, = self.queue.add([self._job(params)])
        return dict(self._queued(job), object=job.object, slug=slug(job.object))

    def m_queue_add(self, jobs=None):
        if not isinstance(jobs, list) or not jobs or len(jobs) > 1000:
            raise RpcError(INVALID_PARAMS, "jobs must be a list of {object, …} (at most 1000)")
        if not all(isinstance(j, dict) for j in jobs):
            raise RpcError(INVALID_PARAMS, "every job must be an object")
        checked = [self._job(j) for j in jobs]
        self.queue.add(checked)
        return {"queued": len(checked), "queue_length": len(self.pending), "held": self.queue.held}

    def m_queue_release(self):
        """Let a held queue (after a crash, [daemon] on_restart = "hold") go on, leaving the interrupted
        sessions as they are (`session.resume` each, when wanted)."""
        was = self.queue.held
        self.queue.release()
        return {"released": was is not None, "queue_length": len(self.pending)}

    def m_session_abort(self):
        cur = self.current
        cleared = self.queue.clear()    # the queue behind is dropped too: abort means stop
        self.queue.release()
        if cur and cur["engine"]:
            cur["engine"].request_abort()
        return {"aborting": cur["session"] if cur else None, "dropped_jobs": cleared}

    def m_session_resume(self, session_id=None):
        path = self._session_dir(session_id)
        if self.queue.holds(session_id):
            raise RpcError(BUSY, f"session {session_id} is running or queued already")
        s = Session.open(path)
        owner = s.owner()
        if owner is not None:
            raise RpcError(BUSY, f"session {session_id} is being captured or processed by {owner}: wait for it, or "
                                 "stop that daemon first")
        if s.state == "done" and not s.remaining():
            raise RpcError(INVALID_PARAMS, f"session {session_id} is done: it has nothing left to capture")
        job, = self.queue.add([Job(kind="resume", session=s.id, object=s.manifest["object"])], front=True)
        if s.id in self.interrupted:           # the operator has chosen: the held queue goes on behind it
            self.interrupted.remove(s.id)
            if not self.interrupted:
                self.queue.release()
        return {"queued": True, "job": job.job, "session": s.id, "remaining": s.remaining(),
                "state": s.shown_state()[0]}

    def m_sessions_list(self):
        out = []
        for p in sorted(Path(self.cfg.sessions_dir).iterdir()):
            if (p / "session.json").exists():
                try:
                    s = Session.open(p, check_files=False)  # a listing: the journal is enough
                except SessionError:
                    continue
                state, reason = s.shown_state()
                out.append({"id": s.id, "object": s.manifest["object"], "state": state, "reason": reason,
                            "frames": len([r for r in s.frames.values() if r.ok]), "lamps": len(s.manifest["lamps"]),
                            "created": s.manifest["created"]})
        return out

    def m_session_get(self, session_id=None):
        s = Session.open(self._session_dir(session_id))
        state, reason = s.shown_state()
        manifest = {k: v for k, v in s.manifest.items() if k != "frames"}
        return {"manifest": dict(manifest, state=state, reason=reason), "folder": str(s.root.resolve()),
                "verification": s.verification_report(), "check_shots": s.check_shots, "remaining": s.remaining()}

    def _calibration_summary(self) -> dict | None:
        from .calibration.store import summary

        return summary(self.calibration, self.calibration_file) if self.calibration else None

    def m_calibration_run(self, **params):
        known = {"target", "sphere_diameter_mm", "spheres", "lamps", "tolerance_mm", "target_height_mm", "grid",
                 "activate", "allow_missing", "object", "capture_only", "sessions"}
        unknown = set(params) - known
        if unknown:
            raise RpcError(INVALID_PARAMS, f"unknown parameters: {sorted(unknown)}")
        run = {"target": params.get("target", "spheres"), "sphere_diameter_mm": params.get("sphere_diameter_mm", 50.8),
               "spheres": params.get("spheres"), "lamps": params.get("lamps"),
               "tolerance_mm": params.get("tolerance_mm", 3.0), "target_height_mm": params.get("target_height_mm", 0.0),
               "grid": params.get("grid"), "activate": params.get("activate", True),
               "allow_missing": params.get("allow_missing", False),
               "capture_only": params.get("capture_only", False)}
        if run["target"] not in ("spheres", "white"):
            raise RpcError(INVALID_PARAMS, "target must be \"spheres\" (lamp positions) or \"white\" (lamp output)")
        for key, lo, hi in (("sphere_diameter_mm", 5, 200), ("tolerance_mm", 0.1, 50), ("target_height_mm", 0, 100)):
            v = run[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
                raise RpcError(INVALID_PARAMS, f"{key} must be a number in {lo}..{hi}")
        spheres = run["spheres"]
        if spheres is not None and (isinstance(spheres, bool) or not isinstance(spheres, int) or
                                    not 1 <= spheres <= 20):
            raise RpcError(INVALID_PARAMS, "spheres must be a count 1..20")
        if run["lamps"] is not None:
            if self.calibration is None:
                raise RpcError(INVALID_PARAMS, "re-measuring some lamps needs a calibration in force for the others")
            run["lamps"] = self._lamps(run["lamps"], [r["lamp"] for r in self.calibration["lamps"]],
                                       "the calibration in force")
        grid = run["grid"]
        if grid is not None and (not isinstance(grid, list) or len(grid) != 2 or
                                 not all(isinstance(v, int) and 1 <= v <= 64 for v in grid)):
            raise RpcError(INVALID_PARAMS, "grid must be [rows, cols], 1..64 each")
        for key in ("activate", "allow_missing", "capture_only"):
            if not isinstance(run[key], bool):
                raise RpcError(INVALID_PARAMS, f"{key} must be true or false")
        if run["target"] == "white" and self.calibration is None:
            raise RpcError(INVALID_PARAMS, "the lamps' output is measured at their calibrated positions: calibrate "
                                           "the positions first (target \"spheres\")")
        obj = params.get("object") or ("sphere target" if run["target"] == "spheres" else "white target")
        if not isinstance(obj, str) or len(obj) > 200:
            raise RpcError(INVALID_PARAMS, "object must be text (at most 200 characters)")
        sessions = params.get("sessions")
        if sessions is not None:
            if run["capture_only"] or not isinstance(sessions, list) or not sessions or len(sessions) > 20:
                raise RpcError(INVALID_PARAMS, "sessions must be a list of 1..20 captured session ids (and no "
                                               "capture_only)")
            for sid in sessions:
                s = Session.open(self._session_dir(sid), check_files=False)
                if s.state != "done" or not (s.root / "stack.json").exists():
                    raise RpcError(INVALID_PARAMS, f"session {sid} is {s.state}: only completed captures can be "
                                                   "calibrated from")
            job = Job(kind="calibration_solve", object=f"calibration: {obj}", calibration=run,
                      sessions=list(sessions))
        else:
            job = Job(kind="calibration", object=f"calibration: {obj}", calibration=run)
        self.queue.add([job])
        return dict(self._queued(job), target=run["target"], capture=sessions is None)

    def m_calibration_get(self, id=None):
        if id is None:
            if self.calibration is None:
                raise RpcError(NOT_FOUND, "no calibration is in force")
            return dict(self.calibration, file=self.calibration_file, active=True)
        try:
            from .calibration.calibrate import load_calibration

            path = self.store.path(id)
            d = load_calibration(path)
        except ValueError as exc:
            raise RpcError(NOT_FOUND, f"no calibration {id!r} ({exc})") from None
        return dict(d, file=str(path), active=d["id"] == self.calibration_id)

    def m_calibration_list(self):
        return [dict(v, active=v["id"] == self.calibration_id) for v in self.store.versions()]

    def m_calibration_activate(self, id=None):
        if self.current:
            raise RpcError(BUSY, "a session is running: activate the calibration when it has finished")
        try:
            path = self.store.activate(id)
        except ValueError as exc:
            raise RpcError(NOT_FOUND, f"no calibration {id!r} ({exc})") from None
        from .calibration.calibrate import load_calibration

        self.calibration, self.calibration_file = load_calibration(path), str(path)
        return self._calibration_summary()

    def m_sim_place(self, stack=None):
        if self.devices.sim is None:
            raise RpcError(NOT_AVAILABLE, "sim.place works on the simulated dome only: on a real dome, open it and "
                                          "place the object by hand")
        if self.current or self.pending:
            raise RpcError(BUSY, "a session is running or queued: place the object when the dome is idle")
        if not isinstance(stack, str):
            raise RpcError(INVALID_PARAMS, "stack must be the path of a stack folder")
        from .stack import StackError

        try:
            self.devices.place(stack)
        except StackError as exc:
            raise RpcError(INVALID_PARAMS, str(exc)) from None
        return {"placed": self.devices.stack.name, "lamps": len(self.devices.stack.images)}

    def m_sim_replug(self, seconds=1.0):
        """Simulated dome only: pull the controller's USB cable for `seconds`, then plug it back in (the firmware
        restarts; a running session carries on after the daemon has found it again)."""
        if self.devices.sim is None:
            raise RpcError(NOT_AVAILABLE, "sim.replug works on the simulated dome only")
        if not isinstance(seconds, (int, float)) or isinstance(seconds, bool) or not 0 <= seconds <= 60:
            raise RpcError(INVALID_PARAMS, "seconds: a number from 0 to 60")
        threading.Thread(target=self.devices.sim.replug, args=(float(seconds),), name="sim-replug",
                         daemon=True).start()
        return {"unplugged_s": seconds}

    METHODS = {"status": m_status, "session.start": m_session_start, "queue.add": m_queue_add,
               "session.abort": m_session_abort, "session.resume": m_session_resume, "sessions.list": m_sessions_list,
               "session.get": m_session_get, "queue.release": m_queue_release, "calibration.run": m_calibration_run,
               "calibration.get": m_calibration_get, "calibration.list": m_calibration_list,
               "calibration.activate": m_calibration_activate, "sim.place": m_sim_place,
               "sim.replug": m_sim_replug}

    # ------------------------------------------------------------------ JSON-RPC over the socket
    def dispatch(self, msg) -> dict | None:
        if not isinstance(msg, dict) or msg.get("jsonrpc") != "2.0" or not isinstance(msg.get("method"), str):
            return _error(msg.get("id") if isinstance(msg, dict) else None, INVALID_REQUEST,
                          "not a JSON-RPC 2.0 request (needs jsonrpc \"2.0\" and a method)")
        rid, method, params = msg.get("id"), msg["method"], msg.get("params", {})
        fn = self.METHODS.get(method)
        try:
            if fn is None:
                raise RpcError(METHOD_NOT_FOUND, f"no method {method!r}; methods: {', '.join(sorted(self.METHODS))}")
            if isinstance(params, list):
                raise RpcError(INVALID_PARAMS, "params must be an object (named parameters)")
            if not isinstance(params, dict):
                raise RpcError(INVALID_PARAMS, "params must be an object")
            try:
                result = fn(self, **params)
            except TypeError as exc:
                raise RpcError(INVALID_PARAMS, f"{method}: {exc}") from None
        except RpcError as exc:
            return None if "id" not in msg else _error(rid, exc.code, exc.message, exc.data)
        except SessionError as exc:
            return None if "id" not in msg else _error(rid, NOT_FOUND, str(exc))
        except Exception as exc:  # never let one request take the daemon down
            log.exception("method %s failed", method)
            return None if "id" not in msg else _error(rid, INTERNAL, f"{method} failed: {exc}")
        return None if "id" not in msg else {"jsonrpc": "2.0", "id": rid, "result": result}

    async def serve(self):
        self.loop = asyncio.get_running_loop()
        quiet_accept_errors(self.loop)
        rpc = RpcServer(self.dispatch, self.subscribers, Limits())
        sock = Path(self.cfg.socket)
        sock.parent.mkdir(parents=True, exist_ok=True)
        sock.unlink(missing_ok=True)           # (stale: run() made sure no live daemon answers there)
        server = await rpc.serve_unix(str(sock))
        os.chmod(sock, 0o660)  # access by file permission: the owner and the group (e.g. "dome")
        log.info("listening on %s", sock)
        if self.cfg.tcp:
            host, port, token = self._tcp_settings()
            await rpc.serve_tcp(host, port, token)
            log.info("listening on tcp %s:%d (token required)", host, port)
        if self.cfg.modbus:
            from .modbus import ModbusView

            host, port = self._modbus_address()
            self.modbus = ModbusView(self, refused=RpcError)
            self._modbus_task = asyncio.create_task(self.modbus.serve(host, port))
        if self.interrupted:
            self.publish(self._interrupted_warning())
        async with server:
            while not self._stop.is_set():
                await asyncio.sleep(0.2)

    def _modbus_address(self) -> tuple[str, int]:
        host, _, port = self.cfg.modbus.rpartition(":")
        host = host.strip("[]")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise SystemExit(f"domed: [modbus] listen = {self.cfg.modbus!r}: give HOST:PORT, e.g. 127.0.0.1:5020 "
                             "(Modbus has no authentication: listen only on a network you trust)")
        if host not in LOCAL_HOSTS and not self.cfg.modbus_allow_remote:
            raise SystemExit(f"domed: [modbus] listen = {self.cfg.modbus!r}: Modbus has no authentication, so it "
                             "listens on this computer only (127.0.0.1) unless [modbus] allow_remote = true "
                             "(docs/modbus.md)")
        return host, int(port)

    def _tcp_settings(self) -> tuple[str, int, str]:
        host, _, port = self.cfg.tcp.rpartition(":")
        host = host.strip("[]")
        if host not in LOCAL_HOSTS or not port.isdigit() or not 0 < int(port) < 65536:
            raise SystemExit(f"domed: [daemon] tcp = {self.cfg.tcp!r}: give 127.0.0.1:PORT with a port 1..65535 "
                             "(localhost only; reach it from elsewhere through an SSH tunnel)")
        path = Path(self.cfg.token_file or "")
        try:
            mode = path.stat().st_mode if self.cfg.token_file else 0
            token = path.read_text().strip() if self.cfg.token_file else ""
        except OSError as exc:
            raise SystemExit(f"domed: cannot read the token file {self.cfg.token_file}: {exc}") from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise SystemExit(f"domed: the token file {path} can be read by other users (mode "
                             f"{stat.S_IMODE(mode):o}): anyone could log in over TCP. `chmod 600 {path}`")
        if len(token) < 16:
            raise SystemExit("domed: TCP needs a token of 16 characters or more in [daemon] token_file: e.g. "
                             "`head -c 24 /dev/urandom | base64 > /etc/dome/token; chmod 600 /etc/dome/token`")
        return host, int(port), token

    def _claim_folder(self):
        """Be the one daemon on this sessions folder (a second would shoot the first one's sessions)."""
        try:
            self._folder_lock.acquire(f"the sessions folder {Path(self.cfg.sessions_dir).resolve()}")
        except OwnedElsewhere as exc:
            raise SystemExit(f"domed: {exc}: another domed works there. Stop it first, or give this one a "
                             "sessions folder of its own (--sessions, [sessions] dir)") from None

    def _check_socket_free(self):
        """Refuse a socket path on which a live daemon answers (only a stale socket file is replaced)."""
        sock = Path(self.cfg.socket)
        if not sock.exists() and not sock.is_symlink():
            return
        probe = socketlib.socket(socketlib.AF_UNIX, socketlib.SOCK_STREAM)
        probe.settimeout(2)
        try:
            probe.connect(str(sock))
        except (ConnectionRefusedError, FileNotFoundError):
            return                                        # stale: nobody listens (serve replaces it)
        except OSError as exc:
            raise SystemExit(f"domed: cannot check the socket {sock}: {exc}") from None
        finally:
            probe.close()
        raise SystemExit(f"domed: another domed is running on {sock}: stop it first (`systemctl stop domed`), or "
                         "give this one another --socket")

    def _recover(self):
        """After a restart: the job that was running when the daemon died, and every session left running with no
        owner, are put back ([daemon] on_restart) — nothing is shot again without being asked to."""
        job = self.queue.interrupted
        if job is not None and job.session is None:     # it had not begun shooting: first in the queue again
            self.queue.add([job], front=True)
        found = []
        for p in sorted(Path(self.cfg.sessions_dir).iterdir()):
            if (p / "session.json").exists():
                try:
                    s = Session.open(p, check_files=False)
                except SessionError:
                    continue
                if s.shown_state()[0] == "interrupted":
                    found.append(s)
        if not found:
            return
        if self.cfg.on_restart == "resume":
            self.queue.add([Job(kind="resume", session=s.id, object=s.manifest["object"]) for s in found], front=True)
            log.warning("resuming %d interrupted session(s): %s", len(found), ", ".join(s.id for s in found))
            return
        self.interrupted = [s.id for s in found]
        self.queue.hold(f"{len(found)} session(s) were interrupted ({', '.join(self.interrupted)}): `dome resume "
                        "SESSION` goes on with one, `dome queue release` starts the queue without them")
        log.warning("queue held: %s", self.queue.held)

    def _interrupted_warning(self) -> dict:
        return {"ev": "warning", "what": "sessions_interrupted", "sessions": list(self.interrupted),
                "reason": self.queue.held}

    def run(self):
        if self.cfg.tcp:
            self._tcp_settings()              # refuse a bad TCP setup before opening any device
        if self.cfg.modbus:
            self._modbus_address()
        self._claim_folder()
        self._check_socket_free()
        _raise_open_file_limit()
        self._recover()
        self.devices.open()
        threading.Thread(target=self.worker, name="domed-worker", daemon=True).start()
        try:
            asyncio.run(self.serve())
        finally:
            self.queue.close()
            self.devices.close()
            self.notifier.close()
            self._folder_lock.release()

    def stop(self):
        self._stop.set()
        self.queue.close()


def _raise_open_file_limit():
    """The soft limit on open files up to the hard one: connection caps, not the kernel, bound the clients."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < hard:
        resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))


def main(argv=None):
    ap = argparse.ArgumentParser(prog="domed", description="The dome daemon (JSON-RPC 2.0 over a Unix socket).")
    ap.add_argument("--config", help="TOML configuration (see docs/domed.toml)")
    ap.add_argument("--socket", help="override the socket path")
    ap.add_argument("--tcp", metavar="127.0.0.1:PORT", help="also serve TCP on localhost (needs --token-file)")
    ap.add_argument("--modbus", metavar="HOST:PORT", help="also serve the Modbus TCP register map (docs/modbus.md)")
    ap.add_argument("--token-file", help="the TCP clients' token (one line, 16+ characters)")
    ap.add_argument("--sessions", help="override the sessions folder")
    ap.add_argument("--calibrations", help="override the calibrations folder (versions and the active pointer)")
    ap.add_argument("--calibration", help="use this lamp calibration file (instead of the folder's active one)")
    ap.add_argument("--camera-model", help="camera file (dome camera-calibrate)")
    ap.add_argument("--sim", metavar="STACK", help="run on a simulated dome replaying STACK (for trials and tests)")
    ap.add_argument("--fault", action="append", default=[], help="with --sim: a fault spec (see hw-sim/README.md)")
    ap.add_argument("--no-fit", action="store_true", help="do not fit sessions after capture ([fit] after_capture)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="domed: %(message)s")
    cfg = DaemonConfig.load(args.config) if args.config else DaemonConfig()
    for attr, value in (("socket", args.socket), ("tcp", args.tcp), ("modbus", args.modbus), ("token_file", args.token_file),
                        ("sessions_dir", args.sessions), ("calibrations_dir", args.calibrations),
                        ("calibration_file", args.calibration), ("camera_model_file", args.camera_model)):
        if value:                                   # a command-line option overrides the config file's key
            setattr(cfg, attr, value)
    if args.sim:
        cfg.controller_port, cfg.sim_stack, cfg.sim_faults = "sim", args.sim, args.fault
    if args.no_fit:
        cfg.fit_after_capture = False
    d = Daemon(cfg)
    import signal

    signal.signal(signal.SIGTERM, lambda *a: d.stop())
    try:
        d.run()
    except KeyboardInterrupt:
        d.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
