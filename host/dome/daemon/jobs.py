"""The daemon's worker: takes one job at a time from the queue and carries it out — a capture (or its resume) on the
devices, then the fit of a completed session or the solve of a calibration target."""
from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import numpy as np

from ..atomic import atomic_write_json
from ..capture import STOPPED, CaptureEngine
from ..session import Session, SessionBusy
from .jobqueue import Job
from .shotapi import session_starting

log = logging.getLogger("domed")


class Stopped(Exception):
    """The capture stopped at a frame because the daemon is stopping."""


def work(d):
    """The worker thread's loop, until the daemon stops."""
    announced = None
    while not d.stopping.is_set():
        job = d.queue.take(timeout=0.2)
        if job is None:
            waiting = d.queue.waiting
            if waiting is not None and waiting.job != announced:     # said once per job
                announced = waiting.job
                d.publish({"ev": "queue_waiting", "job": waiting.job, "object": waiting.object})
            continue
        try:
            run_job(d, job)
        except Stopped:
            # The daemon is stopping: the job stays the queue's current one, and the next start finds its
            # session interrupted, as after a kill.
            return
        except Exception as exc:  # a device fault: report it, keep the daemon up
            if isinstance(exc, SessionBusy):
                log.warning("job %d: %s", job.job, exc)
            else:
                log.exception("job failed")
            d.publish({"ev": "fault", "what": "job_failed", "job": job.job, "session": job.session,
                       "reason": str(exc)})
        d.current = None
        d.queue.finish(job)


def run_job(d, job: Job):
    if job.kind == "calibration_solve":          # from sessions already captured: nothing to shoot
        d.current = {"session": None, "object": job.object, "engine": None}
        calibrate(d, [Path(d.cfg.sessions_dir) / sid for sid in job.sessions], job, job.calibration)
        return
    session_starting(d)
    if d.devices.lines.dome_closed() is False:
        line = d.devices.lines.describe().get("interlock_line")
        raise RuntimeError(f"the dome is open (host interlock, GPIO line {line}): close it, then start the "
                           "session again")
    if job.kind == "resume":
        session = Session.open(Path(d.cfg.sessions_dir) / job.session)
        session.claim()                          # (SessionBusy: another process has it)
    else:
        # The session's name is in the queue's file before its folder exists: a daemon killed in between finds the
        # job with a name and no folder, and shoots it once, not into a second session.
        job.session = job.session or Session.free_id(d.cfg.sessions_dir, job.object)
        d.queue.started(job)
        session = new_session(d, job)
    try:
        capture(d, job, session)
    finally:
        session.release()


def new_session(d, job: Job) -> Session:
    """The session folder of a capture or calibration job, owned by this process from the start."""
    gains = None
    if job.kind == "calibration" and d.calibration is None:
        if d.devices.stack is not None:   # the simulator's dome: its stack knows the nominal lamps
            lamps, dirs, pos, _ = d.devices.light_geometry(None)
        else:
            lamps, dirs, pos = d.devices.nominal_geometry()
    else:
        lamps, dirs, pos, gains = d.devices.light_geometry(d.calibration)
    if job.lamps and job.kind != "calibration":   # (a calibration always shoots every lamp)
        lamps = [k for k in job.lamps if k in dirs]
    return Session.create(d.cfg.sessions_dir, object_name=job.object, lamps=lamps, light_dirs=dirs,
                          positions_mm=pos, gains=gains, operator=job.operator, notes=job.notes,
                          calibration_id=d.calibration_id, controller=d.devices.identity,
                          camera=dict(d.devices.read_camera_config(), settings=camera_settings(d)),
                          camera_model=d.devices.camera_model(d.calibration),
                          settings={"calibration_run": job.calibration} if job.kind == "calibration" else
                          {"exposure_check": True} if job.kind == "exposure_check" else None,
                          own=True, sid=job.session, beams=None if job.kind == "calibration" else beam_grids(d.calibration))


def beam_grids(calibration: dict | None) -> dict[int, list] | None:
    """Each lamp's beam falloff grid from the calibration in force (its white-card --grid), for the fit."""
    out = {r["lamp"]: r["grid"] for r in (calibration or {}).get("lamps", []) if r.get("ok") and r.get("grid")}
    return out or None


# Settings that change what a frame measures: a change mid-session leaves frames that are no longer comparable.
COMPARABLE = ("iso", "aperture", "f-number", "fnumber", "whitebalance", "focusmode", "focus")


def camera_settings(d) -> dict:
    """{path: value} of every setting the camera reports (empty when it cannot say)."""
    from ..camera import CameraError

    try:
        return {s.name: s.value for s in d.devices.camera.settings()}
    except CameraError:
        return {}


def check_camera_settings(d, session: Session, job: Job):
    """Read the camera's settings again after the capture: if ISO, aperture, white balance or focus changed, the
    session says so (manifest `camera_changed`, a warning): its frames are no longer comparable."""
    before = (session.manifest.get("camera") or {}).get("settings") or {}
    after = camera_settings(d)
    changed = {k: [before[k], after[k]] for k in sorted(before) if k in after and before[k] != after[k]
               and k.rsplit("/", 1)[-1].lower() in COMPARABLE}
    if not changed:
        return
    session.manifest["camera_changed"] = changed
    session.save_manifest()
    what = ", ".join(f"{k} {a} -> {b}" for k, (a, b) in changed.items())
    d.publish({"ev": "warning", "what": "camera_settings_changed", "session": session.id, "changed": changed,
               "reason": f"the camera's {what} changed during the capture: its frames are not comparable; "
                         "capture the object again with the settings held"})


def capture(d, job: Job, session: Session):
    """Shoot what the session still needs, then fit it or solve its calibration."""
    d.publish({"ev": "session_started", "job": job.job, "session": session.id, "object": session.manifest["object"],
               "lamps": len(session.manifest["lamps"]), "remaining": len(session.remaining())})
    policy = d.cfg.policy
    run = (session.manifest.get("settings") or {}).get("calibration_run")
    exposure_check = (session.manifest.get("settings") or {}).get("exposure_check")
    policy = dataclasses.replace(policy, flash_ratios_file=policy.flash_ratios_file
                                 or str(Path(d.cfg.calibrations_dir) / "flash-ratios.json"))
    if run:                 # (a target's glints are found in the frames as shot: no brackets; a white card's run
        # may measure the lamps' flash ratios: each lamp fired at the brackets' pulses too, measured, not merged)
        policy = dataclasses.replace(policy, hdr="ratios" if run.get("flash_ratios") else "off", ambient_frames=False,
                                     verify=dataclasses.replace(policy.verify, registration=False))
    if exposure_check:      # every frame kept as shot, clipped or dark: the check is there to say how much
        policy = dataclasses.replace(policy, hdr="off", ambient_frames=False, max_shots_per_lamp=1, check_shot_every=0, verify=dataclasses.replace(
            policy.verify, registration=False, saturated_max=1.0, dark_floor=0.0, dark_fraction=0.0))
    if d.devices.link.closed:           # lost since the last session: open it again before shooting
        d.devices.reconnect(d.cfg.reconnect_s)
    engine = CaptureEngine(d.devices.link, d.devices.camera, session, policy, on_event=d.publish,
                           reconnect=lambda: d.devices.reconnect(d.cfg.reconnect_s))
    d.current = {"session": session.id, "object": session.manifest["object"], "engine": engine}
    d.last_session = {"id": session.id, "object": session.manifest["object"]}
    state = engine.run()
    if state == STOPPED:
        raise Stopped(session.id)
    check_camera_settings(d, session, job)
    if exposure_check:
        check_exposure(d, session, job, policy, state)
    elif run and run.get("capture_only"):
        pass                                        # solved later, with other captures (calibration.run sessions)
    elif run:
        if state == "done":
            calibrate(d, [session.root], job, run, session)
        else:
            d.publish({"ev": "calibration_failed", "job": job.job, "session": session.id,
                       "reason": f"the capture did not complete ({state}: {session.manifest.get('reason')}); "
                                 "the calibration in force stays", "lamps": []})
    elif state == "done":
        if d.cfg.fit_after_capture:
            fit(d, session, job)
        exports(d, session, job)
    d.current = None     # before the event: a client acting on it (sim.place, activate) finds the dome idle,
    d.queue.finish(job)  # the queue too (it was finished only after the event: `dome demo`'s sim.place was refused)
    d.publish({"ev": "session_finished", "job": job.job, "session": session.id, "state": session.state,
               "reason": session.manifest.get("reason", ""), "folder": str(session.root),
               "object": session.manifest["object"]})


def check_exposure(d, session: Session, job: Job, policy, state: str):
    """The exposure check of a captured check session: SESSION/exposure.json and exposure.png, and an
    `exposure_checked` event with the figures and the recommendation."""
    from .. import exposure
    from ..protocol.table import TABLE
    from ..stack import read_image

    frames = {k: read_image(session.root / rec.linear) for k, rec in sorted(session.frames.items())}
    if not frames:
        d.publish({"ev": "exposure_checked", "job": job.job, "session": session.id, "passed": False, "lamps": [],
                   "recommendation": f"no frame was captured ({session.manifest.get('reason', '')})"})
        return
    elevations = {k: float(np.degrees(np.arcsin(np.clip(session.light_direction(k)[2], -1, 1)))) for k in frames}
    settings = [s.as_dict() for s in d.devices.camera.settings()] if d.devices.camera else []
    check, mask = exposure.check_frames(frames, elevations, settings, pulse_us=policy.pulse_us,
                                        min_pulse_us=TABLE["protocol"]["min_pulse_us"],
                                        max_pulse_us=TABLE["protocol"]["max_pulse_us"])
    out = check.as_dict()
    atomic_write_json(session.root / "exposure.json", out)
    exposure.write_picture(session.root / "exposure.png", frames, mask, check)
    if state == "done":
        session.set_state("done", "exposure check: " + check.advice.text)
    d.publish(dict({k: out[k] for k in ("passed", "recommendation", "apply", "lamps", "factor")},
                   ev="exposure_checked", job=job.job, session=session.id,
                   picture=str(session.root / "exposure.png")))


def fit(d, session: Session, job: Job):
    """The photometric fit of a completed session into SESSION/fit. A failed fit leaves the capture done (every
    frame is safe) with the reason and the command to retry."""
    from ..fit import fit_stack
    from ..fit.finish import finish
    from ..fit.params import FitParams

    session.set_state("fitting")
    d.publish({"ev": "state", "session": session.id, "state": "fitting"})
    last = [-1]

    def progress(done, total):
        pct = 100 * done // total
        if pct // 10 != last[0] // 10:
            last[0] = pct
            d.publish({"ev": "fit_progress", "job": job.job, "session": session.id, "percent": pct})
    try:
        remote = _fit_on_cluster(d, session) if d.cfg.fit_scheduler else None
        if remote is not None and not remote.ok:
            raise RuntimeError(remote.error)
        if remote is None:
            res = fit_stack(session.root, session.root / "fit", FitParams.from_dict(d.cfg.fit_params),
                            progress=progress)
            found = finish(session.root / "fit")        # (the lamp check, the report, the viewer's pyramid)
            messages, lamps = found.messages(), found.lamps
        else:
            messages, lamps = remote.lamps_moved, remote.moved_lamps
        if messages:
            d.publish({"ev": "warning", "what": "lamp_moved", "session": session.id, "reason": "; ".join(messages),
                       "lamps": lamps})
        session.set_state("done")
        d.publish({"ev": "fit_finished", "job": job.job, "session": session.id, "folder": str(session.root / "fit"),
                   "seconds": round(remote.seconds if remote else res.seconds, 2),
                   "worker": remote.worker if remote else "here"})
    except Exception as exc:                    # the capture stands; say what failed and how to retry
        log.exception("fit of %s failed", session.id)
        session.set_state("done", f"captured; the fit failed ({exc}) — run `dome fit {session.root}`")
        d.publish({"ev": "fit_failed", "job": job.job, "session": session.id, "reason": str(exc)})


CLUSTER_IDLE_S = 60.0      # a cluster without a worker this long: the fit is done here instead


def _fit_on_cluster(d, session: Session):
    """The session's fit (maps, report, pyramid) on the `[fit] scheduler` cluster, waited for; None when the
    cluster cannot do it (unreachable, no worker for CLUSTER_IDLE_S, the task given up): then a warning, and the
    caller fits here. A fit that fails on the cluster is returned, not retried here."""
    from ..fit.batch import ClusterError, FitTask, connect, fit_one

    def unavailable(why: str):
        d.publish({"ev": "warning", "what": "fit_cluster_unavailable", "session": session.id,
                   "reason": f"{why}: fitting here instead (check `dask worker` on the cluster)"})
    try:
        client = connect(d.cfg.fit_scheduler)
    except ClusterError as exc:
        unavailable(str(exc))
        return None
    with client:
        fut = client.submit(fit_one, FitTask(str(session.root), str(session.root / "fit")), d.cfg.fit_params, True,
                            pure=False)
        idle_since = time.monotonic()
        while True:
            try:
                outcome = fut.result(timeout=5)
                break
            except TimeoutError:
                if client.scheduler_info().get("workers"):
                    idle_since = time.monotonic()
                elif time.monotonic() - idle_since > CLUSTER_IDLE_S:
                    fut.cancel()
                    unavailable(f"the cluster at {d.cfg.fit_scheduler} has had no worker for {CLUSTER_IDLE_S:.0f} s")
                    return None
            except Exception as exc:        # (a lost scheduler, a task the cluster gave up)
                unavailable(f"the cluster at {d.cfg.fit_scheduler} did not fit it ({type(exc).__name__}: {exc})")
                return None
    return outcome


def exports(d, session: Session, job: Job):
    """The session in the `[export] formats` (SESSION/export/FORMAT), after its fit. A format that fails, or needs
    a fit the session has not, is reported and skipped: the session stays done."""
    from ..export.formats import plan
    from ..export.sources import open_source

    try:
        src = plan(open_source(session.root), d.cfg.export_formats)
    except Exception as exc:
        for fmt in d.cfg.export_formats:
            d.publish({"ev": "export_failed", "job": job.job, "session": session.id, "format": fmt,
                       "reason": f"{exc} — retry with `dome export {session.root} --format {fmt}`"})
        return
    with src:                                   # (one RTI fit for every format that needs it)
        for fmt in d.cfg.export_formats:
            _export_one(d, session, job, src, fmt)


def _export_one(d, session: Session, job: Job, src, fmt: str):
    from ..export.formats import FORMATS, export

    if FORMATS[fmt].needs_fit and src.fit is None:
        d.publish({"ev": "export_failed", "job": job.job, "session": session.id, "format": fmt,
                   "reason": "no fit (`[fit] after_capture` is off, or the fit failed): run `dome fit` first"})
        return
    try:
        written = export(src, fmt, session.root / "export" / fmt)
        d.publish({"ev": "export_finished", "job": job.job, "session": session.id, "format": fmt,
                   "folder": str(written)})
    except Exception as exc:               # (an export is a convenience: the capture and the fit stand)
        log.exception("export %s of %s failed", fmt, session.id)
        d.publish({"ev": "export_failed", "job": job.job, "session": session.id, "format": fmt,
                   "reason": f"{exc} — retry with `dome export {session.root} --format {fmt}`"})


def calibrate(d, roots: list, job: Job, run: dict, session: Session | None = None):
    """Solve a calibration run (calibration/runs.py) with the daemon's calibration in force, store and devices."""
    from ..calibration.runs import solve_run

    if session is not None:
        session.set_state("calibrating")
        d.publish({"ev": "state", "session": session.id, "state": "calibrating"})

    def finish(reason: str):
        if session is not None:
            session.set_state("done", reason)
        else:       # a solve-only job ends with its calibration event: the dome is idle for whoever acts on it
            d.current = None

    def activated(cal: dict, path: str):
        d.calibration, d.calibration_file = cal, path

    solve_run(roots, run, in_force=d.calibration, store=d.store, camera=d.devices.camera_file,
              identity=d.devices.identity, publish=d.publish, base={"job": job.job, "session": session and session.id},
              finish=finish, activated=activated, session=session)
