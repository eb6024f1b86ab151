"""A calibration run's solve, as the daemon orchestrates it: the lamp positions from a captured sphere target, or
the lamps' output from a white card, stored as a new version (and put in force) only when every measured lamp
succeeded (or allow_missing). The calibration in force is never touched otherwise."""
from __future__ import annotations

import logging
from typing import Callable

import numpy as np

from .calibrate import Calibration, add_outputs, calibrate, merge

log = logging.getLogger("domed")


def solve_run(roots: list, run: dict, *, in_force: dict | None, store, camera: dict | None, identity: dict,
              publish: Callable[[dict], None], base: dict, finish: Callable[[str], None],
              activated: Callable[[dict, str], None], session=None):
    """Solve from the captured target(s) (session folders) with the run's settings (calibration.run's parameters).
    camera: a configured camera file's model, or None for each capture's own. publish(event) reports
    calibration_finished or calibration_failed (with `base`'s job and session); finish(reason) is called just before
    (the session's state, or the dome idle); activated(calibration, path) when the new version is put in force."""
    try:
        if run["target"] == "spheres":
            reference = ({r["lamp"]: np.array(r["position_mm"]) for r in in_force["lamps"] if r["ok"]}
                         if in_force else None)
            cal = calibrate(roots, run["sphere_diameter_mm"] / 2, spheres=run.get("spheres"),
                            lamps=run.get("lamps"), reference=reference, tolerance_mm=run["tolerance_mm"],
                            camera=camera, reference_label="previous" if in_force else "nominal",
                            sphere_hints=run.get("sphere_hints"))
            if run.get("lamps"):
                cal = merge(in_force, cal)
            measured = [r for r in cal.lamps if not run.get("lamps") or r.lamp in run["lamps"]]
            problems = list(cal.method.get("sphere_notes") or []) + [
                r.message if r.message.startswith("lamp") else f"lamp {r.lamp}: {r.message}"
                for r in measured if r.message]
            failed = [r.lamp for r in measured if not r.ok]
        else:
            cal = Calibration.from_dict(in_force)
            cal.method = dict(cal.method, previous=in_force["id"],
                              history=cal.method.get("history", []) + [in_force["id"]])
            bad = add_outputs(cal, roots[0], target_height_mm=run["target_height_mm"],
                              grid=tuple(run["grid"]) if run.get("grid") else None, camera=camera)
            problems = [o.message for o in bad]
            failed = [o.lamp for o in bad]
    except Exception as exc:      # a target not found, unreadable images...: say so, keep the one in force
        if isinstance(exc, ValueError):     # the target's own fault, said in plain words: no traceback
            log.warning("calibration from %s failed: %s", [str(r) for r in roots], exc)
        else:
            log.exception("calibration from %s failed", [str(r) for r in roots])
        finish(f"captured; the calibration failed ({exc})")
        publish(dict(base, ev="calibration_failed", reason=f"{exc}; the calibration in force stays", lamps=[]))
        return
    if failed and not run["allow_missing"]:
        reason = (f"{len(failed)} lamp(s) could not be calibrated; the calibration in force stays "
                  "(re-shoot, or allow_missing)")
        finish(f"captured; {reason}")
        publish(dict(base, ev="calibration_failed", reason=reason, lamps=failed, problems=problems))
        return
    if identity:
        cal.controller = dict(identity)
    path = store.save(cal)
    if session is not None:
        session.journal("calibration", id=cal.id, file=str(path))
    if run["activate"]:
        store.activate(cal.id)
        activated(cal.as_dict(), str(path))
    finish("")
    publish(dict(base, ev="calibration_finished", id=cal.id, file=str(path), report=str(path.with_suffix(".html")),
                 active=run["activate"], problems=problems, lamps=len([r for r in cal.lamps if r.ok])))
