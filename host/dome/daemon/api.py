"""The socket API's methods (docs/api.md), each declared once with its parameters (params.py): the transports call
dispatch(), which checks a request, calls the method with the daemon and answers with its result or an error."""
from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..protocol.table import TABLE
from ..session import Session, SessionError, lamp_ranges, slug
from .errors import (BUSY, INTERNAL, INVALID_PARAMS, INVALID_REQUEST, METHOD_NOT_FOUND, NOT_AVAILABLE, NOT_FOUND,
                     RpcError)
from .jobqueue import Job
from .params import REQUIRED, Param, ParamError, boolean, checked, choice, lamp_list, list_of, number, text, whole
from .transport import error

log = logging.getLogger("domed")

LAMP_COUNT = TABLE["protocol"]["lamp_count"]     # lamps a controller drives (protocol/messages.toml)
MAX_ID = 200                   # characters of a session id (a folder name: 15 of date, then the object's slug)


@dataclass(frozen=True)
class Method:
    name: str
    fn: Callable               # fn(daemon, **checked params)
    params: dict[str, Param]


METHODS: dict[str, Method] = {}


def method(name: str, **params: Param):
    def register(fn):
        METHODS[name] = Method(name, fn, params)
        return fn
    return register


def dispatch(d, msg) -> dict | None:
    """One JSON-RPC request → its reply (None for a notification)."""
    if not isinstance(msg, dict) or msg.get("jsonrpc") != "2.0" or not isinstance(msg.get("method"), str):
        return error(msg.get("id") if isinstance(msg, dict) else None, INVALID_REQUEST,
                     "not a JSON-RPC 2.0 request (needs jsonrpc \"2.0\" and a method)")
    rid, name, params = msg.get("id"), msg["method"], msg.get("params", {})
    m = METHODS.get(name)
    try:
        if m is None:
            raise RpcError(METHOD_NOT_FOUND, f"no method {name[:80]!r}; methods: {', '.join(sorted(METHODS))}")
        if not isinstance(params, dict):
            raise RpcError(INVALID_PARAMS, "params must be an object (named parameters)")
        try:
            args = checked(m.params, params)
        except ParamError as exc:
            raise RpcError(INVALID_PARAMS, str(exc)) from None
        result = m.fn(d, **args)
    except RpcError as exc:
        return None if "id" not in msg else error(rid, exc.code, exc.message, exc.data)
    except SessionError as exc:
        return None if "id" not in msg else error(rid, NOT_FOUND, str(exc))
    except Exception as exc:  # never let one request take the daemon down
        log.exception("method %s failed", name)
        return None if "id" not in msg else error(rid, INTERNAL, f"{name} failed: {exc}")
    return None if "id" not in msg else {"jsonrpc": "2.0", "id": rid, "result": result}


def call(d, name: str, **params):
    """A method called from inside the daemon (the Modbus view): checked as a request is; RpcError on refusal."""
    m = METHODS[name]
    try:
        return m.fn(d, **checked(m.params, params))
    except ParamError as exc:
        raise RpcError(INVALID_PARAMS, str(exc)) from None


# ---------------------------------------------------------------------------------------------- shared checks
def session_id(name, v):
    if not isinstance(v, str) or not v or len(v) > MAX_ID or "/" in v or v.startswith("."):
        raise ParamError(f"{name} must be a session folder's name (at most {MAX_ID} characters, no '/')")
    return v


def session_dir(d, sid: str) -> Path:
    path = Path(d.cfg.sessions_dir) / sid
    if not (path / "session.json").exists():
        raise RpcError(NOT_FOUND, f"no session {sid!r}")
    return path


def available_lamps(lamps: list[int], available: list[int], where: str) -> list[int]:
    missing = sorted(set(lamps) - set(available))
    if missing:
        raise RpcError(INVALID_PARAMS, f"lamps: {lamp_ranges(missing)} not among the {len(available)} lamps of "
                                       f"{where}")
    return lamps


def queued(d, job: Job) -> dict:
    """What a queued job's reply says of the queue."""
    out = {"queued": True, "job": job.job, "position": len(d.pending)}
    if d.queue.held:
        out["held"] = d.queue.held
    return out


# ---------------------------------------------------------------------------------------------- sessions
CAPTURE = {"object": Param(text(200, non_empty=True, rule="object must be a non-empty name (at most 200 "
                                                           "characters)"), REQUIRED),
           "operator": Param(text(10000), ""), "notes": Param(text(10000), ""),
           "lamps": Param(lamp_list(LAMP_COUNT)), "wait": Param(boolean, False)}


def capture_job(d, object, operator, notes, lamps, wait) -> Job:
    # The lamps the session will have, now: no calibration on a real dome is refused here, not in the queue.
    available, _, _, _ = d.devices.light_geometry(d.calibration)
    if lamps is not None:
        where = "the calibration in force" if d.calibration else "the simulated dome's stack"
        available_lamps(lamps, available, where)
    return Job(kind="capture", object=object, operator=operator, notes=notes, lamps=lamps, wait=wait)


@method("status")
def status(d):
    cur = d.current
    return {"state": "capturing" if cur else "idle",
            "session": cur and {"id": cur["session"], "object": cur["object"]},
            "last_session": d.last_session,
            "queue": [{"kind": j.kind, "object": j.object, "session": j.session, "job": j.job} for j in d.pending],
            "queue_held": d.queue.held, "interrupted": list(d.interrupted),
            "queue_waiting": (lambda w: w and {"job": w.job, "object": w.object})(d.queue.waiting),
            "controller": d.devices.identity, "calibration_id": d.calibration_id,
            "host_lines": dict(d.devices.lines.describe(), dome_closed=d.devices.lines.dome_closed()),
            "footswitch": d.footswitch.describe() if d.footswitch else None,
            "calibration": calibration_summary(d),
            "camera": d.devices.camera_status(capturing=bool(cur)),
            "sessions_dir": str(Path(d.cfg.sessions_dir).resolve())}


@method("session.start", **CAPTURE)
def session_start(d, **params):
    job, = d.queue.add([capture_job(d, **params)])
    return dict(queued(d, job), object=job.object, slug=slug(job.object))


def _capture_params(name, v):
    if not isinstance(v, dict):
        raise ParamError("every job must be an object")
    return checked(CAPTURE, v)


@method("queue.add", jobs=Param(list_of(_capture_params, 1, 1000, "jobs must be a list of {object, …} (at most "
                                                                  "1000)"), REQUIRED))
def queue_add(d, jobs):
    jobs = [capture_job(d, **j) for j in jobs]
    d.queue.add(jobs)
    return {"queued": len(jobs), "queue_length": len(d.pending), "held": d.queue.held}


@method("queue.release")
def queue_release(d):
    """Let a held queue (after a crash, [daemon] on_restart = "hold") go on, leaving the interrupted sessions as
    they are (`session.resume` each, when wanted)."""
    was = d.queue.held
    d.queue.release()
    return {"released": was is not None, "queue_length": len(d.pending)}


@method("queue.next")
def queue_next(d):
    """Start the first queued session when it waits for the operator (queued with `wait`: the object is placed
    first): the foot switch's `next`, `dome queue next`."""
    cur, running = d.current, d.queue.current
    if cur or running:
        raise RpcError(BUSY, f"{(cur or {}).get('object') or running.object} is still being shot: the next session "
                             "waits until it has finished")
    if d.queue.held:
        raise RpcError(BUSY, f"the queue is held: {d.queue.held}")
    job = d.queue.go()
    if job is None:
        raise RpcError(NOT_FOUND, "no session waits for the operator (queue one with wait: `dome capture --wait`, "
                                  "or queue.add with \"wait\": true)" if not d.pending else
                                  "the next job in the queue does not wait for the operator: it starts by itself")
    return {"started": job.job, "object": job.object, "queue_length": len(d.pending)}


@method("session.abort")
def session_abort(d):
    cur = d.current
    cleared = d.queue.clear()    # the queue behind is dropped too: abort means stop
    d.queue.release()
    if cur and cur["engine"]:
        cur["engine"].request_abort()
    return {"aborting": cur["session"] if cur else None, "dropped_jobs": cleared}


@method("session.resume", session_id=Param(session_id, REQUIRED))
def session_resume(d, session_id):
    path = session_dir(d, session_id)
    if d.queue.holds(session_id):
        raise RpcError(BUSY, f"session {session_id} is running or queued already")
    s = Session.open(path)
    owner = s.owner()
    if owner is not None:
        raise RpcError(BUSY, f"session {session_id} is being captured or processed by {owner}: wait for it, or stop "
                             "that daemon first")
    if s.state == "done" and not s.remaining():
        raise RpcError(INVALID_PARAMS, f"session {session_id} is done: it has nothing left to capture")
    job, = d.queue.add([Job(kind="resume", session=s.id, object=s.manifest["object"])], front=True)
    if s.id in d.interrupted:           # the operator has chosen: the held queue goes on behind it
        d.interrupted.remove(s.id)
        if not d.interrupted:
            d.queue.release()
    return {"queued": True, "job": job.job, "session": s.id, "remaining": s.remaining(), "state": s.shown_state()[0]}


@method("sessions.list")
def sessions_list(d):
    out = []
    for s in Session.every(d.cfg.sessions_dir):       # (a listing: the journal is enough)
        state, reason = s.shown_state()
        out.append({"id": s.id, "object": s.manifest["object"], "state": state, "reason": reason,
                    "frames": len([r for r in s.frames.values() if r.ok]), "lamps": len(s.manifest["lamps"]),
                    "created": s.manifest["created"]})
    return out


@method("session.get", session_id=Param(session_id, REQUIRED))
def session_get(d, session_id):
    s = Session.open(session_dir(d, session_id))
    state, reason = s.shown_state()
    manifest = {k: v for k, v in s.manifest.items() if k != "frames"}
    return {"manifest": dict(manifest, state=state, reason=reason), "folder": str(s.root.resolve()),
            "verification": s.verification_report(), "check_shots": s.check_shots, "remaining": s.remaining()}


# ---------------------------------------------------------------------------------------------- calibration
def calibration_summary(d) -> dict | None:
    from ..calibration.store import summary

    return summary(d.calibration, d.calibration_file) if d.calibration else None


def _grid(name, v):
    if not isinstance(v, list) or len(v) != 2 or not all(isinstance(x, int) and not isinstance(x, bool)
                                                         and 1 <= x <= 64 for x in v):
        raise ParamError("grid must be [rows, cols], 1..64 each")
    return v


def _hints(name, v):
    if not isinstance(v, list) or not 1 <= len(v) <= 20 or not all(
            isinstance(h, list) and len(h) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                        and 0 <= x <= 100000 for x in h) for h in v):
        raise ParamError("sphere_hints must be a list of [x, y] pixel positions of the balls (1..20)")
    return v


@method("calibration.run",
        target=Param(choice("spheres", "white", rule="target must be \"spheres\" (lamp positions) or \"white\" "
                                                      "(lamp output)"), "spheres"),
        sphere_diameter_mm=Param(number(5, 200), 50.8), spheres=Param(whole(1, 20, "spheres must be a count 1..20")),
        lamps=Param(lamp_list(LAMP_COUNT)), tolerance_mm=Param(number(0.1, 50), 3.0),
        target_height_mm=Param(number(0, 100), 0.0), grid=Param(_grid), flash_ratios=Param(boolean, False),
        activate=Param(boolean, True),
        allow_missing=Param(boolean, False), capture_only=Param(boolean, False),
        object=Param(text(200)), sphere_hints=Param(_hints),
        sessions=Param(list_of(session_id, 1, 20, "sessions must be a list of 1..20 captured session ids (and no "
                                                  "capture_only)")))
def calibration_run(d, object, sessions, **run):
    if run["lamps"] is not None:
        if d.calibration is None:
            raise RpcError(INVALID_PARAMS, "re-measuring some lamps needs a calibration in force for the others")
        available_lamps(run["lamps"], [r["lamp"] for r in d.calibration["lamps"]], "the calibration in force")
    if run["flash_ratios"] and (run["target"] != "white" or sessions is not None):
        raise RpcError(INVALID_PARAMS, "flash_ratios are measured on the white target as it is captured (target "
                                       "\"white\", no sessions)")
    if run["target"] == "white" and d.calibration is None:
        raise RpcError(INVALID_PARAMS, "the lamps' output is measured at their calibrated positions: calibrate "
                                       "the positions first (target \"spheres\")")
    obj = object or ("sphere target" if run["target"] == "spheres" else "white target")
    if sessions is not None:
        if run["capture_only"]:
            raise RpcError(INVALID_PARAMS, "sessions must be a list of 1..20 captured session ids (and no "
                                           "capture_only)")
        for sid in sessions:
            s = Session.open(session_dir(d, sid), check_files=False)
            if s.state != "done" or not (s.root / "stack.json").exists():
                raise RpcError(INVALID_PARAMS, f"session {sid} is {s.state}: only completed captures can be "
                                               "calibrated from")
        job = Job(kind="calibration_solve", object=f"calibration: {obj}", calibration=run, sessions=list(sessions))
    else:
        job = Job(kind="calibration", object=f"calibration: {obj}", calibration=run)
    d.queue.add([job])
    return dict(queued(d, job), target=run["target"], capture=sessions is None)


@method("calibration.get", id=Param(text(200)))
def calibration_get(d, id):
    if id is None:
        if d.calibration is None:
            raise RpcError(NOT_FOUND, "no calibration is in force")
        return dict(d.calibration, file=d.calibration_file, active=True)
    from ..calibration.calibrate import load_calibration

    try:
        path = d.store.path(id)
        c = load_calibration(path)
    except ValueError as exc:
        raise RpcError(NOT_FOUND, f"no calibration {id!r} ({exc})") from None
    return dict(c, file=str(path), active=c["id"] == d.calibration_id)


@method("calibration.list")
def calibration_list(d):
    return [dict(v, active=v["id"] == d.calibration_id) for v in d.store.versions()]


@method("calibration.activate", id=Param(text(200)))
def calibration_activate(d, id):
    if d.current:
        raise RpcError(BUSY, "a session is running: activate the calibration when it has finished")
    try:
        path = d.store.activate(id)
    except ValueError as exc:
        raise RpcError(NOT_FOUND, f"no calibration {id!r} ({exc})") from None
    from ..calibration.calibrate import load_calibration

    d.calibration, d.calibration_file = load_calibration(path), str(path)
    return calibration_summary(d)


# ---------------------------------------------------------------------------------------------- the simulator
@method("sim.place", stack=Param(text(4096, non_empty=True, rule="stack must be the path of a stack folder")))
def sim_place(d, stack):
    if d.devices.sim is None:
        raise RpcError(NOT_AVAILABLE, "sim.place works on the simulated dome only: on a real dome, open it and place "
                                      "the object by hand")
    if d.current or d.queue.current or d.pending:
        raise RpcError(BUSY, "a session is running or queued: place the object when the dome is idle")
    if stack is None:
        raise RpcError(INVALID_PARAMS, "stack must be the path of a stack folder")
    from ..stack import StackError

    try:
        d.devices.place(stack)
    except StackError as exc:
        raise RpcError(INVALID_PARAMS, str(exc)) from None
    return {"placed": d.devices.stack.name, "lamps": len(d.devices.stack.images)}


@method("sim.replug", seconds=Param(number(0, 60, "seconds: a number from 0 to 60"), 1.0))
def sim_replug(d, seconds):
    """Simulated dome only: pull the controller's USB cable for `seconds`, then plug it back in (the firmware
    restarts; a running session carries on after the daemon has found it again)."""
    if d.devices.sim is None:
        raise RpcError(NOT_AVAILABLE, "sim.replug works on the simulated dome only")
    threading.Thread(target=d.devices.sim.replug, args=(float(seconds),), name="sim-replug", daemon=True).start()
    return {"unplugged_s": seconds}
