"""domed: the dome daemon. Owns the controller and the camera, runs capture sessions one at a time from a queue,
and serves JSON-RPC 2.0 over a Unix domain socket (access by file permission), one JSON message per line.
Methods are documented in docs/api.md.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import queue
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from .capture import CaptureEngine, CapturePolicy
from .session import Session, SessionError, slug

log = logging.getLogger("domed")

MAX_MESSAGE = 1 << 20          # bytes; a longer line is refused and the client disconnected
PARSE_ERROR, INVALID_REQUEST, METHOD_NOT_FOUND, INVALID_PARAMS, INTERNAL = -32700, -32600, -32601, -32602, -32603
BUSY, NOT_FOUND, DEVICE, NOT_AVAILABLE = -32000, -32001, -32002, -32004


class RpcError(Exception):
    def __init__(self, code: int, message: str, data=None):
        super().__init__(message)
        self.code, self.message, self.data = code, message, data


@dataclass
class DaemonConfig:
    socket: str = "/run/dome/domed.sock"
    sessions_dir: str = "/var/lib/dome/sessions"
    controller_port: str = "/dev/dome"
    camera: str = "gphoto2"               # or "sim:ENDPOINT" (a simulated dome's camera)
    sim_stack: str | None = None          # with controller_port = "sim": start a simulated dome replaying this
    sim_faults: list = field(default_factory=list)
    calibration_id: str | None = None
    policy: CapturePolicy = field(default_factory=CapturePolicy)
    fit_after_capture: bool = True        # fit every completed session into SESSION/fit (maps, previews, report)
    fit_params: dict = field(default_factory=dict)

    @classmethod
    def load(cls, path: str | Path) -> "DaemonConfig":
        """A TOML file; see docs/domed.toml for every key with its default."""
        with open(path, "rb") as f:
            t = tomllib.load(f)
        cfg = cls()
        cfg.socket = t.get("daemon", {}).get("socket", cfg.socket)
        cfg.sessions_dir = t.get("sessions", {}).get("dir", cfg.sessions_dir)
        cfg.controller_port = t.get("controller", {}).get("port", cfg.controller_port)
        cfg.camera = t.get("camera", {}).get("backend", cfg.camera)
        cfg.sim_stack = t.get("sim", {}).get("stack", cfg.sim_stack)
        cfg.sim_faults = t.get("sim", {}).get("faults", cfg.sim_faults)
        cfg.calibration_id = t.get("calibration", {}).get("id", cfg.calibration_id)
        for k, v in t.get("capture", {}).items():
            if not hasattr(cfg.policy, k) or k == "verify":
                raise ValueError(f"{path}: unknown [capture] key {k!r}")
            setattr(cfg.policy, k, v)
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
        return cfg


class Devices:
    """The controller link and the camera, opened once and kept."""

    def __init__(self, cfg: DaemonConfig):
        self.cfg = cfg
        self.sim = None
        self.link = None
        self.camera = None
        self.identity: dict = {}
        self.stack = None

    def open(self):
        import serial

        from .protocol import Link

        port = self.cfg.controller_port
        if port == "sim":
            from .sim import DomeSim
            from .stack import open_stack

            self.stack = open_stack(self.cfg.sim_stack) if self.cfg.sim_stack else None
            self.sim = DomeSim(faults=self.cfg.sim_faults, stack=self.cfg.sim_stack).start()
            port = self.sim.port
        self.link = Link(serial.Serial(port, 250000, timeout=0.05))
        self.identity = self.link.open()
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

    def light_geometry(self) -> tuple[list[int], dict, dict | None]:
        """Lamps of the sequence with their directions (and positions): from the calibration when there is one,
        else from the simulated stack's geometry."""
        if self.stack is None:
            raise RpcError(NOT_AVAILABLE, "no lamp calibration is loaded (lamp calibration is not built yet)")
        s = self.stack
        dirs = {im.lamp: s.lamp(im.lamp).direction.tolist() for im in s.images}
        pos = s.positions_mm()
        return s.lamp_indices, dirs, ({im.lamp: p.tolist() for im, p in zip(s.images, pos)} if pos is not None
                                      else None)

    def camera_model(self) -> dict | None:
        """Pinhole intrinsics and pose of the camera (for near-light fitting): the simulated stack's camera; for a
        real camera, from the camera calibration once that exists (until then the fit uses far light)."""
        return self.stack.camera if self.stack is not None else None

    def close(self):
        for closer in (getattr(self.camera, "close", None), getattr(self.link, "close", None)):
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
        self.jobs: queue.Queue = queue.Queue()
        self.pending: list[dict] = []          # what the queue holds, for status
        self.current: dict | None = None       # {"session": id, "object": ..., "engine": ...}
        self.subscribers: set[asyncio.Queue] = set()
        self.loop: asyncio.AbstractEventLoop | None = None
        self._stop = threading.Event()
        self._job_ids = iter(range(1, 1 << 62))
        Path(cfg.sessions_dir).mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------------ events
    def publish(self, event: dict):
        """Called from the worker thread; fans the event out to every subscriber."""
        if self.loop is None:
            return
        msg = {"jsonrpc": "2.0", "method": "event", "params": dict(event, time=round(time.time(), 3))}
        for q in list(self.subscribers):
            self.loop.call_soon_threadsafe(q.put_nowait, msg)

    # ------------------------------------------------------------------ worker
    def worker(self):
        while not self._stop.is_set():
            try:
                job = self.jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            if job is None:
                return
            self.pending = [p for p in self.pending if p is not job]
            try:
                self._run_job(job)
            except Exception as exc:  # a device fault: report it, keep the daemon up
                log.exception("job failed")
                self.publish({"ev": "fault", "what": "job_failed", "reason": str(exc)})
            finally:
                self.current = None

    def _run_job(self, job: dict):
        if job["kind"] == "resume":
            session = Session.open(Path(self.cfg.sessions_dir) / job["session"])
        else:
            lamps, dirs, pos = self.devices.light_geometry()
            if job.get("lamps"):
                lamps = [k for k in job["lamps"] if k in dirs]
            session = Session.create(self.cfg.sessions_dir, object_name=job["object"], lamps=lamps,
                                     light_dirs=dirs, positions_mm=pos, operator=job.get("operator", ""),
                                     notes=job.get("notes", ""), calibration_id=self.cfg.calibration_id,
                                     controller=self.devices.identity, camera=self.devices.camera.config(),
                                     camera_model=self.devices.camera_model())
        job["session"] = session.id
        self.publish({"ev": "session_started", "job": job["job"], "session": session.id,
                      "object": session.manifest["object"],
                      "lamps": len(session.manifest["lamps"]), "remaining": len(session.remaining())})
        engine = CaptureEngine(self.devices.link, self.devices.camera, session, self.cfg.policy,
                               on_event=self.publish)
        self.current = {"session": session.id, "object": session.manifest["object"], "engine": engine}
        state = engine.run()
        if state == "done" and self.cfg.fit_after_capture:
            self._fit(session, job)
        self.publish({"ev": "session_finished", "job": job["job"], "session": session.id, "state": state,
                      "reason": session.manifest.get("reason", ""), "folder": str(session.root)})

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
                self.publish({"ev": "fit_progress", "job": job["job"], "session": session.id, "percent": pct})
        try:
            res = fit_stack(session.root, session.root / "fit", FitParams.from_dict(self.cfg.fit_params),
                            progress=progress)
            write_report(session.root / "fit")
            session.set_state("done")
            self.publish({"ev": "fit_finished", "job": job["job"], "session": session.id,
                          "folder": str(session.root / "fit"), "seconds": round(res.seconds, 2)})
        except Exception as exc:                    # the capture stands; say what failed and how to retry
            log.exception("fit of %s failed", session.id)
            session.set_state("done", f"captured; the fit failed ({exc}) — run `dome fit {session.root}`")
            self.publish({"ev": "fit_failed", "job": job["job"], "session": session.id, "reason": str(exc)})

    # ------------------------------------------------------------------ methods
    def _session_dir(self, sid) -> Path:
        if not isinstance(sid, str) or "/" in sid or sid.startswith("."):
            raise RpcError(INVALID_PARAMS, "session_id must be a session folder name")
        path = Path(self.cfg.sessions_dir) / sid
        if not (path / "session.json").exists():
            raise RpcError(NOT_FOUND, f"no session {sid!r}")
        return path

    def m_status(self):
        cur = self.current
        return {"state": "capturing" if cur else "idle",
                "session": cur and {"id": cur["session"], "object": cur["object"]},
                "queue": [{"kind": j["kind"], "object": j.get("object"), "session": j.get("session")}
                          for j in self.pending],
                "controller": self.devices.identity, "calibration_id": self.cfg.calibration_id,
                "camera": self.devices.camera.config() if self.devices.camera else None,
                "sessions_dir": str(Path(self.cfg.sessions_dir).resolve())}

    def _job(self, params: dict) -> dict:
        obj = params.get("object")
        if not isinstance(obj, str) or not obj.strip() or len(obj) > 200:
            raise RpcError(INVALID_PARAMS, "object must be a non-empty name (at most 200 characters)")
        job = {"kind": "capture", "object": obj}
        for key in ("operator", "notes"):
            if key in params:
                if not isinstance(params[key], str) or len(params[key]) > 10000:
                    raise RpcError(INVALID_PARAMS, f"{key} must be text")
                job[key] = params[key]
        if "lamps" in params:
            lamps = params["lamps"]
            if not isinstance(lamps, list) or not lamps or not all(isinstance(k, int) and 0 <= k < 64 for k in lamps):
                raise RpcError(INVALID_PARAMS, "lamps must be a non-empty list of lamp numbers 0..63")
            job["lamps"] = lamps
        unknown = set(params) - {"object", "operator", "notes", "lamps"}
        if unknown:
            raise RpcError(INVALID_PARAMS, f"unknown parameters: {sorted(unknown)}")
        return job

    def _enqueue(self, job: dict) -> dict:
        job["job"] = next(self._job_ids)
        self.pending.append(job)
        self.jobs.put(job)
        return job

    def m_session_start(self, **params):
        job = self._enqueue(self._job(params))
        return {"queued": True, "job": job["job"], "position": len(self.pending), "object": job["object"],
                "slug": slug(job["object"])}

    def m_queue_add(self, jobs=None):
        if not isinstance(jobs, list) or not jobs or len(jobs) > 1000:
            raise RpcError(INVALID_PARAMS, "jobs must be a list of {object, …} (at most 1000)")
        checked = [self._job(j) if isinstance(j, dict) else None for j in jobs]
        if None in checked:
            raise RpcError(INVALID_PARAMS, "every job must be an object")
        for j in checked:
            self._enqueue(j)
        return {"queued": len(checked), "queue_length": len(self.pending)}

    def m_session_abort(self):
        cur = self.current
        cleared = len(self.pending)
        while True:  # the queue behind is dropped too: abort means stop
            try:
                self.jobs.get_nowait()
            except queue.Empty:
                break
        self.pending.clear()
        if cur:
            cur["engine"].request_abort()
        return {"aborting": cur["session"] if cur else None, "dropped_jobs": cleared}

    def m_session_resume(self, session_id=None):
        path = self._session_dir(session_id)
        s = Session.open(path)
        if not s.remaining():
            raise RpcError(INVALID_PARAMS, f"session {session_id} has nothing left to capture")
        job = self._enqueue({"kind": "resume", "session": s.id, "object": s.manifest["object"]})
        return {"queued": True, "job": job["job"], "session": s.id, "remaining": s.remaining()}

    def m_sessions_list(self):
        out = []
        for p in sorted(Path(self.cfg.sessions_dir).iterdir()):
            if (p / "session.json").exists():
                try:
                    s = Session.open(p, check_files=False)  # a listing: the journal is enough
                except SessionError:
                    continue
                out.append({"id": s.id, "object": s.manifest["object"], "state": s.state, "reason": s.manifest["reason"],
                            "frames": len([r for r in s.frames.values() if r.ok]), "lamps": len(s.manifest["lamps"]),
                            "created": s.manifest["created"]})
        return out

    def m_session_get(self, session_id=None):
        s = Session.open(self._session_dir(session_id))
        return {"manifest": {k: v for k, v in s.manifest.items() if k != "frames"}, "folder": str(s.root.resolve()),
                "verification": s.verification_report(), "remaining": s.remaining()}

    def m_calibration_run(self, **params):
        raise RpcError(NOT_AVAILABLE, "lamp calibration is not built yet (open issue)")

    METHODS = {"status": m_status, "session.start": m_session_start, "queue.add": m_queue_add,
               "session.abort": m_session_abort, "session.resume": m_session_resume, "sessions.list": m_sessions_list,
               "session.get": m_session_get, "calibration.run": m_calibration_run}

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

    async def client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter):
        events: asyncio.Queue | None = None
        pump = None
        try:
            while True:
                try:
                    line = await reader.readuntil(b"\n")
                except asyncio.LimitOverrunError:
                    writer.write(_line(_error(None, INVALID_REQUEST, f"message longer than {MAX_MESSAGE} bytes")))
                    await writer.drain()
                    return  # a clean disconnect
                except asyncio.IncompleteReadError:
                    return  # the client went away
                try:
                    msg = json.loads(line)
                except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                    writer.write(_line(_error(None, PARSE_ERROR, f"not JSON: {exc}")))
                    await writer.drain()
                    continue
                if isinstance(msg, dict) and msg.get("method") == "subscribe":
                    if events is None:
                        events = asyncio.Queue(maxsize=10000)
                        self.subscribers.add(events)
                        pump = asyncio.create_task(_pump(events, writer))
                    if "id" in msg:
                        writer.write(_line({"jsonrpc": "2.0", "id": msg["id"], "result": {"subscribed": True}}))
                    continue
                reply = await asyncio.get_running_loop().run_in_executor(None, self.dispatch, msg)
                if reply is not None:
                    writer.write(_line(reply))
                    await writer.drain()
        except (ConnectionResetError, BrokenPipeError):
            return
        finally:
            if events is not None:
                self.subscribers.discard(events)
            if pump:
                pump.cancel()
            writer.close()

    async def serve(self):
        self.loop = asyncio.get_running_loop()
        sock = Path(self.cfg.socket)
        sock.parent.mkdir(parents=True, exist_ok=True)
        if sock.exists():
            sock.unlink()
        server = await asyncio.start_unix_server(self.client, path=str(sock), limit=MAX_MESSAGE)
        os.chmod(sock, 0o660)  # access by file permission: the owner and the group (e.g. "dome")
        log.info("listening on %s", sock)
        async with server:
            while not self._stop.is_set():
                await asyncio.sleep(0.2)

    def run(self):
        self.devices.open()
        threading.Thread(target=self.worker, name="domed-worker", daemon=True).start()
        try:
            asyncio.run(self.serve())
        finally:
            self.devices.close()

    def stop(self):
        self._stop.set()
        self.jobs.put(None)


def _error(rid, code, message, data=None) -> dict:
    err = {"code": code, "message": message}
    if data is not None:
        err["data"] = data
    return {"jsonrpc": "2.0", "id": rid, "error": err}


def _line(obj) -> bytes:
    return (json.dumps(obj) + "\n").encode()


async def _pump(events: asyncio.Queue, writer: asyncio.StreamWriter):
    try:
        while True:
            msg = await events.get()
            writer.write(_line(msg))
            await writer.drain()
    except (ConnectionResetError, BrokenPipeError, asyncio.CancelledError):
        return


def main(argv=None):
    ap = argparse.ArgumentParser(prog="domed", description="The dome daemon (JSON-RPC 2.0 over a Unix socket).")
    ap.add_argument("--config", help="TOML configuration (see docs/domed.toml)")
    ap.add_argument("--socket", help="override the socket path")
    ap.add_argument("--sessions", help="override the sessions folder")
    ap.add_argument("--sim", metavar="STACK", help="run on a simulated dome replaying STACK (for trials and tests)")
    ap.add_argument("--fault", action="append", default=[], help="with --sim: a fault spec (see hw-sim/README.md)")
    ap.add_argument("--no-fit", action="store_true", help="do not fit sessions after capture ([fit] after_capture)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="domed: %(message)s")
    cfg = DaemonConfig.load(args.config) if args.config else DaemonConfig()
    if args.socket:
        cfg.socket = args.socket
    if args.sessions:
        cfg.sessions_dir = args.sessions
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
